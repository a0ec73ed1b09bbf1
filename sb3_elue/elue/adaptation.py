"""
Meta-test adaptation of a meta-trained ELUE model to one held-out task (paper section 3.3, Algorithm 2).

The embedding phi is frozen. During the initial sampling (``learning_starts`` steps) the agent acts with
pi(a | s, b) and the belief b is updated every step (up to the policy's ``online_belief_limit`` transitions, the
largest context seen in meta-training); then b is fixed (appendix "Implementation Details") and, depending on the
mode, pi, Q and V are fine-tuned on the task's own data with the losses of section 3.2, each network with its own
trainable copy of b in ``"belgrad"`` (semi-amortized VAE style).

The adapted model holds an :class:`AdaptedBeliefPolicy`: the fine-tuned networks and the fixed (or trained) beliefs,
which ``predict`` uses instead of the online belief. It saves and loads like any ELUE model.
"""

import os
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, KVWriter, Logger
from stable_baselines3.common.type_aliases import GymEnv, PyTorchObs, Schedule
from stable_baselines3.common.utils import ConstantSchedule, set_random_seed
from torch import nn

from sb3_elue.common.train_logs import TrainLogs, mean_train_logs, new_train_logs
from sb3_elue.common.buffers import MultiTaskReplayBuffer, TaskBatch
from sb3_elue.common.evaluation import single_env, warn_if_train_split
from sb3_elue.elue.policies import BeliefPolicy, NetworkBeliefs
from sb3_elue.envs.meta_env import OBSERVATION_KEY
from sb3_elue.envs.vec_env import unwrap_meta_env

if TYPE_CHECKING:
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    from sb3_elue.elue.elue import ELUE

BELIEF_KEYS = ("pi", "qf", "vf")  # one belief copy per network, the keys of ELUE.betas


@dataclass(frozen=True)
class AdaptationMode:
    """
    A meta-test update method. PEARL's modes (``"pearlorg"``, ``"pearlgrad"``) are registries of the same kind.

    :param name: the mode's name (lower case)
    :param description: one line, shown in errors and in the CLI's help
    :param train_networks: gradient steps on pi, Q and V after the initial sampling
    :param train_belief: each network's copy of the fixed belief is a trainable parameter
    """

    name: str
    description: str
    train_networks: bool
    train_belief: bool


ELUE_ADAPTATION_MODES: dict[str, AdaptationMode] = {
    mode.name: mode
    for mode in (
        AdaptationMode("inference", "belief updates only, no gradient step (the paper's Inference)", False, False),
        AdaptationMode("nobelgrad", "fine-tune pi, Q and V with the fixed belief (NoBelGrad)", True, False),
        AdaptationMode("belgrad", "also train a copy of the fixed belief per network (BelGrad, ELUE's default)", True, True),
    )
}


@dataclass(frozen=True)
class AdaptationHooks:
    """
    What an algorithm plugs into :func:`adapt`'s loop (ELUE's are the default, PEARL's live in ``sb3_elue.pearl``).

    :param check: raises when the model cannot be adapted
    :param end_initial_sampling: called once when the initial sampling ends, with (model, mode, learning rate,
        the current batched observation, the policy's state)
    :param gradient_step: one gradient step, with (model, buffer, task id, batch size, logs)
    """

    check: Callable[[Any], None]
    end_initial_sampling: Callable[[Any, AdaptationMode, float, dict[str, np.ndarray], Any], None]
    gradient_step: Callable[[Any, MultiTaskReplayBuffer, int, int, TrainLogs], None]


def get_adaptation_mode(name: str, modes: Mapping[str, AdaptationMode] = ELUE_ADAPTATION_MODES) -> AdaptationMode:
    """
    The mode called ``name`` (case-insensitive: the paper writes ``BelGrad``), or an error listing the valid ones.

    :param name: a mode name
    :param modes: the algorithm's registry
    """
    mode = modes.get(str(name).lower())
    if mode is None:
        valid = "; ".join(f"{m.name!r}: {m.description}" for m in modes.values())
        raise ValueError(f"Unknown adaptation mode {name!r}. Valid modes: {valid}.")
    return mode


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space, env: gym.Env | GymEnv) -> None:
    """
    A clear error when ``env`` does not have the spaces the model was trained on (SB3's own check prints both
    spaces without saying which is which).

    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :param env: the env to adapt or evaluate on
    """
    for name, model_space, env_space in (
        ("observation", observation_space, env.observation_space),
        ("action", action_space, env.action_space),
    ):
        if model_space != env_space:
            raise ValueError(
                f"The model was trained on another {name} space than this env's.\n"
                f"  model's {name} space: {_describe(model_space)}\n"
                f"  env's {name} space:   {_describe(env_space)}\n"
                "Adapt on a held-out split of the task family the model was meta-trained on (same env id and kwargs)."
            )


