"""
Meta-test adaptation to one held-out task (ELUE's Algorithm 2 and PEARL's meta-test), the loop both algorithms run.

An algorithm names its modes (:class:`AdaptationMode`, ``adaptation_modes``) and overrides the steps of
``MetaOffPolicyAlgorithm`` that :func:`adapt` calls: ``_check_adaptable`` (before anything runs),
``_end_initial_sampling`` (once, when the initial sampling ends), ``_adaptation_gradient_step`` (each gradient step
on the task's own data) and ``_adaptation_metrics`` (extra values logged per episode). The loop itself drives one
trial of ``total_timesteps`` steps on the task with the meta-test protocol's :class:`TrialRunner`, records every
episode under ``adapt/`` and returns the per-episode returns.
"""

import os
import sys
import warnings
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, KVWriter, Logger
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import set_random_seed

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.evaluation import (
    TrialRunner,
    batch_observation,
    single_env,
    trial_length,
    warn_if_other_task_draw,
    warn_if_train_split,
)
from sb3_elue.common.train_logs import TrainLogs, mean_train_logs, new_train_logs
from sb3_elue.envs.meta_env import MetaTaskEnv
from sb3_elue.envs.vec_env import unwrap_meta_env

if TYPE_CHECKING:
    from sb3_elue.common.meta_algorithm import MetaOffPolicyAlgorithm


@dataclass(frozen=True)
class AdaptationMode:
    """
    A meta-test update method, one entry of an algorithm's ``adaptation_modes``.

    :param name: the mode's name (lower case)
    :param description: one line, shown in errors and in the CLI's help
    :param train_networks: gradient steps on pi, Q and V after the initial sampling
    :param train_belief: each network's copy of the fixed belief is a trainable parameter
    """

    name: str
    description: str
    train_networks: bool
    train_belief: bool


def adaptation_modes(*modes: AdaptationMode) -> dict[str, AdaptationMode]:
    """A registry of modes, keyed by name."""
    return {mode.name: mode for mode in modes}


def get_adaptation_mode(name: str, modes: Mapping[str, AdaptationMode]) -> AdaptationMode:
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
    spaces without saying which is which): raised by ``load`` with an env and by :func:`adapt`.

    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :param env: the env to load with, adapt or evaluate on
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
                "Use an env of the task family the model was meta-trained on (same env id and kwargs; for meta-testing, "
                "its held-out split)."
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


@dataclass(frozen=True)
class AdaptationSchedule:
    """
    When and how the networks are updated, the model's own settings where not given.

    :param learning_starts: steps of initial sampling (the belief updated every step) before gradient steps start
    :param batch_size: transitions per gradient step
    :param train_freq: gradient steps every this many environment steps
    :param gradient_steps: gradient steps each time
    :param learning_rate: learning rate of the adaptation optimizers
    """

    learning_starts: int
    batch_size: int
    train_freq: int
    gradient_steps: int
    learning_rate: float

    @classmethod
    def of(
        cls,
        model: "MetaOffPolicyAlgorithm",
        learning_starts: int | None = None,
        batch_size: int | None = None,
        train_freq: int = 1,
        gradient_steps: int | None = None,
        learning_rate: float | None = None,
    ) -> "AdaptationSchedule":
        """
        The schedule with the model's ``learning_starts``, ``batch_size``, ``gradient_steps`` (-1: ``train_freq``) and
        initial learning rate where an argument is None.
        """
        gradient_steps = model.gradient_steps if gradient_steps is None else gradient_steps
        return cls(
            model.learning_starts if learning_starts is None else learning_starts,
            batch_size or model.batch_size,
            train_freq,
            train_freq if gradient_steps < 0 else gradient_steps,
            model.lr_schedule(1.0) if learning_rate is None else learning_rate,
        )

    def trains_after(self, steps: int) -> bool:
        """Whether gradient steps follow the ``steps``-th environment step."""
        return steps > self.learning_starts and (steps - self.learning_starts) % self.train_freq == 0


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


