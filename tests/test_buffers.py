"""MultiTaskReplayBuffer: routing by task_id, per-task rings, per-task and uniform sampling, pickling."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.envs import MetaTaskEnv, make_meta_vec_env
from sb3_elue.envs.point import PointGoalEnv

OBS_DIM, ACTION_DIM = 3, 2
BOX = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
ACTIONS = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)


def make_buffer(capacity: int = 100, n_envs: int = 1, **kwargs) -> MultiTaskReplayBuffer:
    return MultiTaskReplayBuffer(capacity, BOX, ACTIONS, device="cpu", n_envs=n_envs, **kwargs)


def add_step(buffer: MultiTaskReplayBuffer, task_ids, step: int, done=None, truncated=None) -> None:
    """One add() of len(task_ids) envs; every field encodes (task id, step) so rows can be traced back."""
    n = len(task_ids)
    tasks = np.asarray(task_ids, dtype=np.float32)
    obs = np.stack([tasks, np.full(n, step, np.float32), np.arange(n, dtype=np.float32)], axis=1)
    next_obs = obs + np.array([0.0, 0.5, 0.0], dtype=np.float32)
    action = np.stack([tasks, np.full(n, step, np.float32)], axis=1)
    reward = tasks * 1000 + step
    done = np.zeros(n, dtype=bool) if done is None else np.asarray(done)
    truncated = np.zeros(n, dtype=bool) if truncated is None else np.asarray(truncated)
    infos = [{"task_id": int(t), "TimeLimit.truncated": bool(tr)} for t, tr in zip(task_ids, truncated, strict=True)]
    buffer.add(obs, next_obs, action, reward, done, infos)


def stored_steps(buffer: MultiTaskReplayBuffer, task_id: int) -> set[int]:
    """The steps held by a task's ring, as seen through sampling (many draws cover every row)."""
    batch = buffer.sample_tasks([task_id], 2000)
    return set(batch.observations[0, :, 1].to(th.int64).tolist())


def stored_rows(buffer: MultiTaskReplayBuffer, task_id: int) -> set[tuple[int, int]]:
    """The (step, env) pairs held by a task's ring."""
    obs = buffer.sample_tasks([task_id], 2000).observations[0].to(th.int64)
    return set(zip(obs[:, 1].tolist(), obs[:, 2].tolist(), strict=True))


