"""
The beliefs ELUE's networks train on: contexts drawn from the replay buffer as flat rows (for the embedding step and
the RL step), their beliefs b and b', the online beliefs the stored transitions were collected under, and the RL
step's meta-batch composed of either (``rl_beliefs``).
"""

import contextlib
from collections.abc import Callable

import numpy as np
import torch as th

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.task_batch import TaskBatch, merge_task_axis
from sb3_elue.elue.belief import history_beliefs
from sb3_elue.elue.embedding import EmbeddingModel
from sb3_elue.elue.options import ContextSizes, ContextSource, RLBeliefs, sample_contexts
from sb3_elue.elue.policies import BeliefPolicy

# Under autocast, the beliefs' context rows are padded to a multiple of this (ELUE._context_rows)
CONTEXT_ROW_BUCKET = 64


class TrainingBeliefsMixin:
    """ELUE's sampling of contexts and training beliefs; ELUE's attributes below are all it reads."""

    replay_buffer: MultiTaskReplayBuffer
    policy: BeliefPolicy
    embedding: EmbeddingModel | None
    device: th.device
    meta_batch_size: int
    max_context: int
    context_sizes: ContextSizes
    context_source: ContextSource
    rl_beliefs: RLBeliefs
    autocast: str | None
    _autocast: Callable[[], contextlib.AbstractContextManager]
    _sample_meta_tasks: Callable[[], np.ndarray]

    def _context_rows(
        self,
        tasks: np.ndarray,
        width: int,
        low: int,
        high: int,
        draws: int = 1,
        pad: bool = False,
        source: ContextSource | None = None,
    ) -> tuple[list[th.Tensor], th.Tensor, th.Tensor, int | None]:
        """
        Contexts of k_i transitions from each task's own buffer, k_i uniform in [low, high] per task, as flat rows:
        the first k_i of ``width`` transitions sampled per task (numpy's stream as ``sample_tasks``; no row beyond
        a context is gathered or encoded), uniform draws, the start of a stored trial or a window of one (``source``,
        by default ``context_source``).

        :param draws: independent samples of the same sizes (the embedding step's held-out targets are a second,
            always drawn uniformly)
        :param pad: pad the rows with zero transitions (of task 0) to a multiple of ``CONTEXT_ROW_BUCKET``, for
            bf16 autocast: oneDNN compiles a bf16 matmul kernel for each new shape (milliseconds each), and sum k_i
            differs at every step, so every matmul on the contexts would compile afresh
        :return: the transitions of each draw [rows, transition_dim], the task of each row [rows], k_i [tasks, 1]
            (float) and the number of real rows (None without padding)
        """
        sizes = th.randint(low, high + 1, (len(tasks),), device=self.device)
        lengths = sizes.cpu().numpy()
        task_of_row = np.repeat(np.arange(len(tasks)), lengths)
        rows = [sample_contexts(self.replay_buffer, source or self.context_source, tasks, width, lengths)]
        # held-out targets are uniform draws from the whole task buffer, whatever the contexts' source: a trial
        # prefix must then predict the task's transitions everywhere, not only those near the trial's start
        rows += [self.replay_buffer.sample_task_prefixes(tasks, width, lengths).transitions() for _ in range(draws - 1)]
        n_rows = None
        if pad:
            n_rows = len(task_of_row)
            padding = -n_rows % CONTEXT_ROW_BUCKET
            rows = [th.cat([x, x.new_zeros(padding, x.shape[1])]) for x in rows]
            task_of_row = np.concatenate([task_of_row, np.zeros(padding, dtype=task_of_row.dtype)])
        return rows, th.as_tensor(task_of_row, device=self.device), sizes.unsqueeze(-1).float(), n_rows

    def _training_beliefs(self, tasks: np.ndarray, batch: TaskBatch) -> tuple[th.Tensor, th.Tensor]:
        """
        b from a context of k - 1 transitions (k uniform in [1, max_context], or max_context: ``context_sizes``)
        shared by the task's RL transitions, and b' = b with the transition itself added, by adding its f(c) to the
        context's sum (no re-encoding).
        """
        n_tasks, n = batch.rewards.shape[:2]
        if self.embedding is None:
            empty = self.policy.empty_belief(n_tasks * n).reshape(n_tasks, n, 0)
            return empty, empty
        encoder = self.embedding.encoder
        width = max(self.max_context - 1, 1)
        with th.no_grad(), self._autocast():
            pad = self.autocast is not None
            smallest = self.max_context - 1 if self.context_sizes == "max" else 0
            (context,), task_of_row, count, n_rows = self._context_rows(tasks, width, smallest, self.max_context - 1, pad=pad)
            feature_sum = encoder.feature_sums(context, task_of_row, n_tasks, n_rows)
            next_sum = feature_sum.unsqueeze(1) + encoder.features(batch.transitions())
            # g once over both: the contexts' sums [tasks] and, for b', each transition's [tasks * n]
            both = th.cat([feature_sum, next_sum.reshape(n_tasks * n, -1)])
            counts = th.cat([count, (count + 1.0).repeat_interleave(n, dim=0)])
            beliefs = encoder.belief(both, counts)
        belief, next_belief = beliefs[:n_tasks], beliefs[n_tasks:].view(n_tasks, n, -1)
        return belief.unsqueeze(1).expand(-1, n, -1), next_belief

    def _history_meta_batch(self, tasks: np.ndarray, n_per_task: int) -> tuple[TaskBatch, th.Tensor, th.Tensor]:
        """
        ``n_per_task`` transitions of each of ``tasks``, flat, with each transition's own online belief and the one
        after it (``rl_beliefs="history"``).
        """
        assert self.embedding is not None
        limit = self.policy.online_belief_limit
        assert limit is not None  # _check_history_beliefs
        batch, trials, trial_of, steps = self.replay_buffer.sample_tasks_with_histories(tasks, n_per_task, limit)
        with th.no_grad():
            belief, next_belief = history_beliefs(self.embedding.encoder, trials, trial_of, steps, limit)
        return batch.merge_tasks(), belief, next_belief

    def _context_meta_batch(self, tasks: np.ndarray, n_per_task: int) -> tuple[TaskBatch, th.Tensor, th.Tensor]:
        """``n_per_task`` transitions of each of ``tasks``, flat, with the beliefs of training contexts."""
        batch = self.replay_buffer.sample_tasks(tasks, n_per_task)
        belief, next_belief = self._training_beliefs(tasks, batch)
        return batch.merge_tasks(), merge_task_axis(belief), merge_task_axis(next_belief)

    def _n_history_tasks(self) -> int:
        """How many of a meta-batch's tasks train on history beliefs (``rl_beliefs``): none, half or all."""
        if self.embedding is None or self.rl_beliefs == "context":
            return 0
        return self.meta_batch_size // 2 if self.rl_beliefs == "mixed" else self.meta_batch_size

    def _rl_meta_batch(self, batch_size: int) -> tuple[TaskBatch, th.Tensor, th.Tensor]:
        """
        A meta-batch, flat, with the beliefs pi, Q and V train on: the first ``_n_history_tasks()`` of its tasks with
        history beliefs, the rest with the beliefs of training contexts.
        """
        tasks = self._sample_meta_tasks()
        n_per_task, n_history = batch_size // self.meta_batch_size, self._n_history_tasks()
        parts = []
        if n_history:
            parts.append(self._history_meta_batch(tasks[:n_history], n_per_task))
        if n_history < len(tasks):
            parts.append(self._context_meta_batch(tasks[n_history:], n_per_task))
        if len(parts) == 1:
            return parts[0]
        (batch, belief, next_belief), (batch_2, belief_2, next_belief_2) = parts
        joined = TaskBatch(*(th.cat(pair) for pair in zip(batch, batch_2, strict=True)))
        return joined, th.cat([belief, belief_2]), th.cat([next_belief, next_belief_2])
