"""Multi-task replay buffer: one ring of transitions per task, sampled per task for meta-RL (PEARL, ELUE)."""

import numbers
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.common.trial_sampling import TrialSampling
from sb3_elue.envs.meta_env import NEW_TASK_KEY, OBSERVATION_KEY

try:
    # Check memory used by the replay buffer when possible (as SB3 does)
    import psutil
except ImportError:  # pragma: no cover
    psutil = None


def _as_task_id(info: dict[str, Any], row: int) -> int:
    """``info["task_id"]`` as a Python int, or a clear error when the env does not report one."""
    if "task_id" not in info:
        raise KeyError(
            f"MultiTaskReplayBuffer.add: infos[{row}] has no 'task_id' (keys: {sorted(info)}). The buffer routes each "
            "transition to its task's ring with info['task_id']: train on a sb3_elue.envs.MetaTaskEnv "
            "(e.g. built with make_meta_vec_env), or make your env report an integer task_id in every step's info."
        )
    task_id = info["task_id"]
    if isinstance(task_id, np.ndarray) and task_id.ndim == 0:
        task_id = task_id.item()
    if isinstance(task_id, bool | np.bool_) or not isinstance(task_id, numbers.Integral):
        raise TypeError(
            f"MultiTaskReplayBuffer.add: infos[{row}]['task_id'] must be an integer, got {task_id!r} "
            f"({type(task_id).__name__}). Is the env a sb3_elue.envs.MetaTaskEnv that was reset before stepping? "
            "A task_id of None means no task is active."
        )
    if task_id < 0:
        raise ValueError(
            f"MultiTaskReplayBuffer.add: infos[{row}]['task_id'] is {task_id}, out of range: task ids are the "
            "non-negative indices of the tasks in their split (MetaTaskEnv's task_ids): make the env report 0, 1, ..."
        )
    return int(task_id)


