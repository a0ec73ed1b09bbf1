"""
Task-sampling wrapper: the environment contract that lets a belief policy work through SB3's plain API, and the
optional protocol by which a family tells the tools that need it what its tasks are (:class:`TaskVectorFamily`,
:class:`TrajectoryFamily`).
"""

import math
from collections.abc import Sequence
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

OBSERVATION_KEY = "observation"
TRANSITION_KEY = "transition"
NEW_TASK_KEY = "new_task"
CONTRACT_KEYS = (OBSERVATION_KEY, TRANSITION_KEY, NEW_TASK_KEY)

TaskSampling = Literal["uniform", "cycle"]


def transition_dim(obs_dim: int, action_dim: int) -> int:
    """Length of a flattened transition c = (s, a, r, s')."""
    return 2 * obs_dim + action_dim + 1


def split_transition(transition: np.ndarray, obs_dim: int, action_dim: int) -> tuple[np.ndarray, ...]:
    """Inverse of the flattening done by :class:`MetaTaskEnv`: returns ``(s, a, r, s')`` on the last axis."""
    s = transition[..., :obs_dim]
    a = transition[..., obs_dim : obs_dim + action_dim]
    r = transition[..., obs_dim + action_dim]
    s_next = transition[..., obs_dim + action_dim + 1 :]
    return s, a, r, s_next


