"""What ELUE and PEARL share on top of SB3's OffPolicyAlgorithm: meta-batches and a policy state carried in collection."""

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_elue.common.save_util import CheckpointMixin


def check_meta_batch(batch_size: int, meta_batch_size: int) -> None:
    """Each task of a meta-batch gets ``batch_size // meta_batch_size`` transitions: the split must be exact."""
    if meta_batch_size < 1 or batch_size < meta_batch_size or batch_size % meta_batch_size != 0:
        raise ValueError(
            f"batch_size ({batch_size}) must be a positive multiple of meta_batch_size ({meta_batch_size}): "
            "each task of the meta-batch gets batch_size // meta_batch_size transitions."
        )


class MetaOffPolicyAlgorithm(CheckpointMixin):
    """
    An off-policy meta-RL algorithm whose policy keeps a per-env state from ``predict``'s inputs (ELUE's belief,
    PEARL's posterior). During collection that state is carried from step to step, also during the warm-up (so it is
    complete when the policy starts acting), ``episode_start`` is passed as for a recurrent policy, and the state is
    dropped whenever the env is reset (every env then starts a new task).
    """

    _policy_state: tuple[np.ndarray, ...] | None = None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_policy_state"]

    def _setup_learn(
        self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True, *args, **kwargs
    ):
        if reset_num_timesteps or self._last_obs is None:
            self._policy_state = None
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, *args, **kwargs)

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's, with the policy state carried (and the policy run even while actions are random)."""
        assert self._last_obs is not None, "self._last_obs was not set"
        policy_action, self._policy_state = self.policy.predict(
            self._last_obs,  # type: ignore[arg-type]
            state=self._policy_state,
            episode_start=self._last_episode_starts,
            deterministic=False,
        )
        if self.num_timesteps < learning_starts:
            unscaled_action = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            unscaled_action = policy_action
        scaled_action = self.policy.scale_action(unscaled_action)
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # OffPolicyAlgorithm never updates it: the next observation starts an episode where this step ended one.
        self._last_episode_starts = dones
