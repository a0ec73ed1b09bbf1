"""RL Zoo integration: the zoo's own train / enjoy run ELUE from zoo_configs/elue.yml (via subprocesses, with the
registries set exactly as a user's ``python -m sb3_elue.zoo`` sets them), the launcher's help and defaults, the YAML,
the search space, and the plots of a zoo run. Sweeps (``-optimize`` workers) are in test_zoo_sweeps.py."""

import configparser
import glob
import inspect
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml

from sb3_elue import ELUE, BeliefPolicy, plots
from sb3_elue.demo import ENV_ID, POINT_GOAL_HYPERPARAMS
from sb3_elue.hyperparams import ZOO_CONFIGS
from sb3_elue.zoo import (
    READ_FLAGS,
    check_trial_id,
    convert_elue_params,
    main,
    meta_test_defaults,
    sample_elue_params,
    with_default_config,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "zoo_configs" / "elue.yml"  # the path the docs give to -conf (a link to the package's file)
RUN_NAME = "sb3_elue-PointGoal-v0"  # the zoo's folder name for the id: "/" becomes "-"
# Zoo keys that are not ELUE constructor arguments
ZOO_KEYS = {"n_timesteps", "env_kwargs", "monitor_kwargs", "n_envs", "normalize", "env_wrapper", "frame_stack", "callback"}
PAPER_ENV_IDS = [
    *(f"sb3_elue/ML1-{task}-v3" for task in ("basketball", "dial-turn", "pick-place", "reach", "sweep-into", "window-open")),
    "sb3_elue/ML10",
    "sb3_elue/PointGoal-v0",
    "sb3_elue/HalfCheetahVel-v0",
    "sb3_elue/AntFwdBack-v0",
    "sb3_elue/HumanoidDir-v0",
]
# A few hundred steps on PointGoal with training from step 100 (the YAML's 800 random steps would leave none)
TINY = ["-n", "200", "--num-threads", "1", "-params", "learning_starts:100", "initial_embedding_steps:5"]


def zoo(*args: str, cwd: Path, returncode: int = 0) -> str:
    """Run ``python -m sb3_elue.zoo`` as a user does; fail with its output unless it exits with ``returncode``."""
    result = subprocess.run(
        [sys.executable, "-m", "sb3_elue.zoo", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == returncode, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def train_args(*args: str, config: Path | None = CONFIG) -> list[str]:
    """``train`` of ELUE on PointGoal at a tiny budget; ``config=None`` leaves -conf to the launcher's default."""
    conf = [] if config is None else ["-conf", str(config)]
    return ["train", "--algo", "elue", "--env", ENV_ID, *conf, *TINY, *args]


def load_yaml(path: Path) -> dict:
    with open(path) as file:
        return yaml.load(file, Loader=yaml.UnsafeLoader)  # the zoo saves OrderedDicts


@pytest.fixture(scope="module")
def config() -> dict:
    with open(CONFIG) as file:
        return yaml.safe_load(file)  # as the zoo reads it


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A run of the zoo's train without -conf (the launcher's default: the package's elue.yml), with the zoo's
    evaluation and a checkpoint."""
    root = tmp_path_factory.mktemp("zoo")
    args = ("-f", "logs", "--seed", "3", "--eval-freq", "100", "--eval-episodes", "2", "--save-freq", "100")
    zoo(*train_args(*args, config=None), cwd=root)
    return root


def test_config_entries(config):
    assert "default" in config
    for env_id in PAPER_ENV_IDS:
        assert env_id in gym.registry, env_id
        hyperparams = config[env_id]
        assert hyperparams["policy"] == "BeliefPolicy"
        unknown = set(hyperparams) - ZOO_KEYS - set(inspect.signature(ELUE).parameters)
        assert not unknown, f"{env_id}: {unknown} are not ELUE arguments"
        policy_kwargs = eval(hyperparams["policy_kwargs"])  # the zoo evals it the same way
        assert not set(policy_kwargs) - set(inspect.signature(BeliefPolicy).parameters), env_id
        assert hyperparams["batch_size"] % hyperparams["meta_batch_size"] == 0, env_id

    def paper_values(env_id: str) -> tuple:
        hyperparams = config[env_id]
        latent_dim = eval(hyperparams["policy_kwargs"])["latent_dim"]
        return hyperparams["env_kwargs"]["num_tasks"], hyperparams["kl_weight"], hyperparams["max_context"], latent_dim

    # ML1: the paper's tasks, context and latent size; KL weight 0.1 with the mean reduction (our measured choice)
    assert all(paper_values(env_id) == (20, 0.1, 64, 5) for env_id in PAPER_ENV_IDS[:6])
    assert all(config[env_id]["embedding_reduction"] == "mean" for env_id in PAPER_ENV_IDS[:7])
    assert paper_values("sb3_elue/ML10") == (40, 0.1, 128, 15)


def test_search_space_is_consistent_and_reproducible():
    """Sampled batches are whole meta-batches, and the zoo's converter rebuilds a trial's arguments from its params."""
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(20):
        trial = study.ask()
        hyperparams = sample_elue_params(trial, n_actions=2, n_envs=1, additional_args={})
        assert hyperparams["batch_size"] % hyperparams["meta_batch_size"] == 0
        assert 0.85 <= hyperparams["gamma"] < 1.0
        assert convert_elue_params(trial.params) == hyperparams
        study.tell(trial, 0.0)


def test_meta_test_split_defaults():
    """Evaluation and enjoy default to the test split; the user's env kwargs and explicit splits are kept."""
    assert meta_test_defaults("train", ["--env", ENV_ID]) == ["--env", ENV_ID, "--eval-env-kwargs", "split:'test'"]
    assert meta_test_defaults("train", ["--env-kwargs", "num_tasks:5"])[-3:] == [
        "--eval-env-kwargs",
        "num_tasks:5",
        "split:'test'",
    ]
    assert meta_test_defaults("train", ["--eval-env-kwargs", "split:'train'"]) == ["--eval-env-kwargs", "split:'train'"]
    # The entry's train split reaches the held-out env: PointGoal's test goals are drawn after its 200 train goals.
    entry_args = ["--env", ENV_ID, "-conf", str(ZOO_CONFIGS / "elue.yml")]
    assert meta_test_defaults("train", entry_args)[-3:] == ["--eval-env-kwargs", "num_train_tasks:200", "split:'test'"]
    enjoy_args = ["--env-kwargs", "num_tasks:5", "--env", ENV_ID]
    assert meta_test_defaults("enjoy", enjoy_args) == ["--env", ENV_ID, "--env-kwargs", "num_tasks:5", "split:'test'"]
    assert meta_test_defaults("enjoy", ["--env-kwargs", "split:'train'"]) == ["--env-kwargs", "split:'train'"]
    with pytest.raises(SystemExit, match="in full"):
        meta_test_defaults("enjoy", ["--env-kw", "num_tasks:5"])


def test_trial_id_the_zoo_would_ignore_fails():
    with pytest.raises(SystemExit, match="trial 0"):
        check_trial_id(["--trial-id", "0", "--storage", "sqlite:///s.db", "--study-name", "s"])
    with pytest.raises(SystemExit, match="--study-name"):
        check_trial_id(["--trial-id", "3", "--storage", "sqlite:///s.db"])
    check_trial_id(["--trial-id", "3", "--storage", "sqlite:///s.db", "--study-name", "s"])


def test_train_writes_the_zoo_run_folder(trained):
    run = trained / "logs" / "elue" / f"{RUN_NAME}_1"
    model = ELUE.load(run / f"{RUN_NAME}.zip")
    assert model.num_timesteps == 200 and model.gamma == POINT_GOAL_HYPERPARAMS["gamma"]
    assert model.policy.latent_dim == 5 and model.learning_starts == 100  # the YAML, then --hyperparams
    assert (run / "best_model.zip").is_file() and (run / "rl_model_200_steps.zip").is_file()
    monitor = (run / "0.monitor.csv").read_text().splitlines()
    assert monitor[1] == "r,l,t,is_success,task_id" and len(monitor) > 2  # the YAML's monitor_kwargs
    assert load_yaml(run / RUN_NAME / "config.yml")["max_context"] == POINT_GOAL_HYPERPARAMS["max_context"]
    saved_args = load_yaml(run / RUN_NAME / "args.yml")
    # the EvalCallback scores the held-out goals of the entry's draw: the test split after its 200 train goals
    assert saved_args["eval_env_kwargs"] == {"num_train_tasks": 200, "split": "test"}
    assert model.train_task_draw == {"num_train_tasks": 200, "num_test_tasks": 24, "task_seed": 0}
    assert saved_args["conf_file"] == str(ZOO_CONFIGS / "elue.yml"), "no -conf: the package's YAML"
    assert len(np.load(run / "evaluations.npz")["timesteps"]) == 2  # the EvalCallback ran at steps 100 and 200


def test_enjoy_runs_the_saved_model_headless_without_no_render(trained, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    output = zoo("enjoy", "--algo", "elue", "--env", ENV_ID, "-f", "logs", "-n", "45", cwd=trained)
    assert "2 Episodes" in output  # 20-step episodes


def test_enjoy_renders_where_a_display_is(monkeypatch):
    from sb3_elue.zoo import headless_enjoy

    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("DISPLAY", ":0")
    assert headless_enjoy(["--algo", "elue"]) == ["--algo", "elue"]
    monkeypatch.delenv("DISPLAY")
    assert headless_enjoy(["--algo", "elue"]) == ["--algo", "elue", "--no-render"]


def test_enjoy_carries_the_belief_state(trained, monkeypatch):
    """The zoo's enjoy passes each step's returned state back into predict, so the belief accumulates."""
    calls = []
    predict = ELUE.predict

    def spy(self, observation, state=None, episode_start=None, deterministic=False):
        action, new_state = predict(self, observation, state, episode_start, deterministic)
        calls.append((state, new_state))
        return action, new_state

    monkeypatch.setattr(ELUE, "predict", spy)
    monkeypatch.setattr(sys, "argv", ["sb3_elue.zoo"])  # main() rewrites it for the zoo's parser
    monkeypatch.chdir(trained)
    main(["enjoy", "--algo", "elue", "--env", ENV_ID, "-f", "logs", "-n", "30", "--no-render", "--verbose", "0"])
    assert len(calls) == 30 and calls[0][0] is None
    assert all(state is previous for (state, _), (_, previous) in zip(calls[1:], calls[:-1], strict=True))
    counts = [float(new_state[1].sum()) for _, new_state in calls]
    assert counts[:3] == [0.0, 1.0, 2.0]  # a new task (no transition yet), then one transition more per step


def test_help_lists_the_commands_and_what_differs(capsys):
    output = zoo("--help", cwd=ROOT)
    for text in ("train", "enjoy", "-conf", "sb3_elue/zoo_configs", "split:'test'", "--trial-id", "-optimize"):
        assert text in output, text
    assert all(flag in output for flag in READ_FLAGS["train"]), "every flag to write in full is named"
    main(["-h"])
    assert capsys.readouterr().out.strip() == output.strip()
    for argv in ([], ["fit"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert "{train,enjoy}" in capsys.readouterr().err


def test_conf_defaults_to_the_package_yaml():
    def added(*args: str) -> list[str]:
        """What the launcher appends to these train arguments."""
        result = with_default_config(list(args))
        assert result[: len(args)] == list(args)
        return result[len(args) :]

    assert added("--algo", "elue", "--env", ENV_ID) == ["-conf", str(ZOO_CONFIGS / "elue.yml")]
    assert added("--env", "sb3_elue/ML1-reach-v3", "--algo", "pearl") == ["-conf", str(ZOO_CONFIGS / "pearl.yml")]
    assert added("--algo", "ppo_lstm", "--env", ENV_ID) == ["-conf", str(ZOO_CONFIGS / "rl2.yml")], "RL2 on our tasks"
    assert added("--algo", "ppo_lstm", "--env", "CartPole-v1") == [], "the zoo's own hyperparams/ppo_lstm.yml"
    assert added("--algo", "sac", "--env", ENV_ID) == [] and added("--env", ENV_ID) == [], "the zoo's algorithms"
    for given in (["-conf", "mine.yml"], ["--conf-file", "mine.yml"], ["--conf-file=mine.yml"]):
        assert added("--algo", "elue", *given) == []
    with pytest.raises(SystemExit, match="write --conf-file in full"):
        with_default_config(["--algo", "elue", "--conf", "mine.yml"])
    with pytest.raises(SystemExit, match="write --algo in full"):
        with_default_config(["--alg", "elue"])


def test_zoo_configs_are_package_data():
    """One copy of the YAMLs, inside the package (an installed sb3_elue has them); zoo_configs/ links to it."""
    assert (ROOT / "zoo_configs").is_symlink() and (ROOT / "zoo_configs").resolve() == ZOO_CONFIGS
    names = {path.name for path in ZOO_CONFIGS.glob("*.yml")}
    assert {"elue.yml", "pearl.yml", "rl2.yml"} <= names
    setup = configparser.ConfigParser()
    setup.read(ROOT / "setup.cfg")
    patterns = setup["options.package_data"]["sb3_elue"].replace(",", " ").split()
    packaged = {Path(path).name for pattern in patterns for path in glob.glob(str(ZOO_CONFIGS.parent / pattern))}
    assert names <= packaged, "setup.cfg's package_data ships every YAML"


def test_plots_draw_the_zoo_run(trained, tmp_path):
    """The zoo's 0.monitor.csv (JSON first line, is_success and task_id columns) and evaluations.npz as curves."""
    run = trained / "logs" / "elue" / f"{RUN_NAME}_1"
    plots.main(["monitor", str(run), "--out", str(tmp_path / "monitor.png")])
    plots.main(["evaluations", str(run), "--out", str(tmp_path / "evaluations.png")])
    for name in ("monitor.png", "evaluations.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    rows = (run / "0.monitor.csv").read_text().splitlines()[2:]
    returns, lengths = (np.array([float(row.split(",")[i]) for row in rows]) for i in (0, 1))
    figure = plots.plot_monitor([run / "0.monitor.csv"])
    returns_panel, success_panel = figure.axes
    (line,) = returns_panel.get_lines()
    assert line.get_label() == f"{RUN_NAME}_1", "labelled by the run folder"
    np.testing.assert_array_equal(line.get_xdata(), np.cumsum(lengths))  # steps when each episode ended
    np.testing.assert_allclose(line.get_ydata(), returns)
    assert set(success_panel.get_lines()[0].get_ydata()) <= {0.0, 1.0}, "is_success, True / False as 1 / 0"

    evaluations = np.load(run / "evaluations.npz")
    (line, _) = (ax.get_lines()[0] for ax in plots.plot_evaluations([run]).axes)
    np.testing.assert_array_equal(line.get_xdata(), [100, 200])
    np.testing.assert_allclose(line.get_ydata(), evaluations["results"].mean(axis=1))


def test_adapt_cli_takes_a_zoo_run_folder(tmp_path):
    """A zoo run with 2 envs and its own env kwargs, adapted by naming its folder: nothing is retyped."""
    from sb3_elue.adapt import main as adapt_main

    zoo(*train_args("-f", "logs", "--seed", "4", "-params", "n_envs:2", "--env-kwargs", "max_episode_steps:15"), cwd=tmp_path)
    common = ["-f", str(tmp_path / "logs"), "--algo", "elue", "--env", ENV_ID, "--timesteps", "45", "--out", str(tmp_path)]
    result = adapt_main([*common, "--mode", "inference", "--no-save"])
    assert result["lengths"] == [15, 15, 15], "the run's max_episode_steps, read from its args.yml"
    overridden = adapt_main([*common, "--mode", "inference", "--no-save", "--env-kwargs", "max_episode_steps:9"])
    assert overridden["lengths"] == [9] * 5, "--env-kwargs update the run's"


@pytest.mark.parametrize("option", ["normalize:True", "frame_stack:2"])
def test_zoo_options_that_break_the_belief_are_refused(tmp_path, option):
    result = subprocess.run(
        [sys.executable, "-m", "sb3_elue.zoo", *train_args("-params", option)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0
    assert "drop 'normalize' / 'frame_stack' from the YAML entry" in result.stderr
