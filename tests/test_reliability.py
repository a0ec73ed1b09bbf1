"""
Reliability: checkpoints resume the run exactly, saves are atomic (a SIGKILL mid-write leaves the previous file),
bad input fails with an error that says what is wrong and what to do, and a seed fixes the whole run on CPU.
"""

import contextlib
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import time
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.logger import KVWriter, Logger
from tiny import ENV_ID, TINY

from sb3_elue import ELUE, MultiTaskReplayBuffer, make_meta_vec_env
from sb3_elue.common.save_util import METADATA_NAME, get_rng_state
from sb3_elue.envs import MetaTaskEnv
from sb3_elue.envs.point import PointGoalEnv

N_ENVS = 2
STOP, MORE = 100, 60  # the run is checkpointed (or stopped) after STOP steps, then goes on for MORE
TESTS = pathlib.Path(__file__).parent


def make_env(n_envs: int = N_ENVS):
    return make_meta_vec_env(ENV_ID, n_envs=n_envs, seed=0)


class Recorder(KVWriter):
    """Keeps every logged row (the learning curve), wall-clock entries left out."""

    def __init__(self):
        self.rows: list[dict] = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append({k: v for k, v in key_values.items() if k not in ("time/fps", "time/time_elapsed")})


def recorded(model: ELUE) -> list[dict]:
    recorder = Recorder()
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    return recorder.rows


class StopAt(BaseCallback):
    """Stops learn() at a step, at the point of the step where a CheckpointCallback saves (as a kill would)."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        return self.num_timesteps < self.step


@contextlib.contextmanager
def global_rng_kept():
    """Keeps the global RNG states across the block, whatever it does (load() sets those of its checkpoint)."""
    states = random.getstate(), np.random.get_state(), th.get_rng_state()
    yield
    random.setstate(states[0])
    np.random.set_state(states[1])
    th.set_rng_state(states[2])


def parameters(model: ELUE) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def assert_same_training_state(first: ELUE, second: ELUE) -> None:
    """Counters, parameters, optimizer states and every task's buffer identical."""
    for name in ("num_timesteps", "_n_updates", "_n_embedding_updates", "_episode_num"):
        assert getattr(first, name) == getattr(second, name), name
    assert th.equal(parameters(first), parameters(second))
    for name in ("actor", "critic", "embedding"):
        states = [getattr(model, name).optimizer.state_dict()["state"] for model in (first, second)]
        assert states[0].keys() == states[1].keys() and len(states[0]) > 0
        for key, state in states[0].items():
            assert all(th.equal(value, states[1][key][field]) for field, value in state.items())
    assert first.replay_buffer.size() == first.num_timesteps, "every step's transitions are in the buffer"
    assert_same_buffer(first.replay_buffer, second.replay_buffer)


def assert_same_buffer(first: MultiTaskReplayBuffer, second: MultiTaskReplayBuffer, prefix: bool = False) -> None:
    """
    Same tasks with the same transitions; with ``prefix``, each of ``first``'s tasks is the beginning of the same
    task in ``second``, which may hold more (transitions and tasks).
    """
    tasks = first.task_ids().tolist()
    assert set(tasks) <= set(second.task_ids().tolist()) if prefix else tasks == second.task_ids().tolist()
    for task in tasks:
        for mine, theirs in zip(first.task_transitions(task), second.task_transitions(task), strict=True):
            assert th.equal(mine, theirs[:, : mine.shape[1]] if prefix else theirs)