def _describe(space: spaces.Space) -> str:
    """A one-line description: a Dict entry by entry, a long Box (Meta-World's) by shape, dtype and bound ranges."""
    if isinstance(space, spaces.Dict):
        return "Dict(" + ", ".join(f"{key}: {_describe(sub)}" for key, sub in space.spaces.items()) + ")"
    text = str(space)
    if isinstance(space, spaces.Box) and ("\n" in text or len(text) > 80):
        low, high = space.low, space.high
        bounds = f"low in [{low.min():.3g}, {low.max():.3g}], high in [{high.min():.3g}, {high.max():.3g}]"
        return f"Box(shape {space.shape}, {space.dtype}, {bounds})"
    return text


class AdaptedBeliefPolicy(BeliefPolicy):
    """
    A BeliefPolicy adapted to one meta-test task: each of pi, Q and V has its own copy of the belief fixed after the
    initial sampling (``adapted_belief["pi" | "qf" | "vf"]``, trainable parameters in ``"belgrad"``), and the target
    V a Polyak average of V's copy. ``predict`` uses pi's copy instead of updating a belief from the observations;
    the returned state is None. phi (encoder and decoders) is frozen; its meta-training optimizer is kept, never
    stepped, so that the saved zip has the layout of any ELUE model.

    :param observation_space: a MetaTaskEnv Dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate of the adaptation optimizers
    :param adaptation_mode: a name of ``ELUE_ADAPTATION_MODES``
    :param policy_kwargs: the keyword arguments of :class:`BeliefPolicy`
    """

    adapted_belief_target: th.Tensor
    initial_belief: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        adaptation_mode: str = "inference",
        **policy_kwargs: Any,
    ):
        super().__init__(observation_space, action_space, lr_schedule, **policy_kwargs)
        mode = get_adaptation_mode(adaptation_mode)
        self.adaptation_mode = mode.name
        prior = self.empty_belief(1)[0]
        self.adapted_belief = nn.ParameterDict(
            {key: nn.Parameter(prior.clone(), requires_grad=mode.train_belief) for key in BELIEF_KEYS}
        )
        self.register_buffer("adapted_belief_target", prior.clone())
        self.register_buffer("initial_belief", prior.clone())  # the belief fixed after the initial sampling
        if self.embedding is not None:
            self.embedding.requires_grad_(False)
        if mode.train_belief:
            # Rebuilt here (not after construction) so that ELUE.load finds the same parameter groups.
            lr = lr_schedule(1)
            actor_params = [*self.actor.parameters(), self.adapted_belief["pi"]]
            critic_params = [*self.critic.parameters(), self.adapted_belief["qf"], self.adapted_belief["vf"]]
            self.actor.optimizer = self.optimizer_class(actor_params, lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
            self.critic.optimizer = self.optimizer_class(critic_params, lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "adaptation_mode": self.adaptation_mode}

    def belief_from_observation(self, obs: PyTorchObs, state: Any) -> tuple[th.Tensor, None]:
        """pi's adapted belief for every row of ``obs``; nothing is folded in."""
        assert isinstance(obs, dict)
        return self.adapted_belief["pi"].detach().expand(obs[OBSERVATION_KEY].shape[0], -1), None

    def fix_belief(self, belief: th.Tensor) -> None:
        """Copy ``belief`` [belief_dim] into every network's belief, the target's and ``initial_belief``."""
        with th.no_grad():
            for key in BELIEF_KEYS:
                self.adapted_belief[key].copy_(belief)
            self.adapted_belief_target.copy_(belief)
            self.initial_belief.copy_(belief)

    def polyak_pairs(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        """V's parameters and its belief copy into the target V's."""
        sources, targets = super().polyak_pairs()
        return [*sources, self.adapted_belief["vf"]], [*targets, self.adapted_belief_target]

    def belief_change(self) -> float:
        """Largest distance of a network's belief from the one fixed after the initial sampling (0 unless belgrad)."""
        with th.no_grad():
            return max((self.adapted_belief[key] - self.initial_belief).norm().item() for key in BELIEF_KEYS)


@dataclass
class AdaptationResult:
    """Per-episode returns and successes of an adaptation run, in the order the episodes ended."""

    mode: str
    task_id: int
    returns: np.ndarray
    successes: np.ndarray
    lengths: np.ndarray
    timesteps: np.ndarray  # adaptation steps at the end of each episode

    def as_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "task_id": self.task_id,
            "returns": self.returns.tolist(),
            "successes": self.successes.tolist(),
            "lengths": self.lengths.tolist(),
            "timesteps": self.timesteps.tolist(),
        }


def adaptation_csv_path(log_dir: str, mode: str) -> str:
    """Where :func:`adapt` writes its CSV in ``log_dir``."""
    return os.path.join(log_dir, f"adapt_{mode}.csv")


def _make_logger(log_dir: str | None, mode: str, verbose: int) -> Logger:
    formats: list[KVWriter] = []
    if log_dir is not None:
        os.makedirs(log_dir, exist_ok=True)
        formats.append(CSVOutputFormat(adaptation_csv_path(log_dir, mode)))
    if verbose >= 1:
        formats.append(HumanOutputFormat(sys.stdout))
    return Logger(folder=log_dir, output_formats=formats)


def _adapted_policy(model: "ELUE", mode: AdaptationMode, learning_rate: float) -> AdaptedBeliefPolicy:
    """A copy of the model's policy as an AdaptedBeliefPolicy (the meta-trained weights; fresh optimizers)."""
    policy = AdaptedBeliefPolicy(
        model.observation_space,  # type: ignore[arg-type]
        model.action_space,  # type: ignore[arg-type]
        ConstantSchedule(learning_rate),
        adaptation_mode=mode.name,
        **model.policy_kwargs,
    ).to(model.device)
    missing, unexpected = policy.load_state_dict(model.policy.state_dict(), strict=False)
    own = {"adapted_belief_target", "initial_belief", *(f"adapted_belief.{key}" for key in BELIEF_KEYS)}
    assert not unexpected and set(missing) == own, (missing, unexpected)
    return policy


def gradient_step(model: "ELUE", buffer: MultiTaskReplayBuffer, task_id: int, batch_size: int, logs: TrainLogs) -> None:
    """
    One step of eqs. (Q_critic_loss), (V_critic_loss), (actor_loss) on the meta-test task: meta-training's update
    with each network's own (fixed or trainable) belief copy; b' = b, the belief being fixed.
    """
    policy = model.policy
    assert isinstance(policy, AdaptedBeliefPolicy)
    batch = TaskBatch(*(x[0] for x in buffer.sample_tasks([task_id], batch_size)))
    pi, qf, vf = (policy.adapted_belief[key].expand(batch_size, -1) for key in BELIEF_KEYS)
    model.update_networks(batch, NetworkBeliefs(pi, qf, vf, policy.adapted_belief_target.expand(batch_size, -1)), logs)


def adapt(
    model: "OffPolicyAlgorithm",
    env: GymEnv,
    total_timesteps: int,
    mode: str = "belgrad",
    task: int = 0,
    learning_starts: int | None = None,
    batch_size: int | None = None,
    train_freq: int = 1,
    gradient_steps: int | None = None,
    learning_rate: float | None = None,
    deterministic: bool = False,
    seed: int | None = None,
    log_dir: str | None = None,
    logger: Logger | None = None,
    verbose: int = 0,
    modes: Mapping[str, AdaptationMode] = ELUE_ADAPTATION_MODES,
    hooks: AdaptationHooks | None = None,
) -> AdaptationResult:
    """
    Adapt ``model`` in place to one task of ``env`` (Algorithm 2); ``model.policy`` becomes an
    :class:`AdaptedBeliefPolicy`. Every episode's return and success is recorded under ``adapt/`` keys (with the
    mean losses of the gradient steps since the previous episode) and dumped, one row per episode.

    :param model: a meta-trained ELUE model (not adapted yet), or another algorithm's with its ``modes`` and ``hooks``
    :param env: a MetaTaskEnv of held-out tasks (possibly wrapped) or a DummyVecEnv of one
    :param total_timesteps: environment steps on the task, the initial sampling included
    :param mode: a name of ``ELUE_ADAPTATION_MODES``: ``"inference"``, ``"nobelgrad"`` or ``"belgrad"``
    :param task: index of the task in ``env``'s split; it is held for the whole run
    :param learning_starts: steps of initial sampling, with the belief updated every step, before the belief is
        fixed and gradient steps start (default: the model's ``learning_starts``)
    :param batch_size: transitions per gradient step (default: the model's)
    :param train_freq: gradient steps every this many environment steps
    :param gradient_steps: gradient steps each time (default: the model's, -1 meaning ``train_freq``)
    :param learning_rate: learning rate of the adaptation optimizers (default: the model's initial one)
    :param deterministic: act deterministically (default: sample, as in meta-training's data collection)
    :param seed: seed of the RNGs (torch, numpy, random) and of the action space
    :param log_dir: write ``adapt_<mode>.csv`` there (SB3's CSV format)
    :param logger: an SB3 logger to record into instead (``log_dir`` and ``verbose`` are then ignored)
    :param verbose: 1 prints each episode's row
    :param modes: the algorithm's registry of modes (default: ELUE's)
    :param hooks: the algorithm's steps of the loop (default: ELUE's)
    :return: per-episode returns, successes, lengths and end steps
    """
    spec = get_adaptation_mode(mode, modes)
    hooks = hooks or ELUE_ADAPTATION_HOOKS
    hooks.check(model)
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps}.")
    gym_env = single_env(env)  # type: ignore[arg-type]
    meta = unwrap_meta_env(gym_env)
    check_spaces(model.observation_space, model.action_space, gym_env)  # type: ignore[arg-type]
    if not 0 <= task < len(meta.tasks):
        raise ValueError(f"task must be in [0, {len(meta.tasks)}) for this split, got {task}.")
    warn_if_train_split(meta, "adapt()")
    if seed is not None:
        set_random_seed(seed, using_cuda=model.device.type == "cuda")
        gym_env.action_space.seed(seed)
    learning_starts = model.learning_starts if learning_starts is None else learning_starts
    spec = _mode_within_budget(spec, modes, learning_starts, total_timesteps)
    batch_size = batch_size or model.batch_size
    gradient_steps = model.gradient_steps if gradient_steps is None else gradient_steps
    gradient_steps = train_freq if gradient_steps < 0 else gradient_steps
    learning_rate = model.lr_schedule(1.0) if learning_rate is None else learning_rate
    logger = logger or _make_logger(log_dir, spec.name, verbose)
    task_id = meta.task_ids[task]
    buffer = None
    if spec.train_networks:
        buffer = MultiTaskReplayBuffer(total_timesteps, model.observation_space, model.action_space, model.device)

    saved_trial_length = meta.episodes_per_task
    meta.episodes_per_task = total_timesteps + 1  # one trial: the task and the belief are kept across episodes
    episodes: dict[str, list[float]] = defaultdict(list)
    logs = new_train_logs()
    try:
        obs, _ = gym_env.reset(options={"task": task})
        state = None
        episode_return, episode_length, success = 0.0, 0, False
        for step in range(total_timesteps):
            batched = {key: value[None] for key, value in obs.items()}
            if step == learning_starts:
                hooks.end_initial_sampling(model, spec, learning_rate, batched, state)
            episode_start = np.array([episode_length == 0])
            action, state = model.policy.predict(
                batched, state=state, episode_start=episode_start, deterministic=deterministic
            )
            next_obs, reward, terminated, truncated, info = gym_env.step(action[0])
            if buffer is not None:
                next_batched = {key: value[None] for key, value in next_obs.items()}
                scaled = model.policy.scale_action(action)
                buffer.add(batched, next_batched, scaled, np.array([reward]), np.array([terminated]), [info])
            episode_return += float(reward)
            episode_length += 1
            success = success or bool(info.get("is_success", False))
            obs = next_obs
            if spec.train_networks and step + 1 > learning_starts and (step + 1 - learning_starts) % train_freq == 0:
                assert buffer is not None
                model.policy.set_training_mode(True)
                for _ in range(gradient_steps):
                    hooks.gradient_step(model, buffer, task_id, batch_size, logs)
            if terminated or truncated:
                for key, value in (("return", episode_return), ("success", float(success)), ("length", episode_length)):
                    episodes[key].append(value)
                episodes["timesteps"].append(step + 1)
                _record_episode(logger, model, spec, step + 1, episodes, logs)
                logs.clear()
                obs, _ = gym_env.reset()
                episode_return, episode_length, success = 0.0, 0, False
        if learning_starts >= total_timesteps:  # the run ended within the initial sampling
            hooks.end_initial_sampling(model, spec, learning_rate, {key: value[None] for key, value in obs.items()}, state)
    finally:
        meta.episodes_per_task = saved_trial_length
    return AdaptationResult(
        spec.name,
        task_id,
        np.asarray(episodes["return"]),
        np.asarray(episodes["success"]),
        np.asarray(episodes["length"], dtype=np.int64),
        np.asarray(episodes["timesteps"], dtype=np.int64),
    )


