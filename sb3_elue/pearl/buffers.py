"""PEARL's two buffers: the RL replay buffer of every task and, for the encoder, a ring of each task's recent data."""

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.task_batch import TaskBatch


class PEARLReplayBuffer(MultiTaskReplayBuffer):
    """
    A :class:`MultiTaskReplayBuffer` (the RL data, ``buffer_size`` transitions per task) that also feeds every
    transition to a second one of ``context_buffer_size`` transitions per task, ``context_buffer``: PEARL samples
    the encoder's context from data collected recently (its ``enc_replay_buffer``), because an encoder trained
    through the critic degrades on off-policy context (Rakelly et al. 2019, section 4.3).

    :param buffer_size: capacity of each task's RL ring
    :param observation_space: the MetaTaskEnv ``spaces.Dict`` (its ``observation`` Box is stored)
    :param action_space: action space
    :param device: PyTorch device of the sampled tensors
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: not supported, must be False
    :param handle_timeout_termination: as :class:`MultiTaskReplayBuffer`
    :param context_buffer_size: capacity of each task's recent-data ring, from which contexts are sampled
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        context_buffer_size: int = 400,
    ):
        super().__init__(
            buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage, handle_timeout_termination
        )
        self.context_buffer = MultiTaskReplayBuffer(
            context_buffer_size, observation_space, action_space, device, n_envs, False, handle_timeout_termination
        )

    def add(
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one step of the ``n_envs`` envs in both buffers (arguments as :meth:`MultiTaskReplayBuffer.add`)."""
        super().add(obs, next_obs, action, reward, done, infos)
        self.context_buffer.n_envs = self.n_envs  # a loaded buffer may resume with another number of envs
        self.context_buffer.add(obs, next_obs, action, reward, done, infos)

    def reset(self) -> None:
        """Drop every task's data from both buffers."""
        super().reset()
        self.context_buffer.reset()

    def sample_context(self, task_ids: Sequence[int] | np.ndarray, context_size: int) -> TaskBatch:
        """
        ``context_size`` recent transitions of each task (uniformly, with replacement, from its recent-data ring).

        :param task_ids: the tasks (repeats allowed), each must hold data
        :param context_size: transitions per task
        """
        return self.context_buffer.sample_tasks(task_ids, context_size)
