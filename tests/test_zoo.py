"""RL Zoo integration: the zoo's own train / enjoy / optimize run ELUE from zoo_configs/elue.yml (via subprocesses, with
the registries set exactly as a user's ``python -m sb3_elue.zoo`` sets them), plus the YAML and the search space."""

import inspect
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml

from sb3_elue import ELUE, BeliefPolicy
from sb3_elue.demo import ENV_ID, POINT_GOAL_HYPERPARAMS
from sb3_elue.zoo import check_trial_id, convert_elue_params, main, meta_test_defaults, sample_elue_params

CONFIG = Path(__file__).resolve().parents[1] / "zoo_configs" / "elue.yml"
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


def zoo(*args: str, cwd: Path) -> str:
    """Run ``python -m sb3_elue.zoo`` as a user does; fail with its output."""
    result = subprocess.run(
        [sys.executable, "-m", "sb3_elue.zoo", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def train_args(*args: str) -> list[str]:
    return ["train", "--algo", "elue", "--env", ENV_ID, "-conf", str(CONFIG), *TINY, *args]


def load_yaml(path: Path) -> dict:
    with open(path) as file:
        return yaml.load(file, Loader=yaml.UnsafeLoader)  # the zoo saves OrderedDicts


@pytest.fixture(scope="module")
def config() -> dict:
    with open(CONFIG) as file:
        return yaml.safe_load(file)  # as the zoo reads it


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A run of the zoo's train from the YAML, with the zoo's evaluation and a checkpoint."""
    root = tmp_path_factory.mktemp("zoo")
    zoo(*train_args("-f", "logs", "--seed", "3", "--eval-freq", "100", "--eval-episodes", "2", "--save-freq", "100"), cwd=root)
    return root


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, str, str, list[str]]:
    """Two optimize workers started at once on one sqlite study, 2 trials each."""
    root = tmp_path_factory.mktemp("optimize")
    storage, name = f"sqlite:///{root / 'study.db'}", "point-goal"
    # Create the study before the workers, as docs/zoo.md says (two processes creating an sqlite schema at once race).
    optuna.create_study(storage=storage, study_name=name, direction="maximize")
    args = train_args(
        *("-f", "logs", "-optimize", "--n-trials", "2", "--storage", storage, "--study-name", name),
        *("--eval-episodes", "2", "--pruner", "none", "--no-optim-plots"),
    )
    # Each worker its own seed (workers with the same seed would sample the same trials) and log file (a full pipe
    # would stall a worker until the other ends).
    logs = [root / f"worker{seed}.log" for seed in (1, 2)]
    workers = []
    for seed, log in enumerate(logs, start=1):
        with open(log, "w") as file:
            command = [sys.executable, "-m", "sb3_elue.zoo", *args, "--seed", str(seed)]
            workers.append(subprocess.Popen(command, cwd=root, stdout=file, stderr=subprocess.STDOUT))
    for worker, log in zip(workers, logs, strict=True):
        assert worker.wait(timeout=120) == 0, log.read_text()[-3000:]
    return root, storage, name, [log.read_text() for log in logs]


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


def test_point_goal_entry_is_the_demo_setting(config):
    """The YAML's PointGoal entry is demo.POINT_GOAL_HYPERPARAMS with ELUE's defaults for every other argument."""
    hyperparams = {k: v for k, v in config[ENV_ID].items() if k not in ZOO_KEYS | {"policy"}}
    hyperparams["policy_kwargs"] = eval(hyperparams["policy_kwargs"])
    defaults = {name: p.default for name, p in inspect.signature(ELUE).parameters.items()}
    assert hyperparams == {**{k: defaults[k] for k in hyperparams}, **POINT_GOAL_HYPERPARAMS}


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
    assert load_yaml(run / RUN_NAME / "args.yml")["eval_env_kwargs"] == {"split": "test"}
    assert len(np.load(run / "evaluations.npz")["timesteps"]) == 2  # the EvalCallback ran at steps 100 and 200


def test_enjoy_runs_the_saved_model(trained):
    output = zoo("enjoy", "--algo", "elue", "--env", ENV_ID, "-f", "logs", "-n", "45", "--no-render", cwd=trained)
    assert "2 Episodes" in output  # 20-step episodes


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


def test_optimize_workers_share_one_study(study):
    _, storage, name, outputs = study
    assert [output.count("finished with value") for output in outputs] == [2, 2]
    trials = optuna.load_study(study_name=name, storage=storage).trials
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    assert all("kl_weight" in t.params and "latent_dim" in t.params for t in trials)


def test_trial_id_retrains_a_stored_trial(study):
    root, storage, name, _ = study
    zoo(
        *train_args("-f", "retrain", "--storage", storage, "--study-name", name, "--trial-id", "1", "--eval-freq", "-1"),
        cwd=root,
    )
    params = optuna.load_study(study_name=name, storage=storage).trials[1].params
    model = ELUE.load(root / "retrain" / "elue" / f"{RUN_NAME}_1" / f"{RUN_NAME}.zip")
    expected = convert_elue_params(params)
    assert model.kl_weight == params["kl_weight"] and model.max_context == params["max_context"]
    assert model.batch_size == expected["batch_size"] and model.policy.latent_dim == params["latent_dim"]
    assert model.policy.net_arch == expected["policy_kwargs"]["net_arch"]
