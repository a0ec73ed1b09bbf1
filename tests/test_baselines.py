"""RL2 and the Oracle (sb3_elue.baselines) and benchmarks/sample_efficiency.py."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from gymnasium import spaces
from rl_zoo3.utils import get_wrapper_class
from sb3_contrib import RecurrentPPO
from scripts import load_benchmark
from stable_baselines3 import SAC
from tiny import ENV_ID

import sb3_elue
from sb3_elue import MetaTaskEnv, make_meta_vec_env
from sb3_elue.baselines import (
    RL2_POINT_GOAL_HYPERPARAMS,
    RL2_POINT_GOAL_N_ENVS,
    TaskObservedEnv,
    TrialEnv,
    evaluate_trials,
    make_oracle_vec_env,
    make_rl2_vec_env,
)
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.demo import ORACLE_POINT_GOAL_HYPERPARAMS
from sb3_elue.envs.metaworld import MetaWorldEnv
from sb3_elue.envs.mujoco import AntFwdBackEnv, HalfCheetahVelEnv, HumanoidDirEnv
from sb3_elue.envs.point import PointGoalEnv, PointRotationEnv
from sb3_elue.envs.rand_params import HopperRandParamsEnv, Walker2dRandParamsEnv
from sb3_elue.envs.vec_env import unwrap_meta_env

ROOT = Path(__file__).resolve().parents[1]
N_TEST_TASKS = 10


def test_trial_env_observation_layout_and_trial_is_one_episode():
    env = TrialEnv(gym.make(ENV_ID, episodes_per_task=3, max_episode_steps=4, seed=0))
    assert env.observation_space.shape == (2 + 2 + 1 + 1,)
    obs, info = env.reset()
    assert np.all(obs[2:] == 0.0) and info["episode_returns"] == []  # new task: no previous action or reward
    goal = unwrap_meta_env(env).tasks[unwrap_meta_env(env).task_ids.index(info["task_id"])]
    action = np.array([0.5, -1.0], dtype=np.float32)
    rewards, flags = [], []
    for step in range(12):
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        flags.append(obs[-1])
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(obs[2:4], action)  # the previous action, normalised (here the identity)
        assert obs[4] == pytest.approx(reward)  # the previous reward
        if step in (3, 7):  # an inner episode ended: hidden but for the flag; the state starts over
            assert not (terminated or truncated) and obs[-1] == 1.0
            np.testing.assert_allclose(obs[:2], 0.0)
            np.testing.assert_allclose(info["episode_returns"], [sum(rewards[i : i + 4]) for i in range(0, step + 1, 4)])
        else:
            assert obs[-1] == 0.0
        assert (terminated or truncated) == (step == 11)
    assert truncated and not terminated
    np.testing.assert_allclose(info["episode_returns"], [sum(rewards[i : i + 4]) for i in (0, 4, 8)])
    assert len(info["episode_successes"]) == 3 and "is_success" in info
    position = np.array([0.05, -0.1]) * 4
    assert rewards[3] == pytest.approx(-np.linalg.norm(position - goal), rel=1e-5)
    assert sum(flags) == 2
    _, info = env.reset()
    assert info["episode_in_task"] == 0 and info["episode_returns"] == []


def test_trial_env_reset_mid_trial_starts_a_new_task():
    env = TrialEnv(gym.make(ENV_ID, episodes_per_task=3, max_episode_steps=4, seed=0))
    env.reset()
    for _ in range(5):  # into the second inner episode
        env.step(env.action_space.sample())
    obs, info = env.reset()
    assert info["episode_in_task"] == 0 and np.all(obs[2:] == 0.0)


def test_task_observed_env_point_goal():
    env = TaskObservedEnv(gym.make(ENV_ID, split="test", seed=0))
    assert env.observation_space.shape == (4,)
    meta = unwrap_meta_env(env)
    for task in (0, 1):
        obs, _ = env.reset(options={"task": task})
        np.testing.assert_allclose(obs, [0.0, 0.0, *meta.tasks[task]])
        obs, *_ = env.step(np.ones(2, dtype=np.float32))
        np.testing.assert_allclose(obs, [0.1, 0.1, *meta.tasks[task]], rtol=1e-6)
        obs, _ = env.reset()  # the second episode of the trial: same task
        np.testing.assert_allclose(obs[2:], meta.tasks[task])


def test_every_built_in_family_has_its_task_vector():
    """The families say what their tasks are (sb3_elue.envs.meta_env.TaskVectorFamily), next to their env."""
    dims = {PointGoalEnv: 2, PointRotationEnv: 2, HalfCheetahVelEnv: 1, AntFwdBackEnv: 1, HumanoidDirEnv: 2, MetaWorldEnv: 3}
    for family, dim in dims.items():
        assert family.task_vector_dim == dim and callable(family.current_task_vector), family.__name__
    for family in (HopperRandParamsEnv, Walker2dRandParamsEnv):  # sized by the model: tests/test_rand_params.py
        assert isinstance(family.task_vector_dim, property) and callable(family.current_task_vector), family.__name__


def test_task_observed_env_metaworld_goal():
    pytest.importorskip("metaworld")
    env = TaskObservedEnv(gym.make("sb3_elue/ML1-reach-v3", num_tasks=2, seed=0))
    assert env.observation_space.shape == (39 + 3,)
    goals = []
    for task in (0, 1):
        obs, _ = env.reset(options={"task": task})
        goals.append(obs[-3:])
        np.testing.assert_allclose(obs[-3:], unwrap_meta_env(env).env.unwrapped.sawyer_env._target_pos, rtol=1e-6)
        np.testing.assert_allclose(obs[36:39], 0.0)  # the state's own goal slots stay hidden
    assert not np.allclose(goals[0], goals[1])


class _Unknown(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def set_task(self, task):
        pass


def test_task_observed_env_unknown_family():
    with pytest.raises(KeyError, match=r"No task vector for the family _Unknown.*`current_task_vector\(\)`"):
        TaskObservedEnv(MetaTaskEnv(_Unknown(), [0, 1]))


def _same_protocol_as_elue(evaluation):
    reference = evaluate_meta(_ZeroAgent(), make_meta_vec_env(ENV_ID, split="test", seed=1), N_TEST_TASKS)
    assert evaluation.returns.shape == (N_TEST_TASKS, 3)
    assert evaluation.task_ids == reference.task_ids


class _ZeroAgent:
    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.zeros((1, 2), dtype=np.float32), state


@pytest.mark.slow
def test_rl2_learns_saves_loads_predicts(tmp_path):
    test_env = make_rl2_vec_env(ENV_ID, n_envs=1, split="test", seed=1)
    model = RecurrentPPO("MlpLstmPolicy", make_rl2_vec_env(ENV_ID, seed=0), seed=0, **RL2_POINT_GOAL_HYPERPARAMS)
    untrained = evaluate_trials(model, test_env, N_TEST_TASKS)
    model.learn(5_760)  # 6 rollouts of 8 envs x 120 steps
    trained = evaluate_trials(model, test_env, N_TEST_TASKS)
    print(f"RL2 first-episode return: untrained {untrained.mean[0]:.2f}, trained {trained.mean[0]:.2f}")
    assert trained.mean[0] > untrained.mean[0] + 1.5
    _same_protocol_as_elue(trained)

    model.save(tmp_path / "rl2")
    loaded = RecurrentPPO.load(tmp_path / "rl2", env=test_env)
    obs = test_env.reset()
    start = np.ones(1, dtype=bool)
    actions, states = model.predict(obs, state=None, episode_start=start, deterministic=True)
    loaded_actions, loaded_states = loaded.predict(obs, state=None, episode_start=start, deterministic=True)
    np.testing.assert_allclose(actions, loaded_actions)
    np.testing.assert_allclose(states[0], loaded_states[0])
    np.testing.assert_allclose(evaluate_trials(loaded, test_env, 2).returns, trained.returns[:2])


@pytest.mark.slow
def test_oracle_learns_saves_loads_predicts(tmp_path):
    test_env = make_oracle_vec_env(ENV_ID, split="test", seed=1)
    model = SAC("MlpPolicy", make_oracle_vec_env(ENV_ID, seed=0), seed=0, **ORACLE_POINT_GOAL_HYPERPARAMS)
    untrained = evaluate_trials(model, test_env, N_TEST_TASKS)
    model.learn(2_500)
    trained = evaluate_trials(model, test_env, N_TEST_TASKS)
    print(f"Oracle first-episode return: untrained {untrained.mean[0]:.2f}, trained {trained.mean[0]:.2f}")
    assert trained.mean[0] > untrained.mean[0] + 3.0
    _same_protocol_as_elue(trained)

    model.save(tmp_path / "oracle")
    loaded = SAC.load(tmp_path / "oracle", env=test_env)
    obs = test_env.reset()
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    np.testing.assert_allclose(evaluate_trials(loaded, test_env, 2).returns, trained.returns[:2])


def test_rl2_zoo_config_matches_the_defaults():
    with open(ROOT / "zoo_configs" / "rl2.yml") as file:
        entry = yaml.safe_load(file)[ENV_ID]
    wrap = get_wrapper_class(entry)  # how the zoo reads env_wrapper
    assert wrap is not None and isinstance(wrap(gym.make(ENV_ID)), TrialEnv)
    assert entry["n_envs"] == RL2_POINT_GOAL_N_ENVS and entry["policy"] == "MlpLstmPolicy"
    hyperparams = {k: v for k, v in entry.items() if k not in ("n_timesteps", "policy", "n_envs", "env_wrapper", "env_kwargs")}
    hyperparams["policy_kwargs"] = eval(hyperparams["policy_kwargs"])  # the zoo evals it the same way
    assert hyperparams == RL2_POINT_GOAL_HYPERPARAMS
    assert entry["env_kwargs"]["episodes_per_task"] == make_rl2_vec_env(ENV_ID, n_envs=1).envs[0].unwrapped.episodes_per_task


@pytest.mark.slow
def test_sample_efficiency_benchmark_end_to_end(tmp_path):
    algos = ["elue", "nobelupdate", "oracle", "sac", "rl2", *(["pearl"] if hasattr(sb3_elue, "PEARL") else [])]
    command = [sys.executable, str(ROOT / "benchmarks" / "sample_efficiency.py"), "--env", ENV_ID, "--algos", *algos]
    command += [
        "--steps",
        "300",
        "--seeds",
        "1",
        "--jobs",
        "2",
        "--eval-every",
        "150",
        "--eval-tasks",
        "2",
        "--out",
        str(tmp_path),
        "--override",
        'sac={"learning_starts": 50}',
    ]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["algos"]) == algos
    for name in algos:
        (run,) = results["algos"][name]["runs"]
        assert [point["steps"] for point in run["curve"]] == [0, 150, 300]
        assert np.array(run["curve"][-1]["returns"]).shape == (2, 3)
    assert results["algos"]["nobelupdate"]["runs"][0]["run"] == "elue"  # evaluated on the elue run
    assert results["overrides"]["sac"] == {"learning_starts": 50} and results["overrides"]["elue"] == {}
    entry_split = {"num_train_tasks": 200}  # the zoo entry's, recorded whatever --config
    assert results["task_kwargs"] == {"train": entry_split, "held_out": entry_split}
    partial = json.loads((tmp_path / "runs" / "elue_seed0.json").read_text())  # written after every evaluation
    assert partial["curves"]["nobelupdate"] == results["algos"]["nobelupdate"]["runs"][0]["curve"]
    table = (tmp_path / "results.md").read_text()
    assert all(f"| {results['algos'][name]['label']} |" in table for name in algos)
    assert (tmp_path / "sample_efficiency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --summarise rebuilds the outputs from the per-run JSONs alone (as after a run cut short): the same curves
    command = [sys.executable, str(ROOT / "benchmarks" / "sample_efficiency.py"), "--summarise", str(tmp_path)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert completed.returncode == 0, completed.stderr[-3000:]
    summary = json.loads((tmp_path / "results.json").read_text())
    for name in algos:
        assert summary["algos"][name]["runs"][0]["curve"] == results["algos"][name]["runs"][0]["curve"]
    assert summary["random"] == results["random"] and summary["task_kwargs"] == results["task_kwargs"]


def test_sample_efficiency_env_kwargs_reach_the_train_and_test_envs():
    """--env-kwargs over the zoo entry's: every algorithm's train env and its held-out env get them (PointGoal draws
    its test split after the train split, so both must know the train split's size)."""
    benchmark = load_benchmark("meta_algorithms")
    model = benchmark.ALGOS["noemb"].build(ENV_ID, 0, "zoo", {"num_train_tasks": 7}, learning_starts=10)
    train_goals = unwrap_meta_env(model.env.envs[0]).tasks
    assert len(train_goals) == 7
    test_goals = unwrap_meta_env(benchmark.ALGOS["oracle"].make_eval_env(ENV_ID, 0, {"num_train_tasks": 7}).envs[0]).tasks
    default_test_goals = unwrap_meta_env(benchmark.ALGOS["elue"].make_eval_env(ENV_ID, 0, None).envs[0]).tasks
    assert not np.allclose(np.asarray(test_goals[:3]), np.asarray(default_test_goals[:3]))
    assert not any(np.allclose(goal, train) for goal in test_goals for train in train_goals)
    # Without them, the zoo entry's train split (200 goals) for training, and its held-out goals for every method.
    entry_goals = unwrap_meta_env(benchmark.ALGOS["noemb"].build(ENV_ID, 0, "zoo", None).env.envs[0]).tasks
    assert len(entry_goals) == 200
    # --config defaults sets the hyperparameters only: the tasks stay the entry's
    defaults_goals = unwrap_meta_env(benchmark.ALGOS["noemb"].build(ENV_ID, 0, "defaults", None).env.envs[0]).tasks
    assert np.array_equal(np.asarray(defaults_goals), np.asarray(entry_goals))
    for name in ("elue", "oracle", "rl2"):
        held_out = unwrap_meta_env(benchmark.ALGOS[name].make_eval_env(ENV_ID, 0, None).envs[0]).tasks
        assert not any(np.allclose(goal, train) for goal in held_out for train in entry_goals), name


def test_sample_efficiency_resumes_a_run_from_its_checkpoint(tmp_path, monkeypatch):
    """--checkpoints keeps the latest model and buffer; --resume goes on from it to a larger --steps, curves kept."""
    arguments = ["--env", ENV_ID, "--algos", "elue", "--seeds", "1", "--jobs", "1", "--eval-every", "100"]
    arguments += ["--eval-tasks", "1", "--out", str(tmp_path)]
    override = ["--override", 'elue={"learning_starts": 50, "initial_embedding_steps": 10}']

    def run(*extra: str) -> subprocess.CompletedProcess:
        command = [sys.executable, str(ROOT / "benchmarks" / "sample_efficiency.py"), *arguments, *extra]
        return subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)

    first = run("--steps", "200", "--checkpoints", *override)
    assert first.returncode == 0, first.stderr[-3000:]
    before = json.loads((tmp_path / "results.json").read_text())["algos"]["elue"]["runs"][0]["curve"]
    names = sorted(path.name for path in (tmp_path / "checkpoints").iterdir())
    assert names == ["elue_seed0_200_steps.zip", "elue_seed0_200_steps_replay_buffer.pkl"]  # only the latest kept

    # Refused before any run is built, so in process: the benchmark's main, as the command line calls it
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    benchmark = importlib.import_module("sample_efficiency")
    with pytest.raises(ValueError, match="resume a run with the arguments it was launched with"):
        benchmark.main([*arguments, "--steps", "300", "--resume", "--override", 'elue={"learning_starts": 60}'])
    with pytest.raises(ValueError, match="env_kwargs"):
        benchmark.main([*arguments, "--steps", "300", "--resume", *override, "--env-kwargs", '{"num_train_tasks": 30}'])

    resumed = run("--steps", "300", "--resume", *override)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    after = json.loads((tmp_path / "results.json").read_text())["algos"]["elue"]["runs"][0]["curve"]
    assert after[:3] == before and [point["num_timesteps"] for point in after] == [0, 100, 200, 300]
    assert after[3]["mean"] != before[2]["mean"]  # it trained on from the checkpoint
    names = sorted(path.name for path in (tmp_path / "checkpoints").iterdir())
    assert names == ["elue_seed0_300_steps.zip", "elue_seed0_300_steps_replay_buffer.pkl"]
    model = sb3_elue.ELUE.load(tmp_path / "checkpoints" / "elue_seed0_300_steps.zip")
    assert model.num_timesteps == 300