def _mode_within_budget(
    spec: AdaptationMode, modes: Mapping[str, AdaptationMode], learning_starts: int, total_timesteps: int
) -> AdaptationMode:
    """
    ``spec``, or the registry's mode without updates when the run ends within the initial sampling: the result, its
    CSV and the adapted model are then named after what the run did, not after updates it never made.
    """
    if not spec.train_networks or learning_starts < total_timesteps:
        return spec
    no_update = next(mode for mode in modes.values() if not mode.train_networks and not mode.train_belief)
    warnings.warn(
        f"adapt(mode={spec.name!r}) with total_timesteps={total_timesteps} <= learning_starts={learning_starts}: the "
        f"run ends within the initial sampling and makes no gradient step, so it runs (and is named) as "
        f"{no_update.name!r}. Give more total_timesteps than learning_starts, or a smaller learning_starts."
    )
    return no_update


def _fix_belief(
    model: "ELUE",
    mode: AdaptationMode,
    learning_rate: float,
    obs: dict[str, np.ndarray],
    state: tuple[np.ndarray, ...] | None,
) -> None:
    """
    End of the initial sampling: swap in an AdaptedBeliefPolicy holding the online belief, with the transition in
    the current observation folded in.
    """
    policy = _adapted_policy(model, mode, learning_rate)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        belief, _ = model.policy.belief_from_observation(obs_tensor, state)  # type: ignore[arg-type]
    policy.fix_belief(belief[0])
    model.policy = policy
    model.policy_class = AdaptedBeliefPolicy
    model.policy_kwargs = {**model.policy_kwargs, "adaptation_mode": mode.name}
    model._create_aliases()


def _record_episode(
    logger: Logger,
    model: "OffPolicyAlgorithm",
    mode: AdaptationMode,
    timesteps: int,
    episodes: dict[str, list[float]],
    logs: TrainLogs,
) -> None:
    logger.record("adapt/mode", mode.name, exclude="stdout")
    logger.record("adapt/timesteps", timesteps)
    logger.record("adapt/episode", len(episodes["return"]))
    logger.record("adapt/episode_return", episodes["return"][-1])
    logger.record("adapt/episode_success", episodes["success"][-1])
    logger.record("adapt/episode_length", episodes["length"][-1])
    for key, value in mean_train_logs(logs).items():
        logger.record(f"adapt/{key}", value)
    if isinstance(model.policy, AdaptedBeliefPolicy) and mode.train_belief:
        logger.record("adapt/belief_change", model.policy.belief_change())
    logger.dump(timesteps)


def _check_not_adapted(model: "ELUE") -> None:
    if isinstance(model.policy, AdaptedBeliefPolicy):
        raise ValueError(
            f"This model is already adapted (mode {model.policy.adaptation_mode!r}): adapt the meta-trained model."
        )


ELUE_ADAPTATION_HOOKS = AdaptationHooks(_check_not_adapted, _fix_belief, gradient_step)
