"""ELUE: embedding learning and evaluation of uncertainty (Imagawa, Hiraoka, Tsuruoka), meta-training (Algorithm 1)."""

import math
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_elue.common import losses
from sb3_elue.common.adaptation import AdaptationMode
from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.evaluation import Observation
from sb3_elue.common.meta_algorithm import MetaOffPolicyAlgorithm, check_initial_actions
from sb3_elue.common.networks import NETWORK_KEYS, ActorOutput, BeliefActor, BeliefCritic, CriticLayout
from sb3_elue.common.precision import check_autocast
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.common.train_logs import TrainLogs
from sb3_elue.elue.action_entropy import ActionEntropyMixin
from sb3_elue.elue.adaptation import ELUE_ADAPTATION_MODES, AdaptedBeliefPolicy, fix_belief
from sb3_elue.elue.diagnostics import BeliefProbe, belief_diagnostics, belief_drift, belief_probe
from sb3_elue.elue.embedding import (
    EmbeddingModel,
    EmbeddingReduction,
    EmbeddingTarget,
    embedding_loss_of_rows,
)
from sb3_elue.elue.options import (
    ContextSizes,
    ContextSource,
    RLBeliefs,
    check_context_arguments,
    check_context_source,
    check_embedding_arguments,
    check_rl_beliefs,
)
from sb3_elue.elue.policies import BeliefPolicy, NetworkBeliefs
from sb3_elue.elue.training_beliefs import TrainingBeliefsMixin

EMBEDDING_LOGS = ("embedding_loss", "reward_nll", "state_nll", "kl")  # the fields of EmbeddingLoss, as logged
SATURATED_ACTION = 0.99  # |tanh(mean)| beyond this: train/action_saturation counts the action as pinned at a bound


class UpdateNoise(NamedTuple):
    """The standard normal noise of one update of n transitions (:meth:`ELUE._update_noise`)."""

    actor_w: th.Tensor | None  # [2n, w]: pi's sampled w, then zeros (its mean, for V_hat); None without bottleneck
    actor_a: th.Tensor  # [2n, action] pi2's noise in both readouts ([n, action] without bottleneck in "v1")
    q_w: th.Tensor | None  # [n_critics, n, w] each Q's w
    v_w: th.Tensor | None  # [n, w] V's w (None in critic_layout "v2")


def _regularised_log_prob(output: ActorOutput, use_bottleneck: bool) -> th.Tensor:
    """log pi(w | s, b) with the bottleneck; log pi(a | s, b) in the SAC-entropy ablation."""
    if not use_bottleneck:
        return output.log_prob_a
    assert output.log_prob_w is not None
    return output.log_prob_w


