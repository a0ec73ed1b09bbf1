"""What ELUE and PEARL share on top of SB3's OffPolicyAlgorithm: meta-batches and a policy state carried in collection."""

import warnings
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecFrameStack, VecNormalize, unwrap_vec_wrapper

from sb3_elue.common.save_util import CheckpointMixin


def check_meta_batch(batch_size: int, meta_batch_size: int) -> None:
    """Each task of a meta-batch gets ``batch_size // meta_batch_size`` transitions: the split must be exact."""
    if meta_batch_size < 1 or batch_size < meta_batch_size or batch_size % meta_batch_size != 0:
        raise ValueError(
            f"batch_size ({batch_size}) must be a positive multiple of meta_batch_size ({meta_batch_size}): "
            "each task of the meta-batch gets batch_size // meta_batch_size transitions."
        )


# VecEnv wrappers that change the observation apart from the transition inside it (or the reward apart from the
# reward inside the transition), so that the belief no longer describes the data the networks are trained on.
BELIEF_BREAKING_WRAPPERS: dict[type[VecEnvWrapper], str] = {
    VecNormalize: "normalises the state and the reward but not the transition the belief is computed from",
    VecFrameStack: "stacks observations, so the Dict entries no longer hold one state and one transition",
}
# SB3's generic policy names, which users try first
SB3_POLICY_NAMES = ("MlpPolicy", "MultiInputPolicy", "CnnPolicy")


def check_no_belief_breaking_wrapper(env: VecEnv) -> None:
    """Refuse a VecEnv wrapped in VecNormalize or VecFrameStack, saying why (the zoo's ``normalize`` / ``frame_stack``)."""
    for wrapper, why in BELIEF_BREAKING_WRAPPERS.items():
        if unwrap_vec_wrapper(env, wrapper) is not None:
            raise ValueError(
                f"The env is wrapped in {wrapper.__name__}, which {why}. Meta-RL algorithms here infer the task from "
                f"the transitions in the observation: remove the {wrapper.__name__} wrapper (in the zoo, drop "
                "'normalize' / 'frame_stack' from the YAML entry)."
            )


class MetaOffPolicyAlgorithm(CheckpointMixin):
    """
    An off-policy meta-RL algorithm whose policy keeps a per-env state from ``predict``'s inputs (ELUE's belief,
    PEARL's posterior). During collection that state is carried from step to step, also during the warm-up (so it is
    complete when the policy starts acting), ``episode_start`` is passed as for a recurrent policy, and the state is
    dropped whenever the env is reset (every env then starts a new task).
    """

    _policy_state: tuple[np.ndarray, ...] | None = None

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's, refusing the wrappers that break the belief (called by ``__init__``, ``set_env`` and ``load``)."""
        vec_env = CheckpointMixin._wrap_env(env, verbose, monitor_wrapper)
        check_no_belief_breaking_wrapper(vec_env)
        return vec_env

    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        """SB3's, with an error that names this algorithm's policies (SB3's says only "unknown")."""
        if policy_name in self.policy_aliases:
            return self.policy_aliases[policy_name]
        names = ", ".join(repr(name) for name in self.policy_aliases)
        generic = (
            f" SB3's {policy_name!r} does not apply: the policy must infer the task from the transitions in the observation."
            if policy_name in SB3_POLICY_NAMES
            else ""
        )
        raise ValueError(
            f"Unknown policy {policy_name!r} for {type(self).__name__}.{generic} Use {names} (e.g. "
            f"{type(self).__name__}({next(iter(self.policy_aliases))!r}, env)) or a policy class."
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_policy_state"]

    def _setup_learn(
        self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True, *args, **kwargs
    ):
        if reset_num_timesteps or self._last_obs is None:
            self._policy_state = None
        total_timesteps, callback = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, *args, **kwargs)
        if total_timesteps <= self.learning_starts:
            # Gradient steps start once num_timesteps exceeds learning_starts (SB3's OffPolicyAlgorithm)
            warnings.warn(
                f"learn() ends at {total_timesteps} env steps but learning_starts is {self.learning_starts}: no gradient "
                "step will be taken, the run only collects data. Raise total_timesteps above learning_starts or lower "
                "learning_starts."
            )
        return total_timesteps, callback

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