class MultiTaskReplayBuffer(TrialSampling, ReplayBuffer):
    """
    Replay buffer with one ring per task, for meta-RL: the RL loss samples uniformly over all stored transitions
    (:meth:`sample`, a drop-in for SB3's ``ReplayBuffer``), the task encoder samples context per task
    (:meth:`sample_tasks`).

    Each transition is routed by ``info["task_id"]`` (reported by :class:`sb3_elue.envs.MetaTaskEnv`).
    A task's ring is allocated when the task is first seen and holds the ``buffer_size`` most recent transitions
    of that task, so a full buffer holds ``buffer_size * n_tasks`` transitions (PEARL sizes its per-task buffers
    the same way). ``buffer_size`` is not divided by ``n_envs``, unlike SB3's ``ReplayBuffer``.

    Storage: each field (s, a, s', r, done, timeout) is one array ``[task slot, ring rows, ...]`` holding all
    task rings, so a whole :meth:`sample_tasks` or :meth:`sample` batch is one vectorized ``take`` per field on the
    flat ``slot * ring rows + row`` index, with no Python loop over tasks or rows (and contiguous results).
    Both axes grow geometrically, copying only the filled rows: the slot axis when new tasks appear, the row axis
    (up to ``buffer_size``) when the fullest ring fills it, so memory follows the data stored, not the capacity.
    (Allocating the capacity up front and relying on untouched pages costing nothing does not hold where numpy
    backs large arrays with transparent huge pages: every task's first row then costs 2 MB per field.)

    With a ``spaces.Dict`` observation space (the MetaTaskEnv contract) only its ``observation`` entry, the state,
    is stored as s and s'; the ``transition`` and ``new_task`` entries are not (the context is rebuilt from stored
    transitions). A plain ``spaces.Box`` is stored as is. States, rewards and dones are stored as float32,
    actions as SB3 stores them (float64 cast to float32).

    :param buffer_size: capacity of EACH task's ring (number of transitions kept per task)
    :param observation_space: the MetaTaskEnv ``spaces.Dict`` (its ``observation`` Box is stored) or a ``spaces.Box``
    :param action_space: action space
    :param device: PyTorch device of the sampled tensors
    :param n_envs: number of parallel environments (rows of each :meth:`add` call)
    :param optimize_memory_usage: not supported, must be False
    :param handle_timeout_termination: store ``info["TimeLimit.truncated"]`` and do not treat time-limit
        truncations as terminations in the sampled ``dones`` (as SB3)
    """

    # [task slot, ring rows, *shape] storage of each field, see _field_shapes
    _observations: np.ndarray
    _actions: np.ndarray
    _next_observations: np.ndarray
    _rewards: np.ndarray
    _dones: np.ndarray
    _timeouts: np.ndarray
    _trial_starts: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ):
        if optimize_memory_usage:
            raise ValueError(
                "MultiTaskReplayBuffer does not support optimize_memory_usage=True (it stores s and s' of each task "
                "ring separately). Pass optimize_memory_usage=False to the algorithm."
            )
        if buffer_size < 1:
            raise ValueError(f"buffer_size (the capacity of each task's ring) must be >= 1, got {buffer_size}.")
        if isinstance(observation_space, spaces.Dict):
            if OBSERVATION_KEY not in observation_space.spaces:
                raise KeyError(
                    f"MultiTaskReplayBuffer needs a Dict observation space with an '{OBSERVATION_KEY}' entry "
                    f"(the MetaTaskEnv contract), got keys {list(observation_space.spaces)}."
                )
            state_space = observation_space[OBSERVATION_KEY]
        else:
            state_space = observation_space
        if not isinstance(state_space, spaces.Box):
            raise TypeError(
                f"MultiTaskReplayBuffer stores Box states, got {state_space}. Use a MetaTaskEnv (Dict space with a Box "
                f"'{OBSERVATION_KEY}') or a Box observation space."
            )
        # BaseBuffer.__init__ rather than ReplayBuffer.__init__: the latter allocates [buffer_size // n_envs, n_envs]
        # arrays for every field, which this buffer never uses (it keeps one ring per task instead). The
        # attributes that ReplayBuffer / OffPolicyAlgorithm code paths read are set below.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = int(buffer_size)  # per task, not divided by n_envs
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.state_space = state_space
        self.obs_shape = tuple(state_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self._action_dtype = np.dtype(self._maybe_cast_dtype(action_space.dtype) or np.float32)
        self._memory_warned = False
        self._init_storage()

    # ------------------------------------------------------------------ storage
    def _field_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Per-row shape and dtype of each stored field (each field is a ``[slot, ring rows, *shape]`` array)."""
        return {
            "_observations": ((self.obs_dim,), np.dtype(np.float32)),
            "_actions": ((self.action_dim,), self._action_dtype),
            "_next_observations": ((self.obs_dim,), np.dtype(np.float32)),
            "_rewards": ((), np.dtype(np.float32)),
            "_dones": ((), np.dtype(np.float32)),
            "_timeouts": ((), np.dtype(np.float32)),
            # 1 where a trial begins (the observation's new_task flag): the start of what an online belief sees
            "_trial_starts": ((), np.dtype(np.float32)),
        }

    @property
    def _row_bytes(self) -> int:
        return sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in self._field_shapes().values())

    @property
    def _ring_rows(self) -> int:
        """Rows allocated per ring (<= buffer_size): the stride of the flat index. Rings wrap only once it is full."""
        return self._observations.shape[1]

    def _rows_for(self, n_rows: int) -> int:
        """Rows to allocate per ring for ``n_rows``: the next power of two, at most ``buffer_size``."""
        return min(self.buffer_size, 1 << max(int(n_rows) - 1, 0).bit_length())

    def _flat(self, slots: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Flat indices of rows of the slots' rings. Rows past a ring's newest (meaningless by contract, e.g. a trial's
        history running past the end of the data) are taken modulo the rows allocated, so they stay in the ring."""
        return slots * self._ring_rows + rows % self._ring_rows

    def _init_storage(self) -> None:
        for name, (shape, dtype) in self._field_shapes().items():
            setattr(self, name, np.zeros((0, 0, *shape), dtype=dtype))
        self._slot_task_ids = np.zeros(0, dtype=np.int64)  # task id held by each slot
        self._positions = np.zeros(0, dtype=np.int64)  # next write index of each ring
        self._sizes = np.zeros(0, dtype=np.int64)  # filled rows of each ring (== buffer_size when full)
        self._slot_of: dict[int, int] = {}
        self._n_slots = 0

    def _grow(self, n_needed: int, rows_needed: int = 0) -> None:
        """Make room for at least ``n_needed`` slots (doubling) of at least ``rows_needed`` rows (the next power of two,
        at most ``buffer_size``), copying only the filled rows of existing rings."""
        n_alloc = max(n_needed, 2 * len(self._sizes)) if n_needed > len(self._sizes) else len(self._sizes)
        n_rows = max(self._ring_rows, self._rows_for(rows_needed))
        if psutil is not None and not self._memory_warned:
            still_needed = (n_needed * self.buffer_size - self.size()) * self._row_bytes
            available = psutil.virtual_memory().available
            if still_needed > available:
                self._memory_warned = True
                warnings.warn(
                    f"MultiTaskReplayBuffer: filling {n_needed} task rings of {self.buffer_size} transitions needs "
                    f"{still_needed / 1e9:.2f}GB more, but only {available / 1e9:.2f}GB are available. "
                    "Lower buffer_size (it is the capacity of each task's ring)."
                )
        for name in self._field_shapes():
            old = getattr(self, name)
            new = np.zeros((n_alloc, n_rows, *old.shape[2:]), dtype=old.dtype)
            for slot in range(self._n_slots):
                new[slot, : self._sizes[slot]] = old[slot, : self._sizes[slot]]
            setattr(self, name, new)
        for name in ("_slot_task_ids", "_positions", "_sizes"):
            old = getattr(self, name)
            if len(old) == n_alloc:
                continue
            new = np.zeros(n_alloc, dtype=np.int64)
            new[: len(old)] = old
            setattr(self, name, new)

    def _slot_for_new_task(self, task_id: int) -> int:
        slot = self._n_slots
        if slot >= len(self._sizes):
            self._grow(slot + 1)
        self._slot_task_ids[slot] = task_id
        self._slot_of[task_id] = slot
        self._n_slots += 1
        return slot

    def _trial_start_flags(self, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
        if isinstance(obs, dict) and NEW_TASK_KEY in obs:
            return np.asarray(obs[NEW_TASK_KEY], dtype=np.float32).reshape(self.n_envs)
        return np.zeros(self.n_envs, dtype=np.float32)  # a plain Box space: no trial starts are known

    def _states(self, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
        if isinstance(obs, dict):
            obs = obs[OBSERVATION_KEY]
        return np.asarray(obs, dtype=np.float32).reshape(self.n_envs, self.obs_dim)

    # ---------------------------------------------------------------------- add
    def add(
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Store one step of the ``n_envs`` envs, each row in the ring of its ``info["task_id"]``.

        :param obs: observations ``[n_envs, ...]`` (a dict of them for a Dict space; only the state is stored)
        :param next_obs: next observations (the terminal observation where an episode ended), same layout
        :param action: actions as SB3 stores them (scaled to [-1, 1] for bounded Box spaces) ``[n_envs, action_dim]``
        :param reward: rewards ``[n_envs]``
        :param done: episode ends ``[n_envs]`` (terminations and truncations, as the VecEnv reports them)
        :param infos: the VecEnv's infos, each with ``task_id``; ``TimeLimit.truncated`` marks a timeout
        """
        if len(infos) != self.n_envs:
            raise ValueError(f"MultiTaskReplayBuffer.add: got {len(infos)} infos for n_envs={self.n_envs}.")
        task_ids = [_as_task_id(info, row) for row, info in enumerate(infos)]
        slots = np.array(
            [self._slot_of[t] if t in self._slot_of else self._slot_for_new_task(t) for t in task_ids], dtype=np.int64
        )
        if self.handle_timeout_termination:
            timeouts = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=np.float32)
        else:
            timeouts = np.zeros(self.n_envs, dtype=np.float32)

        # Rows of the same task go to consecutive positions of its ring, in env order.
        if self.n_envs == 1:
            ranks = np.zeros(1, dtype=np.int64)
        else:
            order = np.argsort(slots, kind="stable")
            sorted_slots = slots[order]
            group_start = np.r_[0, np.flatnonzero(np.diff(sorted_slots)) + 1]
            group_len = np.diff(np.r_[group_start, self.n_envs])
            ranks = np.empty(self.n_envs, dtype=np.int64)
            ranks[order] = np.arange(self.n_envs) - np.repeat(group_start, group_len)
        write_at = (self._positions[slots] + ranks) % self.buffer_size
        if write_at.max() >= self._ring_rows:
            self._grow(self._n_slots, int(write_at.max()) + 1)
        # Fancy-index assignment copies: no modification by reference
        self._observations[slots, write_at] = self._states(obs)
        self._actions[slots, write_at] = np.asarray(action).reshape(self.n_envs, self.action_dim)
        self._next_observations[slots, write_at] = self._states(next_obs)
        self._rewards[slots, write_at] = np.asarray(reward).reshape(self.n_envs)
        self._dones[slots, write_at] = np.asarray(done).reshape(self.n_envs)
        self._timeouts[slots, write_at] = timeouts
        self._trial_starts[slots, write_at] = self._trial_start_flags(obs)
        counts = np.bincount(slots, minlength=self._n_slots)[: self._n_slots]
        self._positions[: self._n_slots] = (self._positions[: self._n_slots] + counts) % self.buffer_size
        self._sizes[: self._n_slots] = np.minimum(self._sizes[: self._n_slots] + counts, self.buffer_size)

    def reset(self) -> None:
        """Drop every task's data (and the task slots)."""
        super().reset()
        self._init_storage()

    # ------------------------------------------------------------------- counts
    def size(self) -> int:
        """
        :return: number of stored transitions, all tasks together
        """
        return int(self._sizes[: self._n_slots].sum())

    def task_ids(self) -> np.ndarray:
        """
        :return: the ids of the tasks that hold data, sorted
        """
        return np.sort(self._slot_task_ids[: self._n_slots][self._sizes[: self._n_slots] > 0])

    def task_size(self, task_id: int) -> int:
        """
        :param task_id: a task id (as reported in ``info["task_id"]``)
        :return: number of stored transitions of that task (0 for a task never seen)
        """
        slot = self._slot_of.get(int(task_id))
        return 0 if slot is None else int(self._sizes[slot])

    def task_transitions(self, task_id: int) -> TaskBatch:
        """
        :param task_id: a task id that holds data
        :return: every transition stored for the task, oldest first, as a :class:`TaskBatch` ``[1, task_size, ...]``
        """
        slot = int(self._slots_of([task_id])[0])
        size, position = int(self._sizes[slot]), int(self._positions[slot])
        # A full ring's oldest row is the next one to be overwritten
        rows = np.arange(size) if size < self.buffer_size else (position + np.arange(size)) % self.buffer_size
        fields = self._gather(self._flat(np.array([slot]), rows[None]))
        return TaskBatch(*(th.as_tensor(x, device=self.device) for x in fields))

    # ----------------------------------------------------------------- sampling
    def _slots_of(self, task_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        slots = np.array([self._slot_of.get(int(t), -1) for t in np.asarray(task_ids).reshape(-1)], dtype=np.int64)
        valid = slots >= 0
        valid[valid] = self._sizes[slots[valid]] > 0
        if not valid.all():
            missing = sorted({int(t) for t, ok in zip(np.asarray(task_ids).reshape(-1), valid, strict=True) if not ok})
            raise ValueError(
                f"MultiTaskReplayBuffer: no transitions stored for task(s) {missing}; "
                f"tasks with data: {self.task_ids().tolist()}."
            )
        return slots

    def sample_tasks(self, task_ids: Sequence[int] | np.ndarray, n_per_task: int) -> TaskBatch:
        """
        Sample ``n_per_task`` transitions of each task, uniformly with replacement within the task
        (numpy's global RNG, as SB3's buffers, so ``set_random_seed`` makes it reproducible).

        :param task_ids: the tasks to sample from (repeats allowed), each must hold data
        :param n_per_task: transitions per task
        :return: a :class:`TaskBatch` of tensors ``[len(task_ids), n_per_task, ...]`` on ``self.device``
        """
        slots = self._slots_of(task_ids)
        obs, actions, next_obs, rewards, dones = self._gather(self._flat(slots[:, None], self._sample_rows(slots, n_per_task)))
        return TaskBatch(*(th.as_tensor(x, device=self.device) for x in (obs, actions, next_obs, rewards, dones)))

    def sample_task_prefixes(self, task_ids: Sequence[int] | np.ndarray, n_per_task: int, lengths: np.ndarray) -> TaskBatch:
        """
        The first ``lengths[i]`` of the ``n_per_task`` transitions that :meth:`sample_tasks` would sample for task i
        (the same random draws), as one flat batch in task order: contexts of k_i <= ``n_per_task`` transitions
        without gathering, then masking, the rest.

        :param task_ids: the tasks to sample from (repeats allowed), each must hold data
        :param n_per_task: transitions drawn per task
        :param lengths: transitions kept per task, each in [0, n_per_task]
        :return: a :class:`TaskBatch` of tensors ``[sum(lengths), ...]`` on ``self.device``
        """
        slots = self._slots_of(task_ids)
        rows = self._sample_rows(slots, n_per_task)
        keep = np.arange(n_per_task) < np.asarray(lengths).reshape(-1, 1)
        fields = self._gather(self._flat(slots[:, None], rows)[keep])
        return TaskBatch(*(th.as_tensor(x, device=self.device) for x in fields))

    def _sample_rows(self, slots: np.ndarray, n_per_task: int) -> np.ndarray:
        """Rows [len(slots), n_per_task] drawn uniformly with replacement within each slot's ring."""
        sizes = self._sizes[slots][:, None]
        # floor(u * size) with u ~ U[0, 1): uniform over each ring's rows, ~3x faster than randint with array bounds
        return np.minimum((np.random.random((len(slots), n_per_task)) * sizes).astype(np.int64), sizes - 1)

    def _gather(self, flat: np.ndarray) -> tuple[np.ndarray, ...]:
        """
        Rows at flat indices ``slot * ring rows + row``: one ``take`` per field on its ``[slot * ring rows, ...]``
        view, so every returned array is a fresh contiguous copy (``th.as_tensor`` wraps it without copying).

        :param flat: integer array of any shape ``batch_shape``
        :return: observations, actions, next observations ``[*batch_shape, dim]``, rewards and
            ``done * (1 - timeout)`` ``[*batch_shape, 1]``
        """
        out = []
        for name in ("_observations", "_actions", "_next_observations", "_rewards"):
            field = getattr(self, name)
            out.append(field.reshape(-1, *field.shape[2:]).take(flat, axis=0))
        dones = self._dones.reshape(-1).take(flat) * (1.0 - self._timeouts.reshape(-1).take(flat))
        out[3] = out[3][..., None]
        out.append(dones[..., None])
        return tuple(out)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        Sample transitions uniformly over all stored rows of all tasks (SB3's ``ReplayBuffer.sample`` contract).

        :param batch_size: number of transitions
        :param env: associated VecNormalize, to normalize the observations and rewards when sampling
        :return: ``ReplayBufferSamples``; ``observations`` / ``next_observations`` are the states
        """
        total = self.size()
        if total == 0:
            raise ValueError("MultiTaskReplayBuffer.sample: the buffer is empty.")
        sizes = self._sizes[: self._n_slots]
        ends = np.cumsum(sizes)
        index = np.random.randint(0, total, size=batch_size)
        slots = np.searchsorted(ends, index, side="right")
        rows = index - (ends[slots] - sizes[slots])
        return self._get_samples(self._flat(slots, rows), env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        :param batch_inds: flat indices ``slot * ring rows + row`` into the task rings (see ``_flat``)
        :param env: associated VecNormalize, to normalize the observations and rewards
        """
        obs, actions, next_obs, rewards, dones = self._gather(batch_inds)
        shape = (len(batch_inds), *self.obs_shape)
        samples = (
            self._normalize_states(obs, env).reshape(shape),
            actions,
            self._normalize_states(next_obs, env).reshape(shape),
            dones,
            self._normalize_reward(rewards, env),
        )
        return ReplayBufferSamples(*(self.to_torch(x, copy=False) for x in samples))

    def _normalize_states(self, states: np.ndarray, env: VecNormalize | None) -> np.ndarray:
        if env is None or not env.norm_obs:
            return states
        if not isinstance(self.observation_space, spaces.Dict):
            return env.normalize_obs(states.reshape(-1, *self.obs_shape)).reshape(states.shape)  # type: ignore[union-attr]
        if env.norm_obs_keys is None or OBSERVATION_KEY not in env.norm_obs_keys:
            return states
        # VecNormalize.normalize_obs wants every normalized key of the Dict; only the state is stored here.
        return env._normalize_obs(states, env.obs_rms[OBSERVATION_KEY]).astype(np.float32)  # type: ignore[index]

    # ----------------------------------------------------------------- pickling
    def __getstate__(self) -> dict[str, Any]:
        # Save only the used slots and rows (never-written rows are zeros), so that allocated but empty rows do not
        # bloat the file written by save_replay_buffer; __setstate__ allocates the rows they need.
        state = self.__dict__.copy()
        n_slots = self._n_slots
        max_rows = int(self._sizes[:n_slots].max()) if n_slots else 0
        for name in self._field_shapes():
            state[name] = getattr(self, name)[:n_slots, :max_rows].copy()
        for name in ("_slot_task_ids", "_positions", "_sizes"):
            state[name] = getattr(self, name)[:n_slots].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        n_rows = self._rows_for(int(self._sizes.max()) if self._n_slots else 0)
        for name, (shape, dtype) in self._field_shapes().items():
            field = np.zeros((self._n_slots, n_rows, *shape), dtype=dtype)
            if name in state:  # buffers saved before a field existed (trial starts) load with it zero
                stored = state[name]
                field[:, : stored.shape[1]] = stored
            setattr(self, name, field)
