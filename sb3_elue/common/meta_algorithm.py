"""
What ELUE and PEARL share on top of SB3's OffPolicyAlgorithm: meta-batches of tasks, a policy state carried in
collection, the SAC-v1 update step of pi, Q and V, and meta-test adaptation (``adapt``) with its per-algorithm steps.
"""

import contextlib
import warnings
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecFrameStack, VecNormalize, unwrap_vec_wrapper
from torch import nn

from sb3_elue.common.adaptation import AdaptationMode, AdaptationResult, adapt, check_spaces
from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.evaluation import Observation, train_task_draw
from sb3_elue.common.fused_adam import fused_adam_step
from sb3_elue.common.networks import BeliefActor, BeliefCritic, check_meta_observation_space
from sb3_elue.common.policies import MetaPolicy
from sb3_elue.common.precision import AUTOCAST_DTYPES, warn_if_autocast_is_slow
from sb3_elue.common.save_util import CheckpointMixin
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.common.train_logs import TrainLogs, mean_train_logs, new_train_logs
from sb3_elue.envs.meta_env import prior_observation

SelfMetaOffPolicyAlgorithm = TypeVar("SelfMetaOffPolicyAlgorithm", bound="MetaOffPolicyAlgorithm")


def check_meta_batch(batch_size: int, meta_batch_size: int) -> None:
    """Each task of a meta-batch gets ``batch_size // meta_batch_size`` transitions: the split must be exact."""
    if meta_batch_size < 1 or batch_size < meta_batch_size or batch_size % meta_batch_size != 0:
        raise ValueError(
            f"batch_size ({batch_size}) must be a positive multiple of meta_batch_size ({meta_batch_size}): "
            "each task of the meta-batch gets batch_size // meta_batch_size transitions."
        )


# What acts during the initial sampling: SB3's uniform random actions, or the untrained policy at the prior belief
# (the authors' code collects its initial data so)
INITIAL_ACTIONS = ("uniform", "prior_policy")


def check_initial_actions(initial_actions: str) -> None:
    if initial_actions not in INITIAL_ACTIONS:
        raise ValueError(
            f"initial_actions must be one of {INITIAL_ACTIONS} (uniform random actions during learning_starts, or the "
            f"untrained policy with its belief at the prior), got {initial_actions!r}."
        )


# torch.compile's backend for compile_update: inductor fuses the elementwise work (the tests also run "aot_eager",
# the same graphs and backward without inductor's minute of code generation)
COMPILE_BACKEND = "inductor"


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


# What SB3's check_for_correct_spaces says (in load and set_env) without saying which space is the model's
SB3_SPACES_ERROR = "spaces do not match"


def _name_the_spaces(error: ValueError, observation_space: spaces.Space, action_space: spaces.Space, env: GymEnv) -> None:
    """Raise ``check_spaces``' error, which names the model's and the env's spaces, from SB3's ``error``."""
    try:
        check_spaces(observation_space, action_space, env)
    except ValueError as mismatch:
        raise mismatch from error