class ELUE(MetaOffPolicyAlgorithm, TrainingBeliefsMixin, ActionEntropyMixin):
    """
    ELUE: off-policy meta-RL with a permutation-invariant task embedding, trained as a conditional VAE on
    transitions sampled from each task's replay buffer (policy-independent), and belief-conditional actor, Q and V
    trained like SAC (v1, with a V network) with an information bottleneck instead of the action entropy.

    Paper: "Off-Policy Meta-Reinforcement Learning Based on Feature Embedding Spaces", Imagawa, Hiraoka, Tsuruoka.
    Defaults follow the authors' public configuration for ML1 where it is known, except the belief training (where
    the embedding step's contexts come from, what its decoders reconstruct, the beliefs pi, Q and V train on), which
    is ours and measured (docs/algorithm.md, "Defaults and where they come from").

    :param policy: the policy model ("BeliefPolicy")
    :param env: a task-sampling env (``sb3_elue.make_meta_vec_env`` or a registered ``sb3_elue/<name>`` id)
    :param learning_rate: learning rate of every optimizer (embedding, actor, critics); may be a schedule
    :param buffer_size: capacity of EACH task's replay ring; at least ``max_context`` and
        ``batch_size // meta_batch_size``
    :param learning_starts: environment steps collected before any gradient step (the initial sampling)
    :param initial_actions: what acts during the initial sampling: ``"uniform"`` (SB3's random actions, the default)
        or ``"prior_policy"`` (the untrained policy, its belief held at the prior: the authors' code)
    :param batch_size: RL transitions per gradient step, over all tasks of the meta-batch
    :param tau: Polyak coefficient of the target network (V's, or with ``critic_layout="v2"`` the Q networks')
    :param gamma: discount factor
    :param train_freq: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: gradient steps after each rollout (-1: as many as environment steps)
    :param action_noise: optional action noise, as in SB3's SAC
    :param replay_buffer_class: must be (a subclass of) ``MultiTaskReplayBuffer``
    :param replay_buffer_kwargs: keyword arguments of the replay buffer
    :param optimize_memory_usage: not supported (must be False)
    :param meta_batch_size: tasks per RL gradient step (sampled with replacement among tasks with data, as PEARL);
        each gets ``batch_size // meta_batch_size`` transitions
    :param max_context: largest context; per task and step the context size k is drawn uniformly in
        [1, max_context] (the belief b sees k - 1 transitions, b' also the transition itself)
    :param embedding_batch_size: tasks per embedding step (None: every task with data, as in Algorithm 1)
    :param embedding_train_freq: one embedding step every this many RL gradient steps
    :param initial_embedding_steps: embedding steps before the first RL step
    :param kl_weight: weight of KL(q(z|c) || N(0, I)) in the embedding loss (0.1 with the default ``"mean"``
        reduction: the calibrated belief in docs/algorithm.md; the paper's 1 goes with ``"sum"``)
    :param embedding_reduction: ``"mean"`` (the authors' code: per transition, per state dimension, KL per latent
        dimension; the default) or ``"sum"`` (the paper's eq.: log-likelihoods summed over the context and the state
        dimensions, which gives an over-confident belief where states are large, docs/algorithm.md)
    :param embedding_target: what the decoders reconstruct: ``"held_out"`` (the default, ours: as many other
        transitions of the same task, drawn afresh and uniformly from its whole buffer, also with trajectory contexts)
        or ``"context"`` (the context's own transitions, the paper)
    :param context_sizes: how many transitions the training contexts hold: ``"uniform"`` (the default: k uniform in
        [1, ``max_context``] per task and step, so that beliefs from few transitions, as at the start of a trial, are
        trained on) or ``"max"`` (the authors' code: always ``max_context`` for the embedding step and
        ``max_context - 1`` for the beliefs of the RL step, whose b' adds the transition itself)
    :param context_source: where the training contexts come from: ``"buffer"`` (the default, the paper and the
        authors' code: transitions drawn uniformly from the task's replay ring) or ``"trajectory"`` (the first k
        transitions of one stored trial of the task: what the online belief is built from at step k of a trial,
        so that pi, Q and V train on the beliefs they meet at meta-test), ``"window"`` (k consecutive stored
        transitions of the task from anywhere in a trial: what a sliding-window online belief holds,
        ``policy_kwargs=dict(online_belief_window=True)``)
    :param embedding_context_source: where the embedding step's contexts come from: ``"trajectory"`` (the default,
        ours: with ``embedding_target="held_out"`` it trains the encoder to read trial prefixes, the online belief's
        contexts, while pi, Q and V keep learning on the beliefs of ``context_source``'s draws), another of
        ``context_source``'s values, or None (as ``context_source``, the paper)
    :param rl_beliefs: the beliefs pi, Q and V train on: ``"context"`` (the paper: b from a context drawn as
        ``context_source`` and ``context_sizes`` say, shared by the task's transitions of the meta-batch, and b' with
        the transition added), ``"history"`` (each transition's own online belief, the one its action was chosen
        under: the first min(t, ``online_belief_limit``) transitions of its trial, t its step in the trial, and b'
        with one more; the beliefs met at meta-test, and values that count what a step reveals of the task) or
        ``"mixed"`` (the default, ours: history beliefs for half of each meta-batch's tasks, ``meta_batch_size //
        2``, context beliefs for the rest). ``"history"`` and ``"mixed"`` need the online belief fixed after
        ``online_belief_limit`` transitions (no sliding window)
    :param bottleneck_coef: beta, the bottleneck coefficient; a float for pi, Q and V alike or a dict with keys
        ``pi``, ``qf``, ``vf``
    :param ent_coef: None (default) uses the bottleneck; a float replaces it by SAC's action entropy with that
        coefficient and plain networks (the paper's IB vs SAC-entropy comparison); ``"auto"`` (or ``"auto_0.1"``)
        learns that coefficient as SB3's SAC does (SAC v1, with ELUE's V network and belief)
    :param action_ent_coef: None (default, the paper): pi2's actions get no entropy term; a float adds SAC's action
        entropy with that coefficient to the bottleneck's terms (actor loss and V target), ``"auto"`` (or ``"auto_0.1"``
        for an initial value) learns it as SB3's SAC does, towards ``target_entropy``
    :param target_entropy: the entropy of pi2's actions that a learned ``action_ent_coef`` or ``ent_coef`` aims
        at: ``"auto"`` (default, SB3's SAC) is -dim(action space); a lower float lets the actions saturate more
    :param ent_coef_lr: a constant learning rate for a learned ``action_ent_coef`` or ``ent_coef`` (None, the
        default: the learning rate and its schedule, as SB3's SAC). Adam moves log alpha by about this much per
        update, so it sets how fast alpha can leave its initial value
    :param actor_l2_coef: weight of an L2 penalty on pi2's Gaussian, coef * (E[mean^2] + E[log_std^2]) before tanh,
        in the actor loss (1e-3, the default and the authors' code; 0 is the paper)
    :param reward_scale: rewards are multiplied by this in the Q target
    :param use_embedding: False is the NoEmb ablation (no encoder, networks see the state alone)
    :param critic_layout: what the Q target bootstraps from: ``"v1"`` (the default, the paper: SAC v1's V network,
        trained towards E[Q(s, b, a) - beta log pi(w | s, b)], and its Polyak target V(s', b')) or ``"v2"`` (SAC v2's,
        as SB3's SAC: no V network, Polyak targets of the Q networks at an action of pi at (s', b'), w at its mean,
        minus the same regularizer). The adapted belief copies follow: in ``"v2"`` the target's belief tracks Q's.
    :param max_grad_norm: clip the gradient of each optimizer's parameters (embedding, actor, critics) to this global
        norm (None: no clipping)
    :param diagnostics_interval: log the belief diagnostics (``sb3_elue.elue.diagnostics``) under ``train/belief_*``
        every this many RL gradient steps (None: never), and ``train/belief_drift``, how far the belief of the last
        interval's probe contexts has moved since; they draw from their own seed, so a run is the same with or
        without them
    :param autocast: mixed precision of the RL updates: None (fp32, the default) or ``"bf16"``: the matmuls of pi,
        Q, V, the target V and of the encoder on the beliefs' contexts in bfloat16 under ``torch.autocast``, with fp32
        weights, Adam states and losses, and fp32 between the matmuls (the tanh-Gaussians of w and of the actions,
        the belief sums). The embedding step stays fp32 (its decoders' gradients drown in bf16's rounding once their
        sigma is small) and so does ``predict``. It pays at large batches on CPUs with AMX or AVX512-BF16 (1.6-2.1x
        at batch 4096-5120 on one core, docs/benchmarks.md) and on recent GPUs; on a CPU without them bf16 is
        emulated and about ten times slower than fp32, and the constructor warns. At small batches the actor's
        gradient through Q is noisier in bf16 (5 % off fp32's at batch 4096, 30 % at 128)
    :param compile_update: run the RL update's losses and the embedding loss (forward and backward) under
        ``torch.compile``: the same update to float rounding, with the elementwise work between the matmuls fused.
        On this project's CPU 1.03-1.15x the updates per second at batch 256 and no gain at 4096-5120
        (docs/benchmarks.md); meant for GPUs, where kernel launches dominate small updates (not measured). The first
        updates compile (up to a minute or two, once per process; a new batch shape compiles once more); off by default
    :param stats_window_size: window of the rollout logging
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``activation_fn``, ``latent_dim``,
        ``representation_dim``, ``encoder_arch``, ``decoder_arch``, ``bottleneck_layer``, ``bottleneck_dim``, ...)
    :param verbose: verbosity
    :param seed: random seed
    :param device: "cpu", "cuda" or "auto"
    :param _init_setup_model: build the networks at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BeliefPolicy": BeliefPolicy}
    adaptation_modes: ClassVar[dict[str, AdaptationMode]] = ELUE_ADAPTATION_MODES
    default_adaptation_mode: ClassVar[str] = "belgrad"
    policy: BeliefPolicy
    _belief_probe: BeliefProbe | None = None  # the contexts train/belief_drift follows, from the last interval
    actor: BeliefActor
    critic: BeliefCritic
    embedding: EmbeddingModel | None

    def __init__(
        self,
        policy: str | type[BeliefPolicy] = "BeliefPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        initial_actions: str = "uniform",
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
        max_context: int = 64,
        embedding_batch_size: int | None = None,
        embedding_train_freq: int = 2,
        initial_embedding_steps: int = 500,
        kl_weight: float = 0.1,
        embedding_reduction: EmbeddingReduction = "mean",
        embedding_target: EmbeddingTarget = "held_out",
        context_sizes: ContextSizes = "uniform",
        context_source: ContextSource = "buffer",
        embedding_context_source: ContextSource | None = "trajectory",
        rl_beliefs: RLBeliefs = "mixed",
        bottleneck_coef: float | dict[str, float] = 0.01,
        ent_coef: float | str | None = None,
        action_ent_coef: float | str | None = None,
        target_entropy: float | str = "auto",
        ent_coef_lr: float | None = None,
        actor_l2_coef: float = 1e-3,
        reward_scale: float = 5.0,
        use_embedding: bool = True,
        critic_layout: CriticLayout = "v1",
        max_grad_norm: float | None = None,
        diagnostics_interval: int | None = 1000,
        autocast: str | None = None,
        compile_update: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        check_embedding_arguments(max_context, embedding_reduction, embedding_target, embedding_train_freq)
        check_context_arguments(context_sizes, context_source)
        if embedding_context_source is not None:
            check_context_source(embedding_context_source)
        check_rl_beliefs(rl_beliefs)
        check_autocast(autocast)
        if not isinstance(compile_update, bool):
            raise TypeError(f"compile_update must be True or False, got {compile_update!r}.")
        check_initial_actions(initial_actions)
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
        self.max_context = max_context
        self.embedding_batch_size = embedding_batch_size
        self.embedding_train_freq = embedding_train_freq
        self.initial_embedding_steps = initial_embedding_steps
        self.embedding_reduction = embedding_reduction
        self.embedding_target = embedding_target
        self.context_sizes = context_sizes
        self.context_source = context_source
        self.embedding_context_source = embedding_context_source
        self.rl_beliefs = rl_beliefs
        self.bottleneck_coef = bottleneck_coef
        self.ent_coef = ent_coef
        self.action_ent_coef = action_ent_coef
        self.target_entropy = target_entropy
        self.ent_coef_lr = ent_coef_lr
        self.actor_l2_coef = actor_l2_coef
        self.use_embedding = use_embedding
        self.critic_layout = critic_layout
        self.diagnostics_interval = diagnostics_interval
        self.autocast = autocast
        self.compile_update = compile_update
        self.initial_actions = initial_actions
        self._n_embedding_updates = 0
        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------- setup
    @property
    def betas(self) -> dict[str, float]:
        """Bottleneck (or, with ``ent_coef``, entropy) coefficient of pi, Q and V."""
        if self.ent_coef is not None:
            # a learned ("auto") entropy coefficient is not a beta: it is applied as the action entropy's alpha
            return {"pi": 0.0 if isinstance(self.ent_coef, str) else float(self.ent_coef), "qf": 0.0, "vf": 0.0}
        if isinstance(self.bottleneck_coef, dict):
            missing = [k for k in NETWORK_KEYS if k not in self.bottleneck_coef]
            if missing:
                raise ValueError(f"bottleneck_coef as a dict needs the keys {NETWORK_KEYS}; missing {missing}.")
            return {k: float(self.bottleneck_coef[k]) for k in NETWORK_KEYS}
        return dict.fromkeys(NETWORK_KEYS, float(self.bottleneck_coef))

    def _setup_model(self) -> None:
        # Checked here, not in __init__: load() builds the model with default arguments, then sets the saved ones.
        self._check_buffer_size()
        self.betas  # noqa: B018  (validates bottleneck_coef before anything is built)
        self.policy_kwargs = dict(self.policy_kwargs)  # the caller's dict stays as it was passed
        self.policy_kwargs.setdefault("online_belief_limit", self.max_context)
        self.policy_kwargs["use_embedding"] = self.use_embedding
        self.policy_kwargs["critic_layout"] = self.critic_layout
        self.policy_kwargs["use_bottleneck"] = self.ent_coef is None
        self._check_history_beliefs()
        super()._setup_model()
        self._setup_action_entropy()

    def _check_history_beliefs(self) -> None:
        limit, window = self.policy_kwargs["online_belief_limit"], self.policy_kwargs.get("online_belief_window", False)
        if self.rl_beliefs != "context" and (limit is None or window):
            raise ValueError(
                f"rl_beliefs={self.rl_beliefs!r} trains on the online belief fixed after online_belief_limit transitions, but "
                f"the policy's online belief is {'a sliding window' if window else 'never fixed'} "
                f"(policy_kwargs online_belief_limit={limit}, online_belief_window={window}): set online_belief_limit "
                'to an integer and online_belief_window=False, or pass rl_beliefs="context" (the default is "mixed").'
            )

    def _check_buffer_size(self) -> None:
        per_task_batch = self.batch_size // self.meta_batch_size
        if self.buffer_size < max(self.max_context, per_task_batch):
            raise ValueError(
                f"buffer_size ({self.buffer_size}) is the capacity of each task's ring and must hold a context of "
                f"max_context ({self.max_context}) transitions and a task's share of the RL batch, batch_size // "
                f"meta_batch_size ({per_task_batch}): raise buffer_size to at least "
                f"{max(self.max_context, per_task_batch)}, or lower max_context / batch_size."
            )

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.embedding = self.policy.embedding

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "embedding", "_belief_probe"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.use_embedding:
            state_dicts.append("embedding.optimizer")
        return self._action_entropy_save_params(state_dicts, tensors)

    # -------------------------------------------------------------- training
    def _optimizers(self) -> list[th.optim.Optimizer]:
        optimizers = super()._optimizers()
        if self.embedding is not None:
            optimizers.append(self.embedding.optimizer)  # type: ignore[arg-type]
        return optimizers + self._action_entropy_optimizers()

    def _embedding_step(self, logs: TrainLogs) -> None:
        """
        Eq. (embed_loss) on contexts of k in [1, max_context] transitions from each task's own buffer. Always fp32:
        the state decoder's sigma shrinks towards exp(-6) on deterministic dynamics, and bf16's rounding of its
        inputs then dominates its gradient (cosine 0.82-0.90 to fp32's on a trained PointGoal model).
        """
        assert self.embedding is not None
        tasks = self._tasks_with_data()
        if self.embedding_batch_size is not None:
            tasks = np.random.choice(tasks, size=self.embedding_batch_size)
        draws = 2 if self.embedding_target == "held_out" else 1
        smallest = self.max_context if self.context_sizes == "max" else 1
        source = self.embedding_context_source
        rows, task_of_row, count, _ = self._context_rows(
            tasks, self.max_context, smallest, self.max_context, draws, source=source
        )
        targets = rows[1] if draws == 2 else None
        noise = th.randn(len(tasks), self.embedding.encoder.latent_dim, device=self.device)  # z's, outside the compile
        result = self._compiled("embedding_loss", embedding_loss_of_rows, dynamic=True)(
            self.embedding, rows[0], task_of_row, count, self.kl_weight, self.embedding_reduction, targets, noise
        )
        self._optimize([self.embedding], result.loss)
        self._n_embedding_updates += 1
        for key, value in zip(EMBEDDING_LOGS, th.stack(result).detach().unbind(), strict=True):
            logs[key].append(value)

    def _rl_step(self, logs: TrainLogs, batch_size: int) -> None:
        """Eqs. (Q_critic_loss), (V_critic_loss), (actor_loss) on a meta-batch of tasks."""
        flat, belief, next_belief = self._rl_meta_batch(batch_size)
        self.update_networks(flat, NetworkBeliefs(belief, belief, belief, next_belief), logs)

    def update_networks(self, batch: TaskBatch, beliefs: NetworkBeliefs, logs: TrainLogs) -> None:
        """
        One gradient step of pi, Q and V on flat transitions [n, ...] given the beliefs each network sees: the update
        of meta-training and, with the adapted belief copies, of meta-test adaptation (Algorithm 2).
        """
        noise = self._update_noise(batch.rewards.shape[0])
        with self._autocast():
            loss, logged = self._compiled("update_losses", self._update_losses)(batch, beliefs, noise)
        # The actor's and the critic's losses share no parameters, so one backward gives each its own gradients.
        self._apply_update([self.critic, self.actor], loss, logs, **logged)

    def _update_noise(self, n: int) -> UpdateNoise:
        """
        Every standard normal number of one update of ``n`` transitions, drawn in one kernel, and the zeros that
        stand for the mean of pi's w in its target readout.
        """
        action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        v1 = self.critic_layout == "v1"
        if self.ent_coef is not None:
            return UpdateNoise(None, th.randn(n if v1 else 2 * n, action_dim, device=self.device), None, None)
        shapes = [(2 * n, action_dim), (self.critic.n_critics, n, self.critic.q_width)]
        if v1:
            assert self.critic.v_net is not None
            shapes.append((n, self.critic.v_net.width))
        sizes = [math.prod(shape) for shape in shapes] + [n * self.actor.net.width]
        # pi's w comes last and the zeros right after it, so that (sampled w; mean) is one [2n, w] view
        flat = th.empty(sum(sizes) + sizes[-1], device=self.device)
        flat[: sum(sizes)].normal_()
        flat[sum(sizes) :].zero_()
        actor_a, q_w, *v_w = (x.view(shape) for x, shape in zip(flat[: sum(sizes)].split(sizes), shapes, strict=False))
        actor_w = flat[sum(sizes) - sizes[-1] :].view(2 * n, -1)
        return UpdateNoise(actor_w, actor_a, q_w, v_w[0] if v1 else None)

    def _update_losses(
        self, batch: TaskBatch, beliefs: NetworkBeliefs, noise: UpdateNoise
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eqs. (Q_critic_loss), (V_critic_loss) and (actor_loss) summed, and the values logged with them."""
        obs, actions, next_obs, rewards, dones = batch
        beta = self.betas
        use_bottleneck = self.ent_coef is None
        v1 = self.critic_layout == "v1"

        # One actor readout serves both the soft value (w at its mean) and the actor loss (w sampled).
        target_at = {} if v1 else {"target_obs": next_obs, "target_belief": beliefs.next_vf}
        pi, pi_target = self.actor.sampled_and_target(obs, beliefs.pi, noise.actor_w, noise.actor_a, **target_at)
        alpha = self._action_entropy_weight(pi.log_prob_a)
        with th.no_grad():
            # Targets use the means of the bottleneck variables (paper section 3.2)
            if v1:
                min_q_target = self.critic.min_q(obs, beliefs.qf, pi_target.actions)
            else:
                assert self.policy.critic_target is not None
                min_q_target = self.policy.critic_target.min_q(next_obs, beliefs.next_vf, pi_target.actions)
            soft_value = losses.v_target(min_q_target, _regularised_log_prob(pi_target, use_bottleneck), beta["pi"])
            if self._action_entropy_coef is not None:
                soft_value = soft_value - alpha * pi_target.log_prob_a
            if v1:  # V_hat at s trains V; the target V at s' bootstraps Q
                assert self.policy.vf_target is not None
                next_v, _ = self.policy.vf_target(next_obs, beliefs.next_vf, sample=False)
            else:  # the target Q's soft value at s' bootstraps Q
                next_v = soft_value
            target_q = losses.q_target(self.reward_scale * rewards, dones, next_v, self.gamma)

        q_values, q_log_w = self.critic.q_values(obs, beliefs.qf, actions, sample=True, noise=noise.q_w)
        q_loss = losses.q_critic_loss(q_values, target_q, q_log_w, beta["qf"])
        critic_loss, v_log_w, logged = q_loss, None, {"q_loss": q_loss}
        if v1:
            assert self.critic.v_net is not None
            v_value, v_log_w = self.critic.v_net(obs, beliefs.vf, sample=True, noise=noise.v_w)
            logged["v_loss"] = losses.v_critic_loss(v_value, soft_value, v_log_w, beta["vf"])
            critic_loss = critic_loss + logged["v_loss"]

        log_prob = _regularised_log_prob(pi, use_bottleneck)
        # The actor loss needs dQ/da only: Q's weights frozen and its belief detached, so backward skips them.
        min_q_pi = self.critic.min_q(obs, beliefs.qf.detach(), pi.actions, frozen=True)
        actor_loss = losses.actor_loss(log_prob, min_q_pi, beta["pi"])
        if self._action_entropy_coef is not None:
            actor_loss = actor_loss + alpha * pi.log_prob_a.mean()
        if self.actor_l2_coef:
            assert pi.gaussian is not None
            actor_loss = actor_loss + losses.gaussian_l2_penalty(pi.gaussian, self.actor_l2_coef)
        logged.update(actor_loss=actor_loss, log_prob_pi=log_prob.mean())
        if pi_target.gaussian is not None:  # the deterministic policy's actions pinned at a bound: a collapse to see
            mean, log_std = pi_target.gaussian.chunk(2, dim=-1)
            logged["action_saturation"] = (th.tanh(mean).abs() > SATURATED_ACTION).float().mean()
            logged["action_log_std"] = log_std.mean()  # pi2's noise: without an action entropy it can collapse
        if self._action_entropy_coef is not None:
            logged["action_ent_coef"] = th.as_tensor(alpha, device=self.device).reshape(())
        if q_log_w is not None:
            logged["bottleneck_q"] = q_log_w.mean()
        if v_log_w is not None:
            logged["bottleneck_v"] = v_log_w.mean()
        return critic_loss + actor_loss, logged

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """Algorithm 1's training steps: embedding steps (first ``initial_embedding_steps`` of them) and RL steps."""
        logs = self._start_training()
        if self.embedding is not None:
            while self._n_embedding_updates < self.initial_embedding_steps:
                self._embedding_step(logs)
        for step in range(gradient_steps):
            if self.embedding is not None and (self._n_updates + step) % self.embedding_train_freq == 0:
                self._embedding_step(logs)
            self._rl_step(logs, batch_size)
        self._n_updates += gradient_steps
        self._record_training(logs, n_embedding_updates=self._n_embedding_updates)
        self._record_belief_diagnostics(gradient_steps)

    def _record_belief_diagnostics(self, gradient_steps: int) -> None:
        """The belief diagnostics under ``train/belief_*`` when the last ``gradient_steps`` crossed an interval."""
        interval = self.diagnostics_interval
        if (
            self.embedding is None
            or interval is None
            or self._n_updates // interval == (self._n_updates - gradient_steps) // interval
        ):
            return
        if len(self.replay_buffer.task_ids()) < 2:
            return
        for key, value in belief_diagnostics(self, seed=self._n_updates).items():
            self.logger.record(f"train/belief_{key}", value)
        if self._belief_probe is not None:
            self.logger.record("train/belief_drift", belief_drift(self, self._belief_probe))
        self._belief_probe = belief_probe(self, seed=self._n_updates)

    # ------------------------------------------------------------- meta-test
    def _check_adaptable(self) -> None:
        if isinstance(self.policy, AdaptedBeliefPolicy):
            raise ValueError(
                f"This model is already adapted (mode {self.policy.adaptation_mode!r}): adapt the meta-trained model."
            )

    def _end_initial_sampling(
        self, mode: AdaptationMode, learning_rate: float, obs: Observation, state: tuple[np.ndarray, ...] | None
    ) -> None:
        """The belief fixed (with this observation's transition folded in): the policy becomes an AdaptedBeliefPolicy."""
        fix_belief(self, mode, learning_rate, obs, state)

    def _adaptation_gradient_step(self, buffer: MultiTaskReplayBuffer, task_id: int, batch_size: int, logs: TrainLogs) -> None:
        """
        One step of eqs. (Q_critic_loss), (V_critic_loss), (actor_loss) on the meta-test task: meta-training's update
        with each network's own (fixed or trainable) belief copy; b' = b, the belief being fixed.
        """
        policy = self.policy
        assert isinstance(policy, AdaptedBeliefPolicy)
        batch = TaskBatch(*(x[0] for x in buffer.sample_tasks([task_id], batch_size)))
        pi, qf, vf = (policy.adapted_belief[key].expand(batch_size, -1) for key in NETWORK_KEYS)
        self.update_networks(batch, NetworkBeliefs(pi, qf, vf, policy.adapted_belief_target.expand(batch_size, -1)), logs)

    def _adaptation_metrics(self, mode: AdaptationMode) -> dict[str, float]:
        """``belief_change`` in ``"belgrad"``: how far the trained belief copies moved from the fixed belief."""
        if isinstance(self.policy, AdaptedBeliefPolicy) and mode.train_belief:
            return {"belief_change": self.policy.belief_change()}
        return {}
