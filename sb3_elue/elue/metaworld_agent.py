"""
ELUE as a ``metaworld.evaluation.MetaLearningAgent``: Meta-World's own meta-test protocol
(``metaworld.evaluation.metalearning_evaluation``) run on an ELUE model.
"""

from typing import Any

import numpy as np
import torch as th

from sb3_elue.common.task_batch import join_transition
from sb3_elue.elue.belief import update_belief_state
from sb3_elue.envs.meta_env import NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, transition_dim


class MetaWorldAgent:
    """
    An ELUE model as a ``metaworld.evaluation.MetaLearningAgent``, so that
    ``metaworld.evaluation.metalearning_evaluation(MetaWorldAgent(model), envs)`` runs Meta-World's own protocol on
    its vector envs (e.g. ``gym.make_vec("Meta-World/ML1-test", env_name="reach-v3", max_episode_steps=150)``, the
    paper's episode length; Meta-World's default is 500). Each sub-env holds a task and its own belief. The model must
    be meta-trained on the same Meta-World family (39-dim states, 4-dim actions).

    How the protocol maps to Algorithm 2 (its ``"inference"`` mode, every sub-env a meta-test task):

    - ``init()``: every sub-env has a new task: the beliefs restart from the prior.
    - ``adapt_action(obs)``: the adaptation episodes are the initial sampling. The last transition
      c = (s, a, r, s') of each sub-env is folded into its belief (``update_belief_state``, up to the policy's
      ``online_belief_limit`` transitions, as in ``predict``), then a ~ pi(a | s, b) (sampled unless
      ``deterministic_adaptation``).
    - ``step(timestep)``: (s, a, r) is held until the next observation brings s'. The transition that ends an
      episode is dropped: with autoreset the next observation is the next episode's first state, and the protocol
      does not pass the final one.
    - ``adapt()``: the belief is fixed, from every adaptation transition since ``init()`` (several adaptation rounds
      keep accumulating into it). There is no gradient step: one model serves all the sub-envs' tasks at once, so
      fine-tuning (``"nobelgrad"``, ``"belgrad"``) is ``ELUE.adapt``'s job, one task at a time.
    - ``eval_action(obs)``: pi(a | s, b) with the fixed belief (deterministic unless ``deterministic=False``); the
      evaluation episodes do not change it.
    - ``reset(env_mask)``: episode ends. A belief spans the task's whole trial, so it is kept; only a held
      transition of those sub-envs is dropped.

    :param model: a meta-trained ELUE model (anything with a ``BeliefPolicy`` as ``policy``)
    :param deterministic: deterministic actions in the evaluation episodes
    :param deterministic_adaptation: deterministic actions in the adaptation episodes
    """

    def __init__(self, model: Any, deterministic: bool = True, deterministic_adaptation: bool = False):
        self.policy = model.policy
        self.deterministic = deterministic
        self.deterministic_adaptation = deterministic_adaptation
        self._state: tuple[th.Tensor, ...] | None = None  # running belief state per sub-env (sum of f(c), count, ...)
        self._held: tuple[np.ndarray, ...] | None = None  # (s, a, r, done) of the last step, waiting for s'
        self._fixed_belief: th.Tensor | None = None

    def _states(self, observations: np.ndarray) -> th.Tensor:
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.policy.obs_dim:
            raise ValueError(
                f"MetaWorldAgent: the model was trained on {self.policy.obs_dim}-dim states, the vector env gives "
                f"observations of shape {obs.shape}. Evaluate on the Meta-World family the model was trained on."
            )
        return th.as_tensor(obs, device=self.policy.device)

    def _belief(self, n_envs: int) -> th.Tensor:
        encoder = self.policy.encoder
        if encoder is None or self._state is None:
            return self.policy.empty_belief(n_envs)
        return encoder.belief(self._state[0], self._state[1])

    def _act(self, states: th.Tensor, belief: th.Tensor, deterministic: bool) -> np.ndarray:
        self.policy.set_training_mode(False)
        actions = self.policy.actor(states, belief, deterministic=deterministic).actions
        return self.policy.unscale_action(actions.cpu().numpy())

    def init(self) -> None:
        self._state, self._held, self._fixed_belief = None, None, None

    @th.no_grad()
    def adapt_action(self, observations: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        states = self._states(observations)
        n_envs = states.shape[0]
        encoder = self.policy.encoder
        if encoder is not None:
            size = transition_dim(self.policy.obs_dim, self.policy.action_dim)
            transitions = th.zeros(n_envs, size, device=states.device)
            valid = th.zeros(n_envs, 1, dtype=th.bool, device=states.device)
            if self._held is not None:
                s, a, r, done = self._held
                scaled = np.clip(self.policy.scale_action(a), -1.0, 1.0)  # as MetaTaskEnv stores actions
                s_t, a_t, r_t = (th.as_tensor(x, dtype=th.float32, device=states.device) for x in (s, scaled, r[:, None]))
                transitions = join_transition(s_t, a_t, r_t, states)
                valid = th.as_tensor(~done, device=states.device).reshape(n_envs, 1)
            new_task = th.full((n_envs, 1), float(self._state is None), device=states.device)
            obs = {OBSERVATION_KEY: states, TRANSITION_KEY: transitions, NEW_TASK_KEY: new_task}
            limit, window = self.policy.online_belief_limit, self.policy.online_belief_window
            new_state = update_belief_state(encoder, obs, self._state, limit, window=window)
            if self._state is not None:  # sub-envs without a complete transition keep their belief
                new_state = tuple(
                    th.where(valid.reshape(n_envs, *[1] * (new.dim() - 1)), new, old)
                    for new, old in zip(new_state, self._state, strict=True)
                )
            self._state = new_state
        self._held = None
        return self._act(states, self._belief(n_envs), self.deterministic_adaptation), {}

    def step(self, timestep: Any) -> None:
        done = np.logical_or(timestep.terminated, timestep.truncated)
        self._held = (
            np.asarray(timestep.observation, dtype=np.float32),
            np.asarray(timestep.action, dtype=np.float32),
            np.asarray(timestep.reward, dtype=np.float32),
            np.asarray(done, dtype=bool),
        )

    def adapt(self) -> None:
        self._held = None  # the protocol resets the envs after each adaptation round
        if self._state is not None:
            self._fixed_belief = self._belief(self._state[0].shape[0])

    @th.no_grad()
    def eval_action(self, observations: np.ndarray) -> np.ndarray:
        states = self._states(observations)
        belief = self._fixed_belief if self._fixed_belief is not None else self._belief(states.shape[0])
        return self._act(states, belief, self.deterministic)

    def reset(self, env_mask: np.ndarray) -> None:
        if self._held is not None:
            self._held = (*self._held[:3], self._held[3] | np.asarray(env_mask, dtype=bool))