def prior_observation(observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The same observation with its transition hidden and ``new_task`` set: a belief built from it stays at the prior."""
    masked = dict(observation)
    masked[TRANSITION_KEY] = np.zeros_like(observation[TRANSITION_KEY])
    masked[NEW_TASK_KEY] = np.ones_like(observation[NEW_TASK_KEY])
    return masked


def _find_set_task(env: gym.Env):
    try:
        set_task = env.get_wrapper_attr("set_task")
    except AttributeError:
        set_task = None
    if not callable(set_task):
        raise TypeError(
            f"{type(env.unwrapped).__name__} has no `set_task(task)` method. MetaTaskEnv switches tasks by calling "
            "env.set_task(task); add such a method to your env (or a wrapper) that reconfigures it for `task`."
        )
    return set_task


class TaskVectorFamily(Protocol):
    """
    A family whose current task is a flat vector of parameters: the Oracle (``sb3_elue.baselines.TaskObservedEnv``)
    appends it to the state. Implemented by the env a :class:`MetaTaskEnv` holds or by any wrapper on its chain
    (found with :func:`family_attribute`); MetaTaskEnv itself needs only ``set_task``.
    """

    @property
    def task_vector_dim(self) -> int:
        """Length of :meth:`current_task_vector` (a class attribute will do)."""
        ...

    def current_task_vector(self) -> np.ndarray:
        """The current task's parameters, ``task_vector_dim`` numbers, read after the reset that started its trial."""
        ...


TRAJECTORY_POSITIONS = 9  # x, y, z of the agent, of the object and of the goal


class TrajectoryFamily(Protocol):
    """
    A family with a geometry to plot: ``sb3_elue.trajectories.record_trajectories`` writes one CSV row per observation.
    Implemented where :class:`TaskVectorFamily` is.
    """

    def trajectory_positions(self, state: np.ndarray) -> Sequence[float]:
        """
        ``TRAJECTORY_POSITIONS`` floats for the state ``state`` of the current task: x, y, z of the agent (e.g. the
        point, the end effector), of the object it moves and of the goal, NaN where the family has none.
        """
        ...


def family_attribute(meta: "MetaTaskEnv", name: str) -> Any:
    """
    ``name`` of ``meta``'s family: of the env ``meta`` holds, or of the first env down its wrapper chain that has it
    (the MuJoCo families are ``gym.Wrapper``s of Gymnasium's envs, the point families may be shown in a window
    wrapper); None where none has it. The caller says what is missing: it knows what the attribute is for.
    """
    try:
        return meta.env.get_wrapper_attr(name)
    except AttributeError:
        return None


def _finite_box(space: spaces.Box) -> spaces.Box:
    """float32 copy of a Box; degenerate bounds (low >= high, as some of Meta-World's) become unbounded."""
    low = np.asarray(space.low, dtype=np.float32).copy()
    high = np.asarray(space.high, dtype=np.float32).copy()
    degenerate = low >= high
    low[degenerate] = -np.inf
    high[degenerate] = np.inf
    return spaces.Box(low=low, high=high, dtype=np.float32)


class MetaTaskEnv(gym.Env):
    """
    A task family as one Gymnasium env: holds the tasks of one split and samples a new task every
    ``episodes_per_task`` episodes (a trial). This is the public protocol for any task family.

    Observations are a ``Dict``:

    - ``observation``: the state s_t (float32);
    - ``transition``: the last transition of this task, c = (s, a, r, s') flattened, with s' the true next state,
      also across episode ends (the first observation of an episode holds the last transition of the previous
      episode of the same trial). Actions are stored normalised to [-1, 1] when the action space is bounded,
      the same scale SB3 stores in its replay buffer;
    - ``new_task``: 1.0 on the first step of a new task, when ``transition`` holds nothing (zeros).

    ``info`` carries ``task_id`` (global index of the task in its split), ``episode_in_task`` and ``is_success``.

    :param env: a Gymnasium env with Box observation and action spaces and a ``set_task(task)`` method (and, for the
        Oracle and the trajectory plots, the methods of :class:`TaskVectorFamily` and :class:`TrajectoryFamily`)
    :param tasks: the tasks of this split (anything ``set_task`` accepts)
    :param episodes_per_task: episodes in one trial, i.e. before a new task is sampled
    :param seed: seed of the task sampler (``reset(seed=...)`` reseeds it too)
    :param task_ids: global ids of ``tasks`` (default ``0..len(tasks)-1``), reported as ``info["task_id"]``
    :param task_sampling: ``"uniform"`` (random task each trial) or ``"cycle"`` (tasks in order, for evaluation)
    :param split: which split the tasks are ("train" / "test"), recorded in ``metadata["split"]`` (visible through
        wrappers) so that evaluation and adaptation can warn when they are given training tasks
    :param task_draw: for a family that draws its train and test tasks together, the draw's ``num_train_tasks``,
        ``num_test_tasks`` and ``task_seed`` (kept as ``self.task_draw``), so that meta-testing can warn when a model
        trained on one draw's train split is scored on another draw's test split
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        env: gym.Env,
        tasks: Sequence[Any],
        episodes_per_task: int = 2,
        seed: int | None = None,
        task_ids: Sequence[int] | None = None,
        task_sampling: TaskSampling = "uniform",
        split: str | None = None,
        task_draw: dict[str, int] | None = None,
    ):
        super().__init__()
        # The env's render modes and frame rate, so that video recorders (SB3's VecVideoRecorder, gymnasium's
        # RecordVideo, sb3_elue.common.video) play frames at the env's speed.
        rendering: dict[str, Any] = {key: env.metadata[key] for key in ("render_modes", "render_fps") if key in env.metadata}
        self.metadata = {**self.metadata, **rendering, "split": split}
        for name, space in (("observation", env.observation_space), ("action", env.action_space)):
            if not isinstance(space, spaces.Box) or len(space.shape) != 1:
                raise TypeError(
                    f"MetaTaskEnv needs flat Box {name} spaces, got {space}. "
                    "Flatten the env first (gymnasium.wrappers.FlattenObservation) or use a continuous-action env."
                )
        if len(tasks) == 0:
            raise ValueError("MetaTaskEnv needs at least one task, got an empty task list.")
        if episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
        if task_sampling not in ("uniform", "cycle"):
            raise ValueError(f"task_sampling must be 'uniform' or 'cycle', got {task_sampling!r}.")
        ids = list(range(len(tasks))) if task_ids is None else [int(i) for i in task_ids]
        if len(ids) != len(tasks):
            raise ValueError(f"task_ids has {len(ids)} entries for {len(tasks)} tasks.")
        # The replay buffer keeps one ring per id: a repeated id would mix two tasks' transitions.
        if len(set(ids)) != len(ids) or min(ids) < 0:
            raise ValueError(f"task_ids must be distinct non-negative integers (one replay ring per id), got {ids}.")

        self.env = env
        self._set_task = _find_set_task(env)
        self.tasks = list(tasks)
        self.task_ids = ids
        self.episodes_per_task = int(episodes_per_task)
        self.task_sampling = task_sampling
        self.task_draw = None if task_draw is None else dict(task_draw)
        self.render_mode = getattr(env, "render_mode", None)

        inner_obs = _finite_box(env.observation_space)  # type: ignore[arg-type]
        action_space: spaces.Box = env.action_space  # type: ignore[assignment]
        self.action_space = action_space
        self.obs_dim = int(inner_obs.shape[0])
        self.action_dim = int(action_space.shape[0])
        self._action_bounded = bool(np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high)))
        self._action_low = action_space.low
        self._action_range = action_space.high - action_space.low
        self._action_buffer = np.empty(self.action_dim, dtype=np.result_type(np.float32, action_space.low.dtype))
        self.observation_space = spaces.Dict(
            {
                OBSERVATION_KEY: inner_obs,
                TRANSITION_KEY: spaces.Box(-np.inf, np.inf, (transition_dim(self.obs_dim, self.action_dim),), np.float32),
                NEW_TASK_KEY: spaces.Box(0.0, 1.0, (1,), np.float32),
            }
        )

        self._rng = np.random.default_rng(seed)
        self._active = list(range(len(self.tasks)))  # indices into self.tasks that are sampled from
        self._cycle_pos = 0
        self._task_index: int | None = None
        self._episode_in_task = 0
        self._step_in_episode = 0
        self._state = np.zeros(self.obs_dim, dtype=np.float32)
        self._transition = np.zeros(transition_dim(self.obs_dim, self.action_dim), dtype=np.float32)

    # ----------------------------------------------------------------- tasks
    @property
    def task_id(self) -> int | None:
        """Global id of the current task (None before the first reset)."""
        return None if self._task_index is None else self.task_ids[self._task_index]

    def select_tasks(self, task_ids: Sequence[int]) -> None:
        """Restrict sampling to the tasks with these global ids (how a worker of a VecEnv gets its share)."""
        positions = {tid: i for i, tid in enumerate(self.task_ids)}
        missing = [t for t in task_ids if t not in positions]
        if missing or len(task_ids) == 0:
            raise ValueError(f"select_tasks: unknown or empty task ids {missing or list(task_ids)}; known: {self.task_ids}")
        self._active = [positions[t] for t in task_ids]
        self._cycle_pos = 0
        self._task_index = None  # next reset starts a new trial

    def _sample_task_index(self) -> int:
        if self.task_sampling == "cycle":
            index = self._active[self._cycle_pos % len(self._active)]
            self._cycle_pos += 1
            return index
        return self._active[int(self._rng.integers(len(self._active)))]

    # --------------------------------------------------------------- gym API
    def _observation(self, new_task: bool) -> dict[str, np.ndarray]:
        return {
            OBSERVATION_KEY: self._state.copy(),
            TRANSITION_KEY: self._transition.copy(),
            NEW_TASK_KEY: np.array([1.0 if new_task else 0.0], dtype=np.float32),
        }

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info = dict(info)
        success = info.get("success", info.get("is_success", 0.0))
        info["is_success"] = bool(success)
        info["task_id"] = self.task_id
        info["episode_in_task"] = self._episode_in_task
        return info

    def _check_finite(self, name: str, value: np.ndarray | float, step: int | None) -> None:
        """Raise, naming the step (None: the reset) of the episode and the task, if ``value`` is not finite."""
        finite = math.isfinite(value) if isinstance(value, float) else np.isfinite(value).all()
        if not finite:
            at = "reset" if step is None else f"step {step}"
            raise ValueError(
                f"The env returned a non-finite {name} ({value}) at {at} of episode {self._episode_in_task} of task "
                f"{self.task_id}. Fix the env, or clip/mask its output."
            )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; a new trial (task) when the last one is over, or when ``options={"task": i}``."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        super().reset(seed=seed)
        forced = None if options is None else options.get("task")
        new_task = forced is not None or self._task_index is None or self._episode_in_task + 1 >= self.episodes_per_task
        if new_task:
            if forced is not None:
                if not 0 <= int(forced) < len(self.tasks):
                    raise ValueError(f"options['task']={forced} is out of range for {len(self.tasks)} tasks.")
                self._task_index = int(forced)
            else:
                self._task_index = self._sample_task_index()
            self._set_task(self.tasks[self._task_index])
            self._episode_in_task = 0
            self._transition[:] = 0.0
        else:
            self._episode_in_task += 1
        obs, info = self.env.reset(seed=seed)
        self._state = np.asarray(obs, dtype=np.float32)
        self._step_in_episode = 0
        self._check_finite("observation", self._state, None)
        return self._observation(new_task), self._info(info)

    def _normalise_action(self, action: np.ndarray, out: np.ndarray) -> None:
        """Write ``clip(2 (a - low) / (high - low) - 1, -1, 1)`` into ``out``, in place: this runs every step."""
        action = np.asarray(action, dtype=np.float32).reshape(self.action_dim)
        if not self._action_bounded:
            out[:] = action
            return
        buffer = self._action_buffer
        np.subtract(action, self._action_low, out=buffer)
        buffer *= 2.0
        buffer /= self._action_range
        buffer -= 1.0
        np.minimum(np.maximum(buffer, -1.0, out=buffer), 1.0, out=out)

    def step(self, action: np.ndarray):
        if self._task_index is None:
            raise RuntimeError("Call reset() before step().")
        obs, reward, terminated, truncated, info = self.env.step(action)
        next_state = np.asarray(obs, dtype=np.float32)
        self._check_finite("observation", next_state, self._step_in_episode)
        reward = float(reward)
        self._check_finite("reward", reward, self._step_in_episode)
        # Written in place (observations hand out copies): every numpy call costs about a microsecond, every step.
        o, a = self.obs_dim, self.action_dim
        self._transition[:o] = self._state
        self._normalise_action(action, out=self._transition[o : o + a])
        self._transition[o + a] = reward
        self._transition[o + a + 1 :] = next_state
        self._state = next_state
        self._step_in_episode += 1
        return self._observation(False), reward, bool(terminated), bool(truncated), self._info(info)

    def render(self):
        """The env's frame: an ``H x W x 3`` uint8 array with ``render_mode="rgb_array"``, None otherwise."""
        if self.render_mode is None:
            # MuJoCo's renderer would fail on a None mode with "Unexpected mode"; say what to do instead.
            gym.logger.warn(
                "render() was called on an env made without a render_mode: make it with render_mode='rgb_array' "
                "(render() returns frames) or render_mode='human' (a window)."
            )
            return None
        return self.env.render()

    def close(self):
        self.env.close()
