"""PEARL (Rakelly et al. 2019, "Efficient Off-Policy Meta-RL via Probabilistic Context Variables"), the baseline."""

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_elue.common import losses
from sb3_elue.common.adaptation import AdaptationMode, adaptation_modes
from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.evaluation import Observation
from sb3_elue.common.meta_algorithm import MetaOffPolicyAlgorithm
from sb3_elue.common.networks import BeliefActor, BeliefCritic
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.common.train_logs import TrainLogs
from sb3_elue.pearl.buffers import PEARLReplayBuffer
from sb3_elue.pearl.encoder import ProductOfGaussiansEncoder, sample_z
from sb3_elue.pearl.policies import PEARLPolicy

PEARL_ADAPTATION_MODES = adaptation_modes(
    AdaptationMode("pearlorg", "posterior updates and z drawn each episode, no gradient step (PEARLOrg)", False, False),
    AdaptationMode("pearlgrad", "also fine-tune pi, Q and V on the task's data, the encoder frozen (PEARLGrad)", True, False),
)


class PEARL(MetaOffPolicyAlgorithm):
    """
    PEARL: a product-of-Gaussians posterior q(z | c) over a task variable z inferred from transitions, and SAC (v1,
    with a V network, as PEARL) on (s, z). The encoder is trained only through the Q loss, plus
    ``kl_weight`` * KL(q(z | c) || N(0, I)); z is sampled from the posterior of a context drawn from each task's
    recent data (``context_buffer_size``); the actor and V see z detached. Data is collected with z from the prior
    in the first episode of each trial and from the posterior of the trial's context so far afterwards, z drawn at
    each episode start and held within the episode.

    Meta-test (``adapt``, the ELUE paper's appendix): ``"pearlorg"`` is PEARL's own protocol (the posterior updated
    from every transition, z drawn from it at each episode start, the first episode's from the prior, no parameter
    update); ``"pearlgrad"`` also fine-tunes pi, Q and V on the task's data after ``learning_starts`` steps, the
    encoder frozen. The model is adapted in place.

    Paper: Rakelly, Zhou, Quillen, Finn, Levine, "Efficient Off-Policy Meta-Reinforcement Learning via Probabilistic
    Context Variables", ICML 2019. Defaults follow its public configuration where they fit (docs/algorithm.md,
    section "PEARL").

    :param policy: the policy model ("PEARLPolicy")
    :param env: a task-sampling env (``sb3_elue.make_meta_vec_env`` or a registered ``sb3_elue/<name>`` id)
    :param learning_rate: learning rate of every optimizer (actor, critics, encoder); may be a schedule
    :param buffer_size: capacity of EACH task's RL replay ring
    :param learning_starts: environment steps collected (random actions) before any gradient step
    :param batch_size: RL transitions per gradient step, over all tasks of the meta-batch
    :param tau: Polyak coefficient of the target V network
    :param gamma: discount factor
    :param train_freq: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: gradient steps after each rollout (-1: as many as environment steps)
    :param action_noise: optional action noise, as in SB3's SAC
    :param replay_buffer_class: must be (a subclass of) ``PEARLReplayBuffer``
    :param replay_buffer_kwargs: keyword arguments of the replay buffer (``context_buffer_size`` is set from the
        argument of that name)
    :param optimize_memory_usage: not supported (must be False)
    :param meta_batch_size: tasks per gradient step (sampled with replacement among tasks with data, as PEARL);
        each gets ``batch_size // meta_batch_size`` RL transitions and one context
    :param context_size: transitions in each task's context (PEARL's ``embedding_batch_size``)
    :param context_buffer_size: capacity of each task's recent-data ring the contexts are sampled from
    :param kl_weight: weight of KL(q(z|c) || N(0, I)), summed over the meta-batch's tasks as PEARL (its kl_lambda)
    :param reward_scale: rewards are multiplied by this in the Q target (PEARL's entropy weight is 1 / reward_scale)
    :param max_grad_norm: clip the gradient of each optimizer's parameters (actor, critics, encoder) to this global
        norm (None: no clipping, as PEARL)
    :param stats_window_size: window of the rollout logging
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``activation_fn``, ``latent_dim``,
        ``encoder_arch``, ...)
    :param verbose: verbosity
    :param seed: random seed
    :param device: "cpu", "cuda" or "auto"
    :param _init_setup_model: build the networks at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"PEARLPolicy": PEARLPolicy}
    replay_buffer_base: ClassVar[type[MultiTaskReplayBuffer]] = PEARLReplayBuffer
    adaptation_modes: ClassVar[dict[str, AdaptationMode]] = PEARL_ADAPTATION_MODES
    default_adaptation_mode: ClassVar[str] = "pearlorg"
    policy: PEARLPolicy
    replay_buffer: PEARLReplayBuffer
    actor: BeliefActor
    critic: BeliefCritic
    encoder: ProductOfGaussiansEncoder

    def __init__(
        self,
        policy: str | type[PEARLPolicy] = "PEARLPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        meta_batch_size: int = 16,
        context_size: int = 64,
        context_buffer_size: int = 400,
        kl_weight: float = 0.1,
        reward_scale: float = 5.0,
        max_grad_norm: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if context_size < 1 or context_buffer_size < 1:
            raise ValueError(f"context_size ({context_size}) and context_buffer_size ({context_buffer_size}) must be >= 1.")
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            meta_batch_size=meta_batch_size,
            kl_weight=kl_weight,
            reward_scale=reward_scale,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
        )
        self.context_size = context_size
        self.context_buffer_size = context_buffer_size
        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------- setup
    def _setup_model(self) -> None:
        self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, "context_buffer_size": self.context_buffer_size}
        super()._setup_model()

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.encoder = self.policy.encoder

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "encoder"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, "encoder.optimizer"], tensors

    # -------------------------------------------------------------- training
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [*super()._optimizers(), self.encoder.optimizer]

    def update_networks(self, batch: TaskBatch, z: th.Tensor, kl_loss: th.Tensor | None, logs: TrainLogs) -> None:
        """
        One gradient step of SAC v1 on (s, z) over flat transitions [n, ...]: the update of meta-training and, with
        the encoder frozen (``kl_loss`` None, z without gradient), of ``"pearlgrad"`` adaptation.

        :param batch: flat transitions
        :param z: the task variable of each transition [n, latent_dim]; with gradient into the encoder in
            meta-training, which the Q loss alone then trains (with ``kl_loss``)
        :param kl_loss: the weighted KL term of the encoder, or None to leave the encoder as it is
        :param logs: lists of logged values, appended to
        """
        obs, actions, next_obs, rewards, dones = batch
        z_detached = z.detach()  # pi and V see z detached (PEARL: the encoder gets gradients from Q only)
        pi = self.actor(obs, z_detached)
        assert self.policy.vf_target is not None and self.critic.v_net is not None  # PEARL is SAC v1: a V network
        with th.no_grad():
            next_v, _ = self.policy.vf_target(next_obs, z_detached, sample=False)
            target_q = losses.q_target(self.reward_scale * rewards, dones, next_v, self.gamma)
        q_values, _ = self.critic.q_values(obs, z, actions, sample=False)
        v_value, _ = self.critic.v_net(obs, z_detached, sample=False)
        q_loss = losses.q_critic_loss(q_values, target_q, [None] * len(q_values), 0.0)
        # min Q at the new actions serves both V_hat (detached) and the actor loss (dQ/da only: Q's weights frozen)
        self.critic.requires_grad_(False)
        min_q_pi = self.critic.min_q(obs, z_detached, pi.actions)
        self.critic.requires_grad_(True)
        target_v = losses.v_target(min_q_pi.detach(), pi.log_prob_a.detach(), 1.0)
        v_loss = losses.v_critic_loss(v_value, target_v, None, 0.0)
        actor_loss = losses.actor_loss(pi.log_prob_a, min_q_pi, 1.0)

        loss = q_loss + v_loss + actor_loss
        modules: list[th.nn.Module] = [self.critic, self.actor]
        if kl_loss is not None:
            loss = loss + kl_loss
            modules.append(self.encoder)
        # The losses share no parameters except phi (Q loss and KL), so one backward gives each its own gradients.
        self._apply_update(
            modules, loss, logs, actor_loss=actor_loss, q_loss=q_loss, v_loss=v_loss, log_prob_pi=pi.log_prob_a.mean()
        )

    def _rl_step(self, logs: TrainLogs, batch_size: int) -> None:
        """One meta-batch: a context per task from its recent data, z ~ q(z | c), the SAC losses and the KL."""
        tasks, batch = self._sample_meta_batch(batch_size)
        context = self.replay_buffer.sample_context(tasks, self.context_size).transitions()
        mean, variance = self.encoder.context_posterior(context)
        z = sample_z(mean, variance)  # one z per task, shared by its transitions
        kl = losses.kl_to_standard_normal(mean, variance.sqrt()).sum()
        n = batch.rewards.shape[1]
        flat_z = z.unsqueeze(1).expand(-1, n, -1).reshape(len(tasks) * n, -1)
        self.update_networks(batch.merge_tasks(), flat_z, self.kl_weight * kl, logs)
        logs["kl"].append(kl.detach())
        logs["z_variance"].append(variance.detach().mean())

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """PEARL's meta-training steps (its ``_take_step``), ``gradient_steps`` meta-batches."""
        logs = self._start_training()
        for _ in range(gradient_steps):
            self._rl_step(logs, batch_size)
        self._n_updates += gradient_steps
        self._record_training(logs)

    # ------------------------------------------------------------- meta-test
    def _end_initial_sampling(
        self, mode: AdaptationMode, learning_rate: float, obs: Observation, state: tuple[np.ndarray, ...] | None
    ) -> None:
        """``"pearlgrad"``: fresh optimizers for pi and for Q and V at the adaptation's learning rate."""
        if not mode.train_networks:
            return
        for module in (self.actor, self.critic):
            module.optimizer = self.policy.optimizer_class(  # type: ignore[call-arg]
                module.parameters(), lr=learning_rate, **self.policy.optimizer_kwargs
            )

    def _adaptation_gradient_step(self, buffer: MultiTaskReplayBuffer, task_id: int, batch_size: int, logs: TrainLogs) -> None:
        """
        One step of the SAC losses on the test task: meta-training's update with z ~ q(z | c), c a context of
        ``context_size`` transitions of the task's data, the encoder frozen (no gradient, no step).
        """
        batch = TaskBatch(*(x[0] for x in buffer.sample_tasks([task_id], batch_size)))
        with th.no_grad():
            context = buffer.sample_tasks([task_id], self.context_size).transitions()
            z = sample_z(*self.encoder.context_posterior(context))
        self.update_networks(batch, z.expand(batch_size, -1), None, logs)