def test_routes_rows_by_task_id_with_three_envs():
    buffer = make_buffer(n_envs=3)
    for step in range(4):
        add_step(buffer, [5, 2, 5], step)
    assert buffer.size() == 12
    assert buffer.task_size(5) == 8 and buffer.task_size(2) == 4 and buffer.task_size(7) == 0
    np.testing.assert_array_equal(buffer.task_ids(), [2, 5])
    for task in (2, 5):
        batch = buffer.sample_tasks([task], 500)
        np.testing.assert_array_equal(batch.observations[0, :, 0].numpy(), task)  # only rows of that task
        np.testing.assert_array_equal(batch.actions[0, :, 0].numpy(), task)
        np.testing.assert_array_equal(batch.rewards[0, :, 0].numpy() // 1000, task)
    # Task 2 only ever came from env 1, task 5 from envs 0 and 2: both of its rows of each step are kept.
    envs_of_5 = set(buffer.sample_tasks([5], 500).observations[0, :, 2].tolist())
    assert envs_of_5 == {0.0, 2.0}
    assert set(buffer.sample_tasks([2], 500).observations[0, :, 2].tolist()) == {1.0}
    assert stored_steps(buffer, 2) == stored_steps(buffer, 5) == {0, 1, 2, 3}


def test_task_ring_overwrites_its_oldest_rows_only():
    buffer = make_buffer(capacity=4, n_envs=2)
    for step in range(6):
        add_step(buffer, [0, 1] if step < 2 else [0, 0], step)
    # task 0: 2 + 8 rows into a ring of 4 -> keeps the rows of steps 4 and 5; task 1 keeps its 2 rows
    assert buffer.task_size(0) == 4 and buffer.task_size(1) == 2 and buffer.size() == 6
    assert stored_steps(buffer, 0) == {4, 5}
    assert stored_steps(buffer, 1) == {0, 1}
    # and the ring goes on wrapping at its own position
    add_step(buffer, [1, 0], 6)
    assert buffer.task_size(1) == 3 and buffer.task_size(0) == 4
    assert stored_steps(buffer, 1) == {0, 1, 6}
    assert stored_rows(buffer, 0) == {(4, 1), (5, 0), (5, 1), (6, 1)}  # the oldest row, (4, 0), was overwritten


def test_new_tasks_grow_storage_without_losing_rows():
    buffer = make_buffer(capacity=10)
    for task in range(9):  # slots grow 1 -> 2 -> 4 -> 8 -> 16
        for step in range(task + 1):
            add_step(buffer, [task], step)
    assert buffer.size() == sum(range(1, 10))
    for task in range(9):
        assert buffer.task_size(task) == task + 1
        assert stored_steps(buffer, task) == set(range(task + 1))


def test_sample_tasks_shapes_and_membership():
    buffer = make_buffer(n_envs=3)
    for step in range(10):
        add_step(buffer, [3, 8, 11], step)
    asked = [11, 3, 3, 8]
    batch = buffer.sample_tasks(asked, 7)
    assert isinstance(batch, TaskBatch)
    assert batch.observations.shape == (4, 7, OBS_DIM) and batch.next_observations.shape == (4, 7, OBS_DIM)
    assert batch.actions.shape == (4, 7, ACTION_DIM)
    assert batch.rewards.shape == (4, 7, 1) and batch.dones.shape == (4, 7, 1)
    for tensor in batch:
        assert tensor.dtype == th.float32 and tensor.device == buffer.device and tensor.is_contiguous()
    for i, task in enumerate(asked):
        np.testing.assert_array_equal(batch.observations[i, :, 0].numpy(), task)
        # rows are whole transitions: s', a and r belong to the same row as s
        np.testing.assert_allclose(batch.next_observations[i] - batch.observations[i], np.array([[0, 0.5, 0]] * 7))
        np.testing.assert_array_equal(batch.actions[i, :, 1], batch.observations[i, :, 1])
        np.testing.assert_array_equal(batch.rewards[i, :, 0], task * 1000 + batch.observations[i, :, 1])


def test_sampling_is_reproducible_with_set_random_seed():
    buffer = make_buffer(n_envs=2)
    for step in range(50):
        add_step(buffer, [0, 1], step)
    set_random_seed(3)
    first, plain = buffer.sample_tasks([0, 1], 16), buffer.sample(16)
    set_random_seed(3)
    second, plain_again = buffer.sample_tasks([0, 1], 16), buffer.sample(16)
    for a, b in zip((*first, *plain), (*second, *plain_again), strict=True):
        th.testing.assert_close(a, b)


@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_dones_ignore_timeouts(handle_timeout_termination):
    buffer = make_buffer(n_envs=3, handle_timeout_termination=handle_timeout_termination)
    # env 0 terminates, env 1 is truncated by the time limit, env 2 goes on
    add_step(buffer, [0, 1, 2], 0, done=[True, True, False], truncated=[False, True, False])
    batch = buffer.sample_tasks([0, 1, 2], 5)
    np.testing.assert_array_equal(batch.dones[0].numpy(), 1.0)
    np.testing.assert_array_equal(batch.dones[1].numpy(), 0.0 if handle_timeout_termination else 1.0)
    np.testing.assert_array_equal(batch.dones[2].numpy(), 0.0)
    samples = buffer.sample(200)
    task = samples.observations[:, 0]
    expected = (task == 0) | ((task == 1) & (not handle_timeout_termination))
    np.testing.assert_array_equal(samples.dones[:, 0].numpy(), expected.numpy().astype(np.float32))


def test_sample_returns_replay_buffer_samples_uniform_over_all_rows():
    buffer = make_buffer(capacity=1000, n_envs=2)
    for step in range(300):
        add_step(buffer, [4, 9] if step < 100 else [9, 9], step)  # task 4: 100 rows, task 9: 500 rows
    set_random_seed(0)
    samples = buffer.sample(6000)
    assert isinstance(samples, ReplayBufferSamples)
    assert samples.observations.shape == (6000, OBS_DIM) and samples.next_observations.shape == (6000, OBS_DIM)
    assert samples.actions.shape == (6000, ACTION_DIM)
    assert samples.rewards.shape == (6000, 1) and samples.dones.shape == (6000, 1)
    assert samples.observations.dtype == th.float32 and samples.actions.dtype == th.float32
    np.testing.assert_allclose(samples.next_observations - samples.observations, np.array([[0, 0.5, 0]] * 6000))
    np.testing.assert_array_equal(samples.rewards[:, 0], samples.observations[:, 0] * 1000 + samples.observations[:, 1])
    share_of_4 = float((samples.observations[:, 0] == 4).float().mean())
    assert abs(share_of_4 - 100 / 600) < 0.03
    assert set(samples.observations[:, 1].to(th.int64).tolist()) <= set(range(300))


def test_empty_task_and_empty_buffer_errors():
    buffer = make_buffer(n_envs=2)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample(4)
    add_step(buffer, [1, 6], 0)
    with pytest.raises(ValueError, match=r"task\(s\) \[3\].*tasks with data: \[1, 6\]"):
        buffer.sample_tasks([1, 3], 4)


@pytest.mark.parametrize(
    "info, error, match",
    [
        ({}, KeyError, "no 'task_id'.*MetaTaskEnv"),
        ({"task_id": None}, TypeError, "must be an integer.*MetaTaskEnv"),
        ({"task_id": 1.5}, TypeError, "must be an integer"),
    ],
)
def test_bad_task_id_errors(info, error, match):
    buffer = make_buffer()
    obs = np.zeros((1, OBS_DIM), np.float32)
    with pytest.raises(error, match=match):
        buffer.add(obs, obs, np.zeros((1, ACTION_DIM)), np.zeros(1), np.zeros(1), [info])
    assert buffer.size() == 0


def test_numpy_integer_task_ids_are_accepted():
    buffer = make_buffer()
    obs = np.zeros((1, OBS_DIM), np.float32)
    buffer.add(obs, obs, np.zeros((1, ACTION_DIM)), np.zeros(1), np.zeros(1), [{"task_id": np.int64(4)}])
    buffer.add(obs, obs, np.zeros((1, ACTION_DIM)), np.zeros(1), np.zeros(1), [{"task_id": np.array(4)}])
    assert buffer.task_size(4) == 2


def test_optimize_memory_usage_is_refused():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        make_buffer(optimize_memory_usage=True, handle_timeout_termination=False)


def test_capacity_is_per_task_and_not_allocated_up_front():
    buffer = make_buffer(capacity=10**9, n_envs=4)  # ReplayBuffer would allocate 10^9 rows of every field here
    assert buffer.buffer_size == 10**9  # not divided by n_envs
    assert buffer.size() == 0 and len(buffer.task_ids()) == 0


def test_storage_follows_the_data_not_the_capacity():
    """200 tasks of a few rows each in rings of 10^6: memory for the rows stored (numpy may back a large array with
    2 MB huge pages, so a capacity allocated up front costs 2 MB per task and field at its first row)."""
    buffer = make_buffer(capacity=10**6)
    for step in range(3):
        for task in range(200):
            add_step(buffer, [task], step)
    allocated = sum(getattr(buffer, name).nbytes for name in buffer._field_shapes())
    assert allocated <= 256 * 4 * buffer._row_bytes  # slots rounded up to 256, rows to 4
    for step in range(3, 70):  # one ring grows on, past several powers of two, keeping its rows
        add_step(buffer, [7], step)
    assert stored_steps(buffer, 7) == set(range(70)) and stored_steps(buffer, 8) == {0, 1, 2}


def assert_same_buffer(a: MultiTaskReplayBuffer, b: MultiTaskReplayBuffer) -> None:
    np.testing.assert_array_equal(a.task_ids(), b.task_ids())
    assert a.size() == b.size()
    for name in ("_observations", "_actions", "_next_observations", "_rewards", "_dones", "_timeouts"):
        for task in a.task_ids():
            slot_a, slot_b = a._slot_of[int(task)], b._slot_of[int(task)]
            np.testing.assert_array_equal(getattr(a, name)[slot_a], getattr(b, name)[slot_b])
    for task in a.task_ids():
        slot_a, slot_b = a._slot_of[int(task)], b._slot_of[int(task)]
        assert a._positions[slot_a] == b._positions[slot_b]
        assert a.task_size(task) == b.task_size(task)  # full flag: size == capacity


def test_pickle_round_trip_with_sb3_save_util(tmp_path):
    buffer = make_buffer(capacity=5, n_envs=3)
    for step in range(7):
        add_step(buffer, [0, 2, 2] if step % 2 else [7, 0, 7], step, truncated=[step == 3, False, step == 5])
    assert buffer.task_size(2) == 5 and buffer.task_size(0) == 5 and buffer.task_size(7) == 5  # some rings wrapped
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    loaded = load_from_pkl(path)
    assert isinstance(loaded, MultiTaskReplayBuffer)
    loaded.device = th.device("cpu")  # as OffPolicyAlgorithm.load_replay_buffer does
    assert_same_buffer(buffer, loaded)
    # positions survived: both buffers go on identically
    for step in range(7, 10):
        add_step(buffer, [2, 9, 0], step)
        add_step(loaded, [2, 9, 0], step)
    assert_same_buffer(buffer, loaded)
    set_random_seed(1)
    expected = buffer.sample_tasks([0, 2, 7, 9], 6)
    set_random_seed(1)
    for a, b in zip(expected, loaded.sample_tasks([0, 2, 7, 9], 6), strict=True):
        th.testing.assert_close(a, b)


def test_pickle_of_large_capacity_buffer_stores_only_used_rows(tmp_path):
    buffer = make_buffer(capacity=10**6)
    for step in range(3):
        add_step(buffer, [step], step)
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    assert path.stat().st_size < 100_000  # not 3 tasks x 10^6 rows
    loaded = load_from_pkl(path)
    assert_same_buffer(buffer, loaded)
    add_step(loaded, [0], 5)
    assert loaded.task_size(0) == 2 and stored_steps(loaded, 0) == {0, 5}


def as_batch(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {key: value[None] for key, value in obs.items()}


def trial_buffer(capacity: int, trial_length: int, steps: int) -> MultiTaskReplayBuffer:
    """One task (id 0) whose state is the step; a trial starts every ``trial_length`` steps (new_task set)."""
    space = spaces.Dict(
        {"observation": BOX, "transition": spaces.Box(-np.inf, np.inf, (8,)), "new_task": spaces.Box(0, 1, (1,))}
    )
    buffer = MultiTaskReplayBuffer(capacity, space, ACTIONS, device="cpu")
    for step in range(steps):
        obs = {
            "observation": np.array([[0.0, step, 0.0]], np.float32),
            "transition": np.zeros((1, 8), np.float32),
            "new_task": np.array([[float(step % trial_length == 0)]], np.float32),
        }
        buffer.add(obs, obs, np.zeros((1, ACTION_DIM)), np.zeros(1), np.zeros(1), [{"task_id": 0}])
    return buffer


def consecutive_runs(sample, draws: int):
    """The first step of each run of ``sample([0, 0], 10, [10, 4])`` (two per draw), each checked to be consecutive."""
    for _ in range(draws):
        steps = sample([0, 0], 10, np.array([10, 4])).observations[:, 1].to(th.int64).tolist()
        for run in (steps[:10], steps[10:]):
            assert run == list(range(run[0], run[0] + len(run)))
            yield run[0]


@pytest.mark.parametrize("capacity", [1000, 95])  # a ring not yet full, and one that has wrapped
def test_trial_prefixes_are_the_first_steps_of_a_stored_trial(capacity):
    # trials start at steps 0, 20, ..., 100; the one at 100 holds only 5 rows: never a 10-row prefix
    buffer = trial_buffer(capacity, trial_length=20, steps=105)
    oldest = 105 - min(capacity, 105)
    starts = set(consecutive_runs(buffer.sample_trial_prefixes, 200))
    assert starts == {start for start in range(0, 100, 20) if start >= oldest}


@pytest.mark.parametrize("capacity", [1000, 95])
def test_trial_windows_are_consecutive_stored_steps_starting_anywhere(capacity):
    buffer = trial_buffer(capacity, trial_length=20, steps=105)
    oldest = 105 - min(capacity, 105)
    # every start from the oldest stored row to the last with 10 stored rows from it on, trial starts or not
    assert set(consecutive_runs(buffer.sample_trial_windows, 300)) == set(range(oldest, 105 - 10 + 1))


@pytest.mark.parametrize("capacity", [1000, 95])  # with 95 rows the trial starting at step 0 is no longer stored
def test_histories_are_each_drawn_transitions_own_trial_from_its_start(capacity):
    buffer = trial_buffer(capacity, trial_length=20, steps=105)
    oldest = 105 - min(capacity, 105)
    np.random.seed(0)
    batch, trials, trial_of, steps = buffer.sample_tasks_with_histories([0, 0, 0], 50, 8)
    drawn = batch.observations[..., 1].reshape(-1).to(th.int64)
    trial_first_steps = trials[:, :, 1].to(th.int64)  # the state (step) of each gathered row
    assert len(set(trial_first_steps[:, 0].tolist())) == len(trials)  # each trial gathered once
    for step, trial, t in zip(drawn.tolist(), trial_of.tolist(), steps.tolist(), strict=True):
        start = step - step % 20
        if start < oldest:  # the trial's start was overwritten
            assert t == 0
            continue
        assert t == step % 20
        known = min(t + 1, 8)  # the rows up to the drawn one; those after it may not be stored yet
        assert trial_first_steps[trial, :known].tolist() == list(range(start, start + known))
    # the same random draws as sample_tasks
    np.random.seed(0)
    assert th.equal(buffer.sample_tasks([0, 0, 0], 50).observations, batch.observations)


def test_trial_windows_of_a_ring_shorter_than_the_window_stay_within_its_rows():
    buffer = trial_buffer(1000, trial_length=20, steps=6)
    steps = buffer.sample_trial_windows([0], 10, np.array([10])).observations[:, 1].to(th.int64).tolist()
    assert set(steps) == set(range(6))


def test_trial_prefixes_fall_back_to_uniform_draws_without_trial_starts():
    buffer = make_buffer(100)
    for step in range(30):
        add_step(buffer, [0], step)  # a Box observation space: no new_task flag is stored
    batch = buffer.sample_trial_prefixes([0], 8, np.array([8]))
    assert batch.observations.shape == (8, OBS_DIM)
    assert set(batch.observations[:, 1].to(th.int64).tolist()) <= set(range(30))


def test_buffers_pickled_before_trial_starts_existed_load(tmp_path):
    buffer = trial_buffer(50, trial_length=10, steps=30)
    state = buffer.__getstate__()
    del state["_trial_starts"]
    restored = MultiTaskReplayBuffer.__new__(MultiTaskReplayBuffer)
    restored.__setstate__(state)
    assert not restored._trial_starts.any() and restored.size() == 30
    assert restored.sample_trial_prefixes([0], 5, np.array([5])).observations.shape == (5, OBS_DIM)


def test_dict_observation_space_of_a_meta_task_env():
    env = MetaTaskEnv(PointGoalEnv(), tasks=[(1.0, 0.0), (0.0, 1.0)], episodes_per_task=1, seed=0, task_ids=[10, 20])
    buffer = MultiTaskReplayBuffer(200, env.observation_space, env.action_space, device="cpu")
    assert buffer.obs_shape == (2,)
    seen = set()
    for _ in range(6):
        obs, info = env.reset()
        done = False
        while not done:
            action = env.action_space.sample()
            next_obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            info = {**info, "TimeLimit.truncated": truncated and not terminated}
            buffer.add(as_batch(obs), as_batch(next_obs), action[None], np.array([reward]), np.array([done]), [info])
            seen.add(info["task_id"])
            obs = next_obs
    np.testing.assert_array_equal(buffer.task_ids(), sorted(seen))
    assert buffer.size() == 6 * 20
    goals = {10: np.array([1.0, 0.0]), 20: np.array([0.0, 1.0])}
    for task in buffer.task_ids():
        batch = buffer.sample_tasks([task], 40)
        distance = np.linalg.norm(batch.next_observations[0].numpy() - goals[int(task)], axis=1)
        np.testing.assert_allclose(batch.rewards[0, :, 0].numpy(), -distance, rtol=1e-5, atol=1e-6)
    assert float(buffer.sample(64).dones.sum()) == 0.0  # episodes only end by the time limit


def test_plain_box_observation_space_with_gym_make_space():
    env = gym.make("sb3_elue/PointGoal-v0", num_tasks=3)
    state_space = env.observation_space["observation"]
    buffer = MultiTaskReplayBuffer(20, state_space, env.action_space, device="cpu", n_envs=2)
    obs = np.ones((2, 2), np.float32)
    buffer.add(obs, 2 * obs, np.zeros((2, 2), np.float32), np.ones(2), np.zeros(2), [{"task_id": 0}, {"task_id": 1}])
    samples = buffer.sample(8)
    assert samples.observations.shape == (8, 2)
    np.testing.assert_array_equal(samples.next_observations.numpy(), 2.0)


def test_filled_by_sb3_off_policy_algorithm_and_its_replay_buffer_io(tmp_path):
    """The algorithm builds the buffer (its _setup_model arguments) and fills it through _store_transition."""
    vec_env = make_meta_vec_env("sb3_elue/PointGoal-v0", n_envs=2, seed=0, num_tasks=4, episodes_per_task=1)
    model = SAC(
        "MultiInputPolicy",
        vec_env,
        buffer_size=500,
        learning_starts=10_000,  # only collect
        replay_buffer_class=MultiTaskReplayBuffer,
        device="cpu",
        seed=0,
    )
    model.learn(200)
    buffer = model.replay_buffer
    assert isinstance(buffer, MultiTaskReplayBuffer)
    assert buffer.size() == 200 and buffer.buffer_size == 500
    goals = {
        task_id: np.asarray(task)
        for meta in vec_env.get_attr("unwrapped")
        for task_id, task in zip(meta.task_ids, meta.tasks, strict=True)
    }
    for task in buffer.task_ids():
        batch = buffer.sample_tasks([task], 50)
        distance = np.linalg.norm(batch.next_observations[0].numpy() - goals[int(task)], axis=1)
        np.testing.assert_allclose(batch.rewards[0, :, 0].numpy(), -distance, rtol=1e-5, atol=1e-6)
    # every episode ends by truncation: stored as timeouts, so no sampled done survives
    assert float(buffer.sample(200).dones.sum()) == 0.0
    assert float(buffer._dones.sum()) == 200 / 20

    path = tmp_path / "replay_buffer.pkl"
    model.save_replay_buffer(path)
    model.replay_buffer = None
    model.load_replay_buffer(path)
    assert_same_buffer(buffer, model.replay_buffer)
    assert model.replay_buffer.device == model.device


def test_sample_normalizes_states_and_rewards_with_vec_normalize():
    vec_env = make_meta_vec_env("sb3_elue/PointGoal-v0", n_envs=1, seed=0, num_tasks=2)
    normalized = VecNormalize(vec_env, norm_obs_keys=["observation"], clip_obs=100.0, clip_reward=100.0)
    normalized.obs_rms["observation"].mean = np.array([1.0, -1.0])
    normalized.obs_rms["observation"].var = np.array([4.0, 4.0]) - normalized.epsilon
    normalized.ret_rms.var = np.array(9.0) - normalized.epsilon
    buffer = MultiTaskReplayBuffer(10, vec_env.observation_space, vec_env.action_space, device="cpu")
    obs = {"observation": np.array([[3.0, 3.0]], np.float32)}
    buffer.add(obs, obs, np.zeros((1, 2)), np.array([6.0]), np.zeros(1), [{"task_id": 0}])
    samples = buffer.sample(3, env=normalized)
    np.testing.assert_allclose(samples.observations.numpy(), [[1.0, 2.0]] * 3, rtol=1e-5)
    np.testing.assert_allclose(samples.next_observations.numpy(), [[1.0, 2.0]] * 3, rtol=1e-5)
    np.testing.assert_allclose(samples.rewards.numpy(), [[2.0]] * 3, rtol=1e-5)
    assert samples.observations.dtype == th.float32