class MetaOffPolicyAlgorithm(CheckpointMixin):
    """
    An off-policy meta-RL algorithm whose policy keeps a per-env state from ``predict``'s inputs (ELUE's belief,
    PEARL's posterior) and trains pi, twin Q and V like SAC v1 on meta-batches of tasks.

    During collection that state is carried from step to step, also during the warm-up (so it is complete when the
    policy starts acting), ``episode_start`` is passed as for a recurrent policy, and the state is dropped whenever the
    env is reset (every env then starts a new task). ``adapt`` runs meta-test adaptation
    (:func:`sb3_elue.common.adaptation.adapt`) with the algorithm's ``adaptation_modes`` and the steps that a
    subclass overrides: ``_check_adaptable``, ``_end_initial_sampling``, ``_adaptation_gradient_step`` and
    ``_adaptation_metrics``.

    The arguments are those of SB3's ``OffPolicyAlgorithm`` (documented by ELUE and PEARL), and:

    :param meta_batch_size: tasks per RL gradient step (sampled with replacement among tasks with data, as PEARL);
        each gets ``batch_size // meta_batch_size`` transitions
    :param kl_weight: weight of the encoder's KL(q(z | c) || N(0, I))
    :param reward_scale: rewards are multiplied by this in the Q target
    :param max_grad_norm: clip the gradient of each optimizer's parameters to this global norm (None: no clipping)
    """

    # the buffer class this algorithm needs (``replay_buffer_class`` may be a subclass of it)
    replay_buffer_base: ClassVar[type[MultiTaskReplayBuffer]] = MultiTaskReplayBuffer
    adaptation_modes: ClassVar[dict[str, AdaptationMode]] = {}
    default_adaptation_mode: ClassVar[str] = ""
    policy: MetaPolicy
    replay_buffer: MultiTaskReplayBuffer
    actor: BeliefActor
    critic: BeliefCritic
    _policy_state: tuple[np.ndarray, ...] | None = None
    # mixed precision of the updates: None (fp32) or a name of AUTOCAST_DTYPES (set by the algorithms that offer it)
    autocast: str | None = None
    # what acts during the first learning_starts steps: one of INITIAL_ACTIONS (set by the algorithms that offer it)
    initial_actions: str = "uniform"
    # torch.compile the updates' loss functions (set by the algorithms that offer it)
    compile_update: bool = False

    def __init__(
        self,
        policy: str | type[MetaPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule,
        buffer_size: int,
        learning_starts: int,
        batch_size: int,
        tau: float,
        gamma: float,
        train_freq: int | tuple[int, str],
        gradient_steps: int,
        action_noise: ActionNoise | None,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        optimize_memory_usage: bool,
        meta_batch_size: int,
        kl_weight: float,
        reward_scale: float,
        max_grad_norm: float | None,
        stats_window_size: int,
        tensorboard_log: str | None,
        policy_kwargs: dict[str, Any] | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
    ):
        check_meta_batch(batch_size, meta_batch_size)
        self._check_replay_buffer_class(replay_buffer_class)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise,
            replay_buffer_class=replay_buffer_class or self.replay_buffer_base,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
            supported_action_spaces=(spaces.Box,),
        )
        self.meta_batch_size = meta_batch_size
        self.kl_weight = kl_weight
        self.reward_scale = reward_scale
        self.max_grad_norm = max_grad_norm
        # Saved with the model (load restores it over the value taken here): meta-testing on the test split of another
        # task draw warns (sb3_elue.common.evaluation.warn_if_other_task_draw).
        self.train_task_draw = train_task_draw(self.env)

    @classmethod
    def _check_replay_buffer_class(cls, replay_buffer_class: type[ReplayBuffer] | None) -> None:
        required = cls.replay_buffer_base
        if replay_buffer_class is not None and not issubclass(replay_buffer_class, required):
            raise TypeError(
                f"{cls.__name__} needs a {required.__name__} (or a subclass of it), got {replay_buffer_class.__name__}."
            )

    # ----------------------------------------------------------------- setup
    def _setup_model(self) -> None:
        if self.observation_space is not None:
            check_meta_observation_space(self.observation_space)
        super()._setup_model()
        self._create_aliases()
        warn_if_autocast_is_slow(self.autocast, self.device)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic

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
        return [*super()._excluded_save_params(), "_policy_state", "actor", "critic", "_compiled_functions"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []

    @classmethod
    def load(cls, path, env: GymEnv | None = None, *args, **kwargs):  # type: ignore[override]
        """SB3's ``load``; a model trained on other spaces than ``env``'s fails with both spaces named."""
        try:
            return super().load(path, env, *args, **kwargs)
        except ValueError as error:
            if env is not None and SB3_SPACES_ERROR in str(error):
                data, _, _ = load_from_zip_file(path, device="cpu", custom_objects=kwargs.get("custom_objects"))
                assert data is not None
                _name_the_spaces(error, data["observation_space"], data["action_space"], env)
            raise

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``; an env of other spaces than the model's fails with both spaces named."""
        try:
            super().set_env(env, force_reset)
        except ValueError as error:
            if SB3_SPACES_ERROR in str(error):
                _name_the_spaces(error, self.observation_space, self.action_space, env)
            raise

    # ------------------------------------------------------------ collection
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
        """
        SB3's, with the policy state carried (and the policy run even while actions are random). During the initial
        sampling the actions are uniform, or with ``initial_actions="prior_policy"`` the untrained policy's, its
        belief held at the prior (the observation's transition hidden, as ``evaluate_meta(belief="prior")``).
        """
        assert self._last_obs is not None, "self._last_obs was not set"
        initial = self.num_timesteps < learning_starts
        observation = self._last_obs
        if initial and self.initial_actions == "prior_policy":
            observation = prior_observation(observation)  # type: ignore[arg-type]
        policy_action, self._policy_state = self.policy.predict(
            observation,  # type: ignore[arg-type]
            state=self._policy_state,
            episode_start=self._last_episode_starts,
            deterministic=False,
        )
        if initial and self.initial_actions == "uniform":
            unscaled_action = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            unscaled_action = policy_action
        scaled_action = self.policy.scale_action(unscaled_action)
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def learn(
        self: SelfMetaOffPolicyAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMetaOffPolicyAlgorithm:
        """SB3's ``learn``; the tensorboard run is named after the algorithm unless ``tb_log_name`` is given."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # -------------------------------------------------------------- training
    def _optimizers(self) -> list[th.optim.Optimizer]:
        """Every optimizer whose learning rate follows the schedule."""
        return [self.actor.optimizer, self.critic.optimizer]

    def _start_training(self) -> TrainLogs:
        """Training mode and the scheduled learning rates, at the start of ``train``; an empty log for its steps."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self._optimizers())
        return new_train_logs()

    def _record_training(self, logs: TrainLogs, **counters: int) -> None:
        """``train/n_updates`` and the other counters, then the mean of each logged value, at the end of ``train``."""
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, count in counters.items():
            self.logger.record(f"train/{key}", count, exclude="tensorboard")
        for key, value in mean_train_logs(logs).items():
            self.logger.record(f"train/{key}", value)

    def _tasks_with_data(self) -> np.ndarray:
        tasks = self.replay_buffer.task_ids()
        if len(tasks) == 0:
            raise RuntimeError(
                f"{type(self).__name__}.train() was called with an empty replay buffer: collect data first (learning_starts)."
            )
        return tasks

    def _sample_meta_batch(self, batch_size: int) -> tuple[np.ndarray, TaskBatch]:
        """``meta_batch_size`` tasks with data (with replacement) and ``batch_size // meta_batch_size`` transitions of each."""
        tasks = self._sample_meta_tasks()
        return tasks, self.replay_buffer.sample_tasks(tasks, batch_size // self.meta_batch_size)

    def _sample_meta_tasks(self) -> np.ndarray:
        """The ``meta_batch_size`` tasks of an RL meta-batch, drawn with replacement among the tasks with data."""
        return np.random.choice(self._tasks_with_data(), size=self.meta_batch_size)

    def _autocast(self) -> contextlib.AbstractContextManager:
        """
        ``torch.autocast`` in the dtype of ``self.autocast`` on this device, or nothing (fp32). The forward passes
        of the updates run inside it; backward follows the dtypes of the forward, the weights and Adam stay fp32.
        """
        if self.autocast is None:
            return contextlib.nullcontext()
        return th.autocast(self.device.type, dtype=AUTOCAST_DTYPES[self.autocast])

    def _compiled(self, name: str, function: Callable, dynamic: bool | None = None) -> Callable:
        """
        ``function`` under ``torch.compile`` (its backward compiled with it) when ``compile_update`` is set, else
        itself. Compiled once per ``name`` and kept (not saved: a loaded model compiles afresh on its first update).

        :param dynamic: ``torch.compile``'s: True for inputs whose shapes change at every call (the embedding step's
            context rows); None compiles for the shapes seen and once more, with symbolic shapes, at a new one
            (adaptation's batches)
        """
        if not self.compile_update:
            return function
        compiled = self.__dict__.setdefault("_compiled_functions", {})
        if name not in compiled:
            compiled[name] = th.compile(function, dynamic=dynamic, backend=COMPILE_BACKEND)
        return compiled[name]

    def _optimize(self, modules: list[nn.Module], loss: th.Tensor) -> None:
        """
        One backward of ``loss``, then each module's own optimizer step, its gradient clipped first; the steps run
        as one fused kernel where the optimizers allow it (:func:`fused_adam_step`).
        """
        optimizers: list[th.optim.Optimizer] = [module.optimizer for module in modules]  # type: ignore[misc]
        for optimizer in optimizers:
            optimizer.zero_grad()
        loss.backward()
        if self.max_grad_norm is not None:
            for optimizer in optimizers:
                params = [p for group in optimizer.param_groups for p in group["params"]]
                th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        if not fused_adam_step(optimizers):
            for optimizer in optimizers:
                optimizer.step()

    def _apply_update(self, modules: list[nn.Module], loss: th.Tensor, logs: TrainLogs, **logged: th.Tensor) -> None:
        """
        The end of an update of pi, Q and V: :meth:`_optimize`, the Polyak average of V into the target V, and the
        ``logged`` values (detached) appended to ``logs``.
        """
        self._optimize(modules, loss)
        with th.no_grad():
            sources, targets = self.policy.polyak_pairs()
            th._foreach_lerp_(targets, sources, self.tau)  # Polyak, one kernel for all tensors
        for key, value in logged.items():
            logs[key].append(value.detach())

    # ------------------------------------------------------------ meta-test
    def adapt(self, env: GymEnv, total_timesteps: int, mode: str | None = None, **kwargs: Any) -> AdaptationResult:
        """
        Meta-test adaptation to one held-out task, in place: one trial of ``total_timesteps`` steps on the task with
        the policy's state updated from every transition, and, in the modes that train, gradient steps on the task's
        own data after ``learning_starts`` steps. The modes are the algorithm's ``adaptation_modes``.

        :param env: a MetaTaskEnv of held-out tasks, or a DummyVecEnv of one
        :param total_timesteps: environment steps on the task, the initial sampling included
        :param mode: a name of ``adaptation_modes``, case-insensitive (None: ``default_adaptation_mode``)
        :param kwargs: ``task``, ``learning_starts``, ``batch_size``, ``train_freq``, ``gradient_steps``,
            ``learning_rate``, ``deterministic``, ``seed``, ``log_dir``, ``logger``, ``verbose``: see
            :func:`sb3_elue.common.adaptation.adapt`
        :return: per-episode returns and successes
        """
        return adapt(self, env, total_timesteps, mode, **kwargs)

    def _check_adaptable(self) -> None:
        """Raise when the model cannot be adapted (called before anything runs)."""

    def _end_initial_sampling(
        self, mode: AdaptationMode, learning_rate: float, obs: Observation, state: tuple[np.ndarray, ...] | None
    ) -> None:
        """
        Called once, when the initial sampling ends (at the step ``learning_starts``, or after the last step when the
        run ends first).

        :param mode: the mode the run is in
        :param learning_rate: the learning rate of the adaptation's gradient steps
        :param obs: the observation about to be acted on, as a batch of one
        :param state: the policy's state before it
        """

    def _adaptation_gradient_step(self, buffer: MultiTaskReplayBuffer, task_id: int, batch_size: int, logs: TrainLogs) -> None:
        """
        One gradient step on the test task's data (modes with ``train_networks``).

        :param buffer: the task's transitions so far
        :param task_id: the task's id in ``buffer``
        :param batch_size: transitions per gradient step
        :param logs: where the losses are appended
        """
        raise NotImplementedError(f"{type(self).__name__} has no adaptation mode that trains the networks.")

    def _adaptation_metrics(self, mode: AdaptationMode) -> dict[str, float]:
        """Values recorded under ``adapt/`` with each episode, beside its return and the mean losses."""
        return {}