# ------------------------------------------------------------------------------------------- resume and determinism
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_elue):
    """A run of STOP + MORE steps that writes a checkpoint (model and replay buffer) at step STOP."""
    folder = tmp_path_factory.mktemp("checkpoints")
    model = tiny_elue(n_envs=N_ENVS)
    rows = recorded(model)
    checkpoint = CheckpointCallback(STOP // N_ENVS, str(folder), name_prefix="elue", save_replay_buffer=True)
    model.learn(STOP + MORE, callback=checkpoint, log_interval=1)
    return model, rows, folder


def test_same_seed_same_learning_curve_parameters_and_buffers(uninterrupted, tiny_elue):
    # The other run wrote checkpoints: saving draws no random number, so it leaves the run unchanged too.
    first, first_rows, _ = uninterrupted
    second = tiny_elue(n_envs=N_ENVS)
    second_rows = recorded(second)
    second.learn(STOP + MORE, log_interval=1)
    assert len(first_rows) > 3 and any("train/q_loss" in row for row in first_rows)
    assert first_rows == second_rows
    assert th.equal(parameters(first), parameters(second))
    assert_same_buffer(first.replay_buffer, second.replay_buffer)


def test_checkpoint_resumes_the_run_exactly(uninterrupted, tiny_elue):
    """
    The env cannot be saved, so a resumed run starts new episodes (SB3 resets the env on load): it is compared with
    the same run stopped at the checkpoint's step and continued on a new env of the same seed, in one process.
    """
    original, _, folder = uninterrupted
    stopped = tiny_elue(n_envs=N_ENVS)
    stopped.learn(STOP + MORE, callback=StopAt(STOP))
    with global_rng_kept():  # for the stopped run, which goes on below
        resumed = ELUE.load(folder / f"elue_{STOP}_steps.zip", env=make_env())
        resumed.load_replay_buffer(folder / f"elue_replay_buffer_{STOP}_steps.pkl")
    assert resumed.num_timesteps == STOP
    assert_same_training_state(stopped, resumed)
    # The checkpoint's buffer is the uninterrupted run's first STOP steps, task by task.
    assert_same_buffer(resumed.replay_buffer, original.replay_buffer, prefix=True)

    stopped_rows = recorded(stopped)
    stopped.set_env(make_env())
    stopped.learn(MORE, reset_num_timesteps=False, log_interval=1)
    # load() restores the global RNG states saved in the checkpoint, so it must come after the other run's learn().
    resumed = ELUE.load(folder / f"elue_{STOP}_steps.zip", env=make_env())
    resumed.load_replay_buffer(folder / f"elue_replay_buffer_{STOP}_steps.pkl")
    resumed_rows = recorded(resumed)
    resumed.learn(MORE, reset_num_timesteps=False, log_interval=1)
    assert resumed.num_timesteps == original.num_timesteps == STOP + MORE
    assert stopped_rows == resumed_rows and len(resumed_rows) > 1
    assert_same_training_state(stopped, resumed)
    # Against the uninterrupted run: as many transitions; one update fewer, that of the checkpoint's own step, which
    # SB3 runs after the callbacks (resuming a run stopped after learn() returned loses none).
    assert resumed.replay_buffer.size() == original.replay_buffer.size()
    assert resumed._n_updates == original._n_updates - 1


def test_load_restores_the_saved_rng_states_unless_given_a_new_seed(saved):
    saved_torch_state = json.loads(zipfile.ZipFile(saved).read(METADATA_NAME))["rng"]["torch"]
    th.manual_seed(123)
    ELUE.load(saved)
    assert get_rng_state(gym.spaces.Box(-1, 1))["torch"] == saved_torch_state
    ELUE.load(saved, seed=3)
    reseeded = th.get_rng_state()
    ELUE("BeliefPolicy", make_env(n_envs=1), seed=3, **TINY)  # seeds, then initialises the same networks
    assert th.equal(reseeded, th.get_rng_state())


def test_a_loaded_buffer_continues_with_another_number_of_envs(tmp_path, tiny_elue):
    model = tiny_elue(n_envs=2, learning_starts=10**6)
    model.learn(20)
    model.save_replay_buffer(tmp_path / "buffer")
    other = tiny_elue(n_envs=3, learning_starts=10**6)
    other.load_replay_buffer(tmp_path / "buffer")
    other.learn(9)
    assert other.replay_buffer.size() == 29


# -------------------------------------------------------------------------------------------------- atomic saves
CHILD = r"""
import pathlib, pickle, sys, time, types
import numpy as np
from stable_baselines3.common import save_util
from sb3_elue import ELUE, make_meta_vec_env

what, folder = sys.argv[1], pathlib.Path(sys.argv[2])
sys.path.insert(0, sys.argv[3])
from tiny import TINY

model = ELUE("BeliefPolicy", make_meta_vec_env("sb3_elue/PointGoal-v0", seed=0), seed=0, **TINY)


def stall(*args, **kwargs):  # a write that takes long: the parent kills the process now, mid-write
    (folder / "writing").touch()
    time.sleep(300)


def half_dump(obj, file, protocol):
    data = pickle.dumps(obj, protocol)
    file.write(data[: len(data) // 2])
    file.flush()
    stall()


for version in (1, 2, 3):  # version 3 is interrupted
    model.num_timesteps = version
    state = {"observation": np.full((1, 2), version, np.float32)}
    model.replay_buffer.add(state, state, np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{"task_id": 0}])
    if version == 3 and what == "model":
        save_util.get_system_info = stall  # SB3 calls it after writing the parameters, before closing the zip
    if version == 3 and what == "replay_buffer":
        save_util.pickle = types.SimpleNamespace(dump=half_dump, HIGHEST_PROTOCOL=pickle.HIGHEST_PROTOCOL)
    if what == "model":
        model.save(folder / "model")
    else:
        model.save_replay_buffer(folder / "buffer")
"""


@pytest.mark.slow
@pytest.mark.parametrize("what", ["model", "replay_buffer"])
def test_sigkill_during_a_save_leaves_the_previous_complete_file(tmp_path, what, tiny_elue):
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, what, str(tmp_path), str(TESTS)], env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "writing").exists():
            assert child.poll() is None, "the child process ended before its third save"
            assert time.monotonic() < deadline, "the child process never reached its third save"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=60) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
    if what == "model":
        assert ELUE.load(tmp_path / "model.zip").num_timesteps == 2, "the target is the last complete version"
    else:
        model = tiny_elue()
        model.load_replay_buffer(tmp_path / "buffer.pkl")
        assert model.replay_buffer.size() == 2, "the target is the last complete version"
    leftovers = list(tmp_path.glob(".*.tmp"))
    assert len(leftovers) == 1, "the interrupted write went to a temporary file"
    # which is itself recognised as incomplete
    if what == "model":
        with pytest.raises(ValueError, match="not a complete model zip"):
            ELUE.load(leftovers[0])
    else:
        with pytest.raises(ValueError, match="not a complete pickled replay buffer"):
            model.load_replay_buffer(leftovers[0])
        assert model.replay_buffer.size() == 2, "a failed load keeps the current buffer"


