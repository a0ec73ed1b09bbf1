"""
Property-based tests of the environment contract and of the replay buffer: random episode lengths, terminations
and truncations mixed, task switches, several envs. No transition is lost or routed to the wrong task, the buffer
counts every step taken, and ``observation["transition"]`` always holds the true last transition.
"""

import pickle

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.callbacks import BaseCallback
from tiny import TINY

from sb3_elue import ELUE, MultiTaskReplayBuffer, make_meta_vec_env
from sb3_elue.envs import NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, MetaTaskEnv

ACTION_HIGH = 2.0  # not 1: MetaTaskEnv and SB3 store actions normalised to [-1, 1]
FUZZ = settings(max_examples=100, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

# An episode: (length, ends by termination rather than truncation)
episodes = st.lists(st.tuples(st.integers(1, 5), st.booleans()), min_size=1, max_size=6)


class ScriptedEnv(gym.Env):
    """
    Episodes of scripted lengths and endings. The state (task, episode, step) identifies every transition, and each
    one is appended to ``log`` (shared by the envs of a VecEnv) with the action taken; the reward is its index there.

    :param script: the episodes, repeated in order
    :param log: where transitions are recorded
    """

    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = spaces.Box(-ACTION_HIGH, ACTION_HIGH, (1,), np.float32)

    def __init__(self, script: list[tuple[int, bool]], log: list[dict]):
        self.script, self.log = script, log
        self.task = -1.0
        self.episode, self.t, self.length, self.terminates = -1, 0, 1, False

    def set_task(self, task: float) -> None:
        self.task = float(task)

    def _state(self) -> np.ndarray:
        return np.array([self.task, self.episode, self.t], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        self.length, self.terminates = self.script[self.episode % len(self.script)]
        return self._state(), {}

    def step(self, action):
        state = self._state()
        self.t += 1
        end = self.t >= self.length
        record = dict(
            task=self.task,
            transition=np.concatenate([state, np.asarray(action, np.float32) / ACTION_HIGH, [len(self.log)], self._state()]),
            terminated=end and self.terminates,
            truncated=end and not self.terminates,
        )
        self.log.append(record)
        return self._state(), float(record["transition"][4]), record["terminated"], record["truncated"], {}


def task_values(n_tasks: int) -> list[float]:
    """What ``set_task`` receives for each task id: a value that the stored states carry, to check routing."""
    return [100.0 + 10.0 * i for i in range(n_tasks)]


@FUZZ
@given(
    script=episodes,
    n_tasks=st.integers(1, 4),
    episodes_per_task=st.integers(1, 3),
    forced=st.lists(st.one_of(st.none(), st.integers(0, 3)), min_size=1, max_size=10),
    seed=st.integers(0, 2**16),
)
def test_transition_is_always_the_true_last_transition(script, n_tasks, episodes_per_task, forced, seed):
    log: list[dict] = []
    env = MetaTaskEnv(ScriptedEnv(script, log), task_values(n_tasks), episodes_per_task=episodes_per_task, seed=seed)
    rng = np.random.default_rng(seed)
    episodes_in_task = 0
    for force in forced:  # each entry is an episode, some of them forced onto a task (a switch mid-trial)
        force = None if force is None else force % n_tasks
        obs, info = env.reset(options=None if force is None else {"task": force})
        new_task = bool(obs[NEW_TASK_KEY][0])
        assert new_task == (force is not None or not log or episodes_in_task == episodes_per_task)
        episodes_in_task = 1 if new_task else episodes_in_task + 1
        assert info["episode_in_task"] == episodes_in_task - 1
        if new_task:
            assert not obs[TRANSITION_KEY].any(), "a new task starts with no transition"
        else:  # the first observation of an episode holds the previous episode's terminal transition
            np.testing.assert_array_equal(obs[TRANSITION_KEY], log[-1]["transition"])
        ended = False
        while not ended:
            assert env.env.task == task_values(n_tasks)[info["task_id"]], "info['task_id'] names the active task"
            # Multiples of 1/8: normalising them to [-1, 1] is exact in float32, so transitions compare exactly
            action = rng.integers(-16, 17, size=1).astype(np.float32) / 8
            obs, _, terminated, truncated, info = env.step(action)
            np.testing.assert_array_equal(obs[TRANSITION_KEY], log[-1]["transition"])
            np.testing.assert_array_equal(obs[OBSERVATION_KEY], log[-1]["transition"][-3:])
            assert (terminated, truncated) == (log[-1]["terminated"], log[-1]["truncated"])
            ended = terminated or truncated


@FUZZ
@given(
    n_envs=st.integers(1, 4),
    capacity=st.integers(1, 6),
    steps=st.lists(
        # task of each env, done and truncated flags of each env (bits), pickle round trip after the step
        st.tuples(st.lists(st.integers(0, 5), min_size=4, max_size=4), st.integers(0, 15), st.integers(0, 15), st.booleans()),
        min_size=1,
        max_size=25,
    ),
)
def test_buffer_holds_the_last_transitions_of_each_task_through_pickling(n_envs, capacity, steps):
    state_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    buffer = MultiTaskReplayBuffer(capacity, state_space, spaces.Box(-1, 1, (1,)), device="cpu", n_envs=n_envs)
    expected: dict[int, list[tuple[float, float]]] = {}  # per task: (transition id, sampled done), oldest first
    uid = 0
    for tasks, done_bits, truncated_bits, pickle_now in steps:
        tasks = tasks[:n_envs]
        done = [bool(done_bits >> i & 1) for i in range(n_envs)]
        truncated = [bool(truncated_bits >> i & 1) for i in range(n_envs)]
        ids = np.arange(uid, uid + n_envs, dtype=np.float32)
        obs = np.stack([ids, np.asarray(tasks, np.float32)], axis=1)
        infos = [{"task_id": t, "TimeLimit.truncated": tr} for t, tr in zip(tasks, truncated, strict=True)]
        buffer.add(obs, obs + 0.5, ids[:, None] / 1e3, ids, np.asarray(done), infos)
        for row, task in enumerate(tasks):
            expected.setdefault(task, []).append((float(ids[row]), float(done[row] and not truncated[row])))
        uid += n_envs
        if pickle_now:
            buffer = pickle.loads(pickle.dumps(buffer))
        assert buffer.size() == sum(min(len(rows), capacity) for rows in expected.values())
        assert buffer.task_ids().tolist() == sorted(expected)

    for task, rows in expected.items():
        kept = rows[-capacity:]
        batch = buffer.task_transitions(task)
        assert buffer.task_size(task) == len(kept)
        np.testing.assert_array_equal(batch.rewards[0, :, 0].numpy(), [r for r, _ in kept])
        np.testing.assert_array_equal(batch.observations[0].numpy(), [[r, task] for r, _ in kept])
        np.testing.assert_array_equal(batch.next_observations[0].numpy(), [[r + 0.5, task + 0.5] for r, _ in kept])
        np.testing.assert_allclose(batch.actions[0, :, 0].numpy(), [r / 1e3 for r, _ in kept], rtol=1e-6)
        np.testing.assert_array_equal(batch.dones[0, :, 0].numpy(), [d for _, d in kept])


class CountCheck(BaseCallback):
    """At every step, as a checkpoint would see it: the buffer holds every transition taken (up to each ring's size)."""

    def __init__(self, log: list[dict]):
        super().__init__()
        self.log = log

    def _on_step(self) -> bool:
        buffer = self.model.replay_buffer
        assert len(self.log) == self.num_timesteps
        per_task = np.unique([record["task"] for record in self.log], return_counts=True)[1]
        assert buffer.size() == np.minimum(per_task, buffer.buffer_size).sum()
        return True


@settings(FUZZ, max_examples=25)
@given(
    scripts=st.lists(episodes, min_size=1, max_size=3),
    n_tasks=st.integers(1, 5),
    episodes_per_task=st.integers(1, 3),
    share_tasks=st.booleans(),
    buffer_size=st.integers(8, 30),
    n_steps=st.integers(1, 25),
)
def test_collection_routes_every_transition_to_its_task(
    scripts, n_tasks, episodes_per_task, share_tasks, buffer_size, n_steps
):
    log: list[dict] = []
    script_of_env = iter(scripts)

    def make(split, seed):
        return MetaTaskEnv(ScriptedEnv(next(script_of_env), log), task_values(n_tasks), episodes_per_task, seed=seed)

    env = make_meta_vec_env(make, n_envs=len(scripts), seed=0, share_tasks=share_tasks)
    # SB3's own collection (warm-up only: no gradient step), so terminal observations and timeouts go its way.
    model = ELUE("BeliefPolicy", env, seed=0, **{**TINY, "learning_starts": 10**9, "buffer_size": buffer_size})
    model.learn(n_steps * len(scripts), callback=CountCheck(log))

    buffer = model.replay_buffer
    for task_id, value in enumerate(task_values(n_tasks)):
        records = [record for record in log if record["task"] == value][-buffer_size:]
        if not records:
            assert buffer.task_size(task_id) == 0
            continue
        # With several envs on one task, its rows of a step are stored in env order: the order of the log.
        stored = buffer.task_transitions(task_id)
        expected = np.stack([record["transition"] for record in records])
        np.testing.assert_array_equal(stored.observations[0].numpy(), expected[:, :3])
        np.testing.assert_allclose(stored.actions[0].numpy(), expected[:, 3:4], rtol=0, atol=1e-6)  # SB3 rescales them
        np.testing.assert_array_equal(stored.rewards[0, :, 0].numpy(), expected[:, 4])
        np.testing.assert_array_equal(stored.next_observations[0].numpy(), expected[:, 5:])
        np.testing.assert_array_equal(stored.dones[0, :, 0].numpy(), [record["terminated"] for record in records])
