"""
Sampling that follows the trials stored in a multi-task replay buffer: the first steps of a trial (what an online
belief is built from), consecutive steps from anywhere in one (a sliding window), and each drawn transition's own
trial from its start (the belief its action was chosen under). A mixin of ``MultiTaskReplayBuffer``, which holds
the rings these read.
"""

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch as th

from sb3_elue.common.task_batch import TaskBatch


class TaskRings(Protocol):
    """What the trial samplers read of ``MultiTaskReplayBuffer``'s storage."""

    buffer_size: int
    device: th.device
    _sizes: np.ndarray
    _positions: np.ndarray
    _trial_starts: np.ndarray

    def _slots_of(self, task_ids: Sequence[int] | np.ndarray) -> np.ndarray: ...

    def _sample_rows(self, slots: np.ndarray, n_per_task: int) -> np.ndarray: ...

    def _flat(self, slots: np.ndarray, rows: np.ndarray) -> np.ndarray: ...

    def _gather(self, flat: np.ndarray) -> tuple[np.ndarray, ...]: ...


class TrialSampling:
    """The trial-structured samplers of ``MultiTaskReplayBuffer`` (see the module docstring)."""

    def sample_trial_prefixes(
        self: TaskRings, task_ids: Sequence[int] | np.ndarray, n_per_task: int, lengths: np.ndarray
    ) -> TaskBatch:
        """
        The first ``lengths[i]`` transitions of one stored trial of task i, the trial drawn uniformly among those
        with at least ``n_per_task`` transitions stored from their start on: the contexts an online belief is built from
        (the first k transitions of a trial, in order), as one flat batch in task order. A task with no such trial
        (little data, or a buffer saved before trial starts were stored) gets uniform draws, as
        :meth:`sample_task_prefixes`. Where trials are shorter than ``n_per_task``, or several envs run the same task at
        once, a prefix runs on into the task's next rows: still that task's transitions. Finding the trial starts
        scans each task's stored rows once per call (np.flatnonzero: 0.6 ms per 10^5 rows on this project's CPU): cheap at the
        benchmarks' budgets, a cost to keep in mind with rings of millions of transitions.

        :param task_ids: the tasks to sample from (repeats allowed), each must hold data
        :param n_per_task: the longest prefix asked for (>= max(lengths)), as in :meth:`sample_task_prefixes`
        :param lengths: transitions kept per task, each in [0, n_per_task]
        :return: a :class:`TaskBatch` of tensors ``[sum(lengths), ...]`` on ``self.device``
        """
        slots = self._slots_of(task_ids)
        rows = np.empty((len(slots), n_per_task), dtype=np.int64)
        offsets = np.arange(n_per_task)
        for i, slot in enumerate(slots):
            size, position = int(self._sizes[slot]), int(self._positions[slot])
            starts = np.flatnonzero(self._trial_starts[slot, :size])
            # rows from each start to the newest one, inclusive (the ring's write position is just past the newest)
            stored_from = (position - starts - 1) % self.buffer_size + 1
            starts = starts[stored_from >= n_per_task]
            if len(starts):
                rows[i] = (starts[int(np.random.random() * len(starts))] + offsets) % self.buffer_size
            else:
                rows[i] = self._sample_rows(slots[i : i + 1], n_per_task)[0]
        keep = offsets < np.asarray(lengths).reshape(-1, 1)
        fields = self._gather(self._flat(slots[:, None], rows)[keep])
        return TaskBatch(*(th.as_tensor(x, device=self.device) for x in fields))

    def sample_trial_windows(
        self: TaskRings, task_ids: Sequence[int] | np.ndarray, n_per_task: int, lengths: np.ndarray
    ) -> TaskBatch:
        """
        ``lengths[i]`` consecutive transitions of task i, in the order they were stored, from a start drawn
        uniformly among the stored rows with ``n_per_task`` stored rows from it on: what a sliding-window online
        belief holds at any step of a trial. A window may run from one trial into the task's next, as a sliding window
        over a trial of several episodes does; a ring with fewer than ``n_per_task`` rows wraps round its own rows.

        :param task_ids: the tasks to sample from (repeats allowed), each must hold data
        :param n_per_task: the longest window asked for (>= max(lengths))
        :param lengths: transitions kept per task, each in [0, n_per_task]
        :return: a :class:`TaskBatch` of tensors ``[sum(lengths), ...]`` on ``self.device``
        """
        slots = self._slots_of(task_ids)
        sizes, positions = self._sizes[slots], self._positions[slots]
        oldest = np.where(sizes == self.buffer_size, positions, 0)  # a full ring's oldest row is at its write position
        starts = (np.random.random(len(slots)) * np.maximum(sizes - n_per_task + 1, 1)).astype(np.int64)
        offsets = np.arange(n_per_task)
        rows = (oldest[:, None] + (starts[:, None] + offsets) % sizes[:, None]) % self.buffer_size
        keep = offsets < np.asarray(lengths).reshape(-1, 1)
        fields = self._gather(self._flat(slots[:, None], rows)[keep])
        return TaskBatch(*(th.as_tensor(x, device=self.device) for x in fields))

    def sample_tasks_with_histories(
        self: TaskRings, task_ids: Sequence[int] | np.ndarray, n_per_task: int, history: int
    ) -> tuple[TaskBatch, th.Tensor, th.Tensor, th.Tensor]:
        """
        :meth:`sample_tasks`' draws (the same random numbers) and, for each drawn transition, the trial it was
        collected in: what an online belief fixed after ``history`` transitions held when the transition's action
        was chosen is the first min(t, ``history``) transitions of that trial, t the transition's step in it. Each
        trial's first ``history`` rows are gathered once, however many of its transitions are drawn. A transition
        whose trial start is no longer stored (the oldest trial of a full ring) gets t = 0.

        :param task_ids: the tasks to sample from (repeats allowed), each must hold data
        :param n_per_task: transitions per task
        :param history: rows of each trial gathered from its start
        :return: the batch ``[tasks, n_per_task, ...]``; the trials' first rows ``[trials, history, transition_dim]``
            (rows past a trial's newest stored one are whatever the ring holds there: only the first t + 1 are
            meaningful); the trial of each drawn transition and its step t in the trial, ``[tasks * n_per_task]``
        """
        slots = self._slots_of(task_ids)
        rows = self._sample_rows(slots, n_per_task)
        trial_starts = rows.copy()
        steps = np.zeros(rows.shape, dtype=np.int64)
        for i, slot in enumerate(slots):
            position = int(self._positions[slot])
            starts = np.flatnonzero(self._trial_starts[slot, : self._sizes[slot]])
            if len(starts) == 0:
                continue
            # ages (rows written since; 0 = the newest) order the ring in time whether or not it has wrapped
            age = (position - 1 - rows[i]) % self.buffer_size
            start_ages = np.sort((position - 1 - starts) % self.buffer_size)
            # a row's trial began at the youngest start no younger than the row itself
            j = np.searchsorted(start_ages, age)
            found = j < len(start_ages)
            start_age = start_ages[np.minimum(j, len(start_ages) - 1)]
            trial_starts[i] = np.where(found, (position - 1 - start_age) % self.buffer_size, rows[i])
            steps[i] = np.where(found, start_age - age, 0)
        keys, trial_of = np.unique(slots[:, None] * self.buffer_size + trial_starts, return_inverse=True)
        slot_of_trial, start_of_trial = np.divmod(keys, self.buffer_size)
        trial_rows = (start_of_trial[:, None] + np.arange(history)) % self.buffer_size
        batch = self._gather(self._flat(slots[:, None], rows))
        trials = self._gather(self._flat(slot_of_trial[:, None], trial_rows))
        return (
            TaskBatch(*(th.as_tensor(x, device=self.device) for x in batch)),
            TaskBatch(*(th.as_tensor(x, device=self.device) for x in trials)).transitions(),
            th.as_tensor(trial_of.reshape(-1), device=self.device),
            th.as_tensor(steps.reshape(-1), device=self.device),
        )