# ------------------------------------------------------------------------------------------------------- bad files
@pytest.fixture(scope="module")
def saved(tmp_path_factory, tiny_elue) -> pathlib.Path:
    path = tmp_path_factory.mktemp("saved") / "elue.zip"
    model = tiny_elue()
    th.rand(3), np.random.rand(3)  # the RNGs move on after seeding, as in training
    model.save(path)
    return path


def rewrite(source: pathlib.Path, target: pathlib.Path, entries: dict[str, bytes | None]) -> pathlib.Path:
    """A copy of the zip with some entries replaced (None: removed)."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for name in old.namelist():
            if name not in entries:
                new.writestr(name, old.read(name))
        for name, content in entries.items():
            if content is not None:
                new.writestr(name, content)
    return target


def test_truncated_or_corrupt_zip_is_a_clear_error(saved, tmp_path):
    content = saved.read_bytes()
    damaged = {
        "truncated_early": content[: len(content) // 3],
        "truncated_late": content[:-30],
        "flipped_byte": content[: len(content) // 2]
        + bytes([content[len(content) // 2] ^ 0xFF])
        + content[len(content) // 2 + 1 :],
        "not_a_zip": b"model weights, honestly",
    }
    for name, data in damaged.items():
        (tmp_path / f"{name}.zip").write_bytes(data)
        with pytest.raises(ValueError, match=r"is not a complete model zip .* truncated or corrupt"):
            ELUE.load(tmp_path / f"{name}.zip")


def test_zip_of_another_algorithm_or_a_newer_version_is_refused(saved, tmp_path):
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"not saved by ELUE: .*policy is defined in stable_baselines3\.sac\.policies"):
        ELUE.load(tmp_path / "sac")
    with zipfile.ZipFile(tmp_path / "empty.zip", "w") as archive:
        archive.writestr("notes.txt", "hello")
    with pytest.raises(ValueError, match=r"not a complete model zip \(it has no 'data' entry\)"):
        ELUE.load(tmp_path / "empty.zip")

    metadata = json.loads(zipfile.ZipFile(saved).read(METADATA_NAME))
    future = {**metadata, "format_version": 99, "sb3_elue_version": "9.0.0"}
    rewrite(saved, tmp_path / "future.zip", {METADATA_NAME: json.dumps(future).encode()})
    with pytest.raises(ValueError, match=r"saved by sb3_elue 9\.0\.0 in checkpoint format 99.*Upgrade sb3_elue"):
        ELUE.load(tmp_path / "future.zip")
    rewrite(saved, tmp_path / "pearl.zip", {METADATA_NAME: json.dumps({**metadata, "algorithm": "PEARL"}).encode()})
    with pytest.raises(ValueError, match=r"saved by PEARL, not ELUE: load it with PEARL\.load"):
        ELUE.load(tmp_path / "pearl.zip")
    # A zip written before sb3_elue added its metadata still loads.
    rewrite(saved, tmp_path / "older.zip", {METADATA_NAME: None})
    assert isinstance(ELUE.load(tmp_path / "older.zip"), ELUE)


def test_replay_buffer_of_another_class_is_refused(tmp_path, tiny_elue):
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save_replay_buffer(tmp_path / "sac_buffer")
    model = tiny_elue()
    with pytest.raises(TypeError, match="holds a ReplayBuffer, but ELUE needs a MultiTaskReplayBuffer"):
        model.load_replay_buffer(tmp_path / "sac_buffer")
    assert isinstance(model.replay_buffer, MultiTaskReplayBuffer)


# ------------------------------------------------------------------------------------------------------- bad input
class _NonFiniteEnv(PointGoalEnv):
    """PointGoal whose third step returns an infinite state, and whose reset a NaN one once ``nan_reset`` is set."""

    nan_reset = False

    def reset(self, *, seed=None, options=None):
        state, info = super().reset(seed=seed)
        return (state * np.nan if self.nan_reset else state), info

    def step(self, action):
        state, reward, terminated, truncated, info = super().step(action)
        return (state + np.inf if self._steps == 3 else state), reward, terminated, truncated, info


class _NoTaskIdEnv(gym.Env):
    """The MetaTaskEnv observation layout, without the task_id a task-sampling env reports."""

    def __init__(self):
        self.meta = MetaTaskEnv(PointGoalEnv(), tasks=[(1.0, 0.0)])
        self.observation_space, self.action_space = self.meta.observation_space, self.meta.action_space

    def reset(self, *, seed=None, options=None):
        return self.meta.reset(seed=seed)[0], {}

    def step(self, action):
        return *self.meta.step(action)[:4], {}


def test_bad_input_says_what_is_wrong_and_what_to_do(saved, tiny_elue):
    with pytest.raises(ValueError, match=r"buffer_size \(4\) is the capacity of each task's ring.*at least 8"):
        tiny_elue(n_envs=N_ENVS, buffer_size=4)
    with pytest.raises(ValueError, match=r"buffer_size \(4\).*at least 8"):
        ELUE.load(saved, buffer_size=4)
    inner = _NonFiniteEnv()
    env = MetaTaskEnv(inner, tasks=[(1.0, 0.0), (0.0, 1.0)], task_ids=[7, 4], task_sampling="cycle")
    with pytest.raises(ValueError, match=r"non-finite observation .* at step 2 of episode 0 of task 7\. Fix the env"):
        ELUE("BeliefPolicy", env, seed=0, **TINY).learn(10)
    inner.nan_reset = True
    with pytest.raises(ValueError, match=r"non-finite observation .* at reset of episode 0 of task 4\."):
        env.reset(options={"task": 1})
    with pytest.raises(KeyError, match=r"no 'task_id'.*MetaTaskEnv"):
        ELUE("BeliefPolicy", _NoTaskIdEnv(), seed=0, **TINY).learn(5)
    buffer = MultiTaskReplayBuffer(10, gym.spaces.Box(-1, 1, (2,)), gym.spaces.Box(-1, 1, (1,)), device="cpu")
    with pytest.raises(ValueError, match=r"'task_id'\] is -1, out of range.*non-negative"):
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{"task_id": -1}])
    with pytest.raises(ValueError, match="task_ids must be distinct non-negative"):
        MetaTaskEnv(PointGoalEnv(), tasks=[(1.0, 0.0), (0.0, 1.0)], task_ids=[3, 3])