def adapt(
    model: "MetaOffPolicyAlgorithm",
    env: GymEnv,
    total_timesteps: int,
    mode: str | None = None,
    task: int = 0,
    deterministic: bool = False,
    seed: int | None = None,
    log_dir: str | None = None,
    logger: Logger | None = None,
    verbose: int = 0,
    **schedule: Any,
) -> AdaptationResult:
    """
    Adapt ``model`` in place to one task of ``env``: one trial of ``total_timesteps`` steps on the task, the policy's
    state carried across its episodes, the algorithm's steps at the end of the initial sampling and after it. Every
    episode's return and success is recorded under ``adapt/`` keys (with the mean losses of the gradient steps since
    the previous episode) and dumped, one row per episode.

    :param model: a meta-trained ELUE or PEARL model
    :param env: a MetaTaskEnv of held-out tasks (possibly wrapped) or a DummyVecEnv of one
    :param total_timesteps: environment steps on the task, the initial sampling included
    :param mode: a name of ``model.adaptation_modes`` (None: ``model.default_adaptation_mode``)
    :param task: index of the task in ``env``'s split; it is held for the whole run
    :param deterministic: act deterministically (default: sample, as in meta-training's data collection)
    :param seed: seed of the RNGs (torch, numpy, random) and of the action space
    :param log_dir: write ``adapt_<mode>.csv`` there (SB3's CSV format)
    :param logger: an SB3 logger to record into instead (``log_dir`` and ``verbose`` are then ignored)
    :param verbose: 1 prints each episode's row
    :param schedule: ``learning_starts``, ``batch_size``, ``train_freq``, ``gradient_steps``, ``learning_rate``: see
        :class:`AdaptationSchedule` (default: the model's)
    :return: per-episode returns, successes, lengths and end steps
    """
    spec = get_adaptation_mode(mode or model.default_adaptation_mode, model.adaptation_modes)
    model._check_adaptable()
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps}.")
    gym_env, meta = _task_env(model, env, task)
    if seed is not None:
        set_random_seed(seed, using_cuda=model.device.type == "cuda")
        gym_env.action_space.seed(seed)
    plan = AdaptationSchedule.of(model, **schedule)
    spec = _mode_within_budget(spec, model.adaptation_modes, plan.learning_starts, total_timesteps)
    logger = logger or _make_logger(log_dir, spec.name, verbose)
    runner = TrialRunner(gym_env, model, deterministic)
    with trial_length(meta, total_timesteps + 1):  # one trial: the task and the belief are kept across episodes
        episodes = _run_trial(model, runner, task, meta.task_ids[task], spec, plan, total_timesteps, logger)
    return AdaptationResult(
        spec.name,
        meta.task_ids[task],
        np.asarray(episodes["return"]),
        np.asarray(episodes["success"]),
        np.asarray(episodes["length"], dtype=np.int64),
        np.asarray(episodes["timesteps"], dtype=np.int64),
    )


def _task_env(model: "MetaOffPolicyAlgorithm", env: GymEnv, task: int) -> tuple[gym.Env, MetaTaskEnv]:
    """The env to adapt on and its MetaTaskEnv, checked against the model and the task index."""
    gym_env = single_env(env)  # type: ignore[arg-type]
    meta = unwrap_meta_env(gym_env)
    check_spaces(model.observation_space, model.action_space, gym_env)  # type: ignore[arg-type]
    if not 0 <= task < len(meta.tasks):
        raise ValueError(f"task must be in [0, {len(meta.tasks)}) for this split, got {task}.")
    warn_if_train_split(meta, "adapt()")
    warn_if_other_task_draw(model, meta, "adapt()")
    return gym_env, meta


def _run_trial(
    model: "MetaOffPolicyAlgorithm",
    runner: TrialRunner,
    task: int,
    task_id: int,
    spec: AdaptationMode,
    plan: AdaptationSchedule,
    total_timesteps: int,
    logger: Logger,
) -> dict[str, list[float]]:
    """The adaptation's trial: initial sampling, then gradient steps on the task's own data; the episodes' values."""
    buffer = None
    if spec.train_networks:
        buffer = MultiTaskReplayBuffer(total_timesteps, model.observation_space, model.action_space, model.device)
    episodes: dict[str, list[float]] = defaultdict(list)
    logs = new_train_logs()
    runner.start(task)
    for step in range(total_timesteps):
        if step == plan.learning_starts:
            model._end_initial_sampling(spec, plan.learning_rate, runner.batched_obs(), runner.state)
        obs, action, next_obs, reward, terminated, _, info = runner.step()
        if buffer is not None:
            scaled = model.policy.scale_action(action)
            buffer.add(obs, batch_observation(next_obs), scaled, np.array([reward]), np.array([terminated]), [info])
            if plan.trains_after(step + 1):
                model.policy.set_training_mode(True)
                for _ in range(plan.gradient_steps):
                    model._adaptation_gradient_step(buffer, task_id, plan.batch_size, logs)
        if runner.done:
            for key, value in (("return", runner.episode_return), ("success", float(runner.success))):
                episodes[key].append(value)
            episodes["length"].append(runner.episode_length)
            episodes["timesteps"].append(step + 1)
            _record_episode(logger, model, spec, step + 1, episodes, logs)
            logs.clear()
            runner.next_episode()
    if plan.learning_starts >= total_timesteps:  # the run ended within the initial sampling
        model._end_initial_sampling(spec, plan.learning_rate, runner.batched_obs(), runner.state)
    return episodes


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


def _record_episode(
    logger: Logger,
    model: "MetaOffPolicyAlgorithm",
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
    for key, value in {**mean_train_logs(logs), **model._adaptation_metrics(mode)}.items():
        logger.record(f"adapt/{key}", value)
    logger.dump(timesteps)
