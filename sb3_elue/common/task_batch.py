"""Transitions sampled per task: the batch the multi-task replay buffer hands to meta-RL losses."""

from typing import NamedTuple

import torch as th


class TaskBatch(NamedTuple):
    """
    Transitions sampled per task, every tensor shaped ``[n_tasks, n_per_task, ...]``.

    ``dones`` is ``done * (1 - timeout)``: a time-limit truncation is not a termination
    (SB3's ``handle_timeout_termination`` semantics).
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    rewards: th.Tensor
    dones: th.Tensor

    def transitions(self) -> th.Tensor:
        """c = (s, a, r, s') in the layout of MetaTaskEnv's ``transition``: ``[n_tasks, n_per_task, transition_dim]``."""
        return join_transition(self.observations, self.actions, self.rewards, self.next_observations)

    def merge_tasks(self) -> "TaskBatch":
        """The same transitions as one flat batch, every tensor ``[n_tasks * n_per_task, ...]``."""
        return TaskBatch(*(merge_task_axis(x) for x in self))


def join_transition(state: th.Tensor, action: th.Tensor, reward: th.Tensor, next_state: th.Tensor) -> th.Tensor:
    """
    c = (s, a, r, s') flattened on the last axis as MetaTaskEnv's ``transition`` lays it out (the inverse of
    ``sb3_elue.envs.meta_env.split_transition``); ``reward`` has a last axis of size 1.
    """
    return th.cat([state, action, reward, next_state], dim=-1)


def merge_task_axis(x: th.Tensor) -> th.Tensor:
    """[tasks, n, d] -> [tasks * n, d] (explicit sizes: d may be 0, e.g. an empty belief without embedding)."""
    return x.reshape(x.shape[0] * x.shape[1], x.shape[-1])
