"""
Belief diagnostics for ELUE: is the posterior q(z | c) informative, calibrated and used by the decoders?

A broken belief and a slow one look alike in the returns; these numbers tell them apart (see docs/diagnostics.md).
For each of a few tasks with data, several contexts of k transitions are resampled from the task's buffer and
encoded. From the posteriors N(mu, sigma) it measures how far they are from the prior (``kl``), how confident they
are (``sigma``), how much mu moves between contexts of one task (``mu_within_std``) against the precision it claims
(``sigma_over_within``), and how well mu separates tasks (``between_within_ratio``). Then the decoders score fresh
transitions of each task given z from the task's own context, from another task's context, and z = 0 (the prior
mean): what the belief buys in predicting rewards and next states, and whether a wrong belief hurts.

During training, one more number needs two calls: ``belief_drift``, how far the belief of fixed contexts has moved
since a :class:`BeliefProbe` of them was taken (pi, Q and V learn a map from beliefs to actions and values; where
that map's input moves as fast as they learn, they chase it).
"""

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch as th

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.losses import kl_to_standard_normal
from sb3_elue.elue.embedding import EmbeddingModel
from sb3_elue.elue.options import ContextSource, check_context_source, sample_contexts

if TYPE_CHECKING:
    from sb3_elue.elue.elue import ELUE

BELIEF_METRICS = (
    "kl",
    "sigma",
    "mu_within_std",
    "sigma_over_within",
    "between_within_ratio",
    "reward_nll_own",
    "reward_nll_other",
    "reward_nll_prior",
    "reward_gain",
    "reward_other_gap",
    "state_nll_own",
    "state_nll_other",
    "state_nll_prior",
    "state_gain",
    "state_other_gap",
)


class BeliefProbe(NamedTuple):
    """Fixed contexts of a few tasks and the posterior means the encoder gave them, for :func:`belief_drift` later."""

    context: th.Tensor  # [tasks * contexts, k, transition_dim], task-major
    n_tasks: int
    mu: th.Tensor  # [tasks * contexts, latent_dim]


def belief_probe(model: "ELUE", n_tasks: int = 8, n_contexts: int = 4, seed: int | None = None) -> BeliefProbe:
    """``n_contexts`` buffer contexts of ``max_context`` transitions for each of up to ``n_tasks`` tasks, and their mu now."""
    embedding: EmbeddingModel | None = getattr(model, "embedding", None)
    k = int(model.max_context)
    tasks = _check_arguments(embedding, model.replay_buffer, n_tasks, n_contexts, k, 1)
    assert embedding is not None
    context, _ = _draw(model.replay_buffer, np.repeat(tasks, n_contexts), k, 1, seed, "buffer")
    return BeliefProbe(context, len(tasks), _posterior_mean(embedding, context))


def belief_drift(model: "ELUE", probe: BeliefProbe) -> float:
    """
    How far the encoder's mu of the probe's contexts has moved since the probe was taken, in units of the spread of
    mu between tasks now: mean over contexts of ||mu_now - mu_then|| over sqrt(sum over latent dimensions of the
    variance across tasks of each task's mean mu). 0: the belief's meaning is where it was; about 1 or more: a task's
    belief has moved as far as tasks lie apart, and what pi and Q learnt of it then no longer applies.
    """
    assert model.embedding is not None
    mu = _posterior_mean(model.embedding, probe.context)
    between = float(mu.reshape(probe.n_tasks, -1, mu.shape[-1]).mean(dim=1).var(dim=0).sum()) ** 0.5
    return _ratio(float((mu - probe.mu).norm(dim=-1).mean()), between)


TASK_DECODING_METRICS = ("task_decoding_error", "nearest_task_distance_ratio")


def task_decoding(mu: np.ndarray, task_vectors: np.ndarray, ridge: float = 1e-3) -> dict[str, float]:
    """
    Does mu name the task in a form a policy can read, i.e. one that carries over to a task it has not seen? The
    between/within ratio only says that tasks are told apart; a belief can separate the training tasks as labels
    do and still place neighbouring tasks far apart, which leaves pi a lookup table where it needs a function.

    - ``task_decoding_error``: each task's vector predicted from its contexts' mu by a quadratic ridge regression
      fitted on the other tasks (leave one task out), mean error norm over the error of predicting the other tasks'
      mean vector: 0 the task is a smooth function of mu, about 1 or more nothing carries over;
    - ``nearest_task_distance_ratio``: the task-vector distance from each task to the task whose mean mu is nearest,
      over the distance to its nearest task vector (mean over tasks): 1 neighbours in mu are neighbours in the task.

    :param mu: posterior means [tasks, contexts, latent_dim]
    :param task_vectors: each task's vector [tasks, task_dim] (the Oracle's, ``sb3_elue.baselines.oracle.task_vector``)
    :param ridge: L2 weight of the regression (on standardised features)
    """
    n_tasks, n_contexts, _ = mu.shape
    if n_tasks < 3:
        raise ValueError(f"task_decoding needs at least 3 tasks (one held out, two to fit), got {n_tasks}.")
    features = _quadratic_features(mu.reshape(n_tasks * n_contexts, -1))
    targets = np.repeat(task_vectors, n_contexts, axis=0)
    task_of_row = np.repeat(np.arange(n_tasks), n_contexts)
    errors, baseline = [], []
    for task in range(n_tasks):
        fit, held = task_of_row != task, task_of_row == task
        x, y = features[fit], targets[fit]
        scale = x.std(axis=0) + 1e-8
        offset = x.mean(axis=0)
        xs = (x - offset) / scale
        weights = np.linalg.solve(xs.T @ xs + ridge * len(xs) * np.eye(xs.shape[1]), xs.T @ (y - y.mean(axis=0)))
        predicted = ((features[held] - offset) / scale) @ weights + y.mean(axis=0)
        errors.append(np.linalg.norm(predicted - targets[held], axis=-1).mean())
        baseline.append(np.linalg.norm(y.mean(axis=0) - task_vectors[task]))
    mean_mu = mu.mean(axis=1)
    mu_distance = np.linalg.norm(mean_mu[:, None] - mean_mu[None], axis=-1)
    task_distance = np.linalg.norm(task_vectors[:, None] - task_vectors[None], axis=-1)
    np.fill_diagonal(mu_distance, np.inf)
    np.fill_diagonal(task_distance, np.inf)
    nearest_in_mu = task_distance[np.arange(n_tasks), mu_distance.argmin(axis=1)]
    return {
        "task_decoding_error": _ratio(float(np.mean(errors)), float(np.mean(baseline))),
        "nearest_task_distance_ratio": _ratio(float(nearest_in_mu.mean()), float(task_distance.min(axis=1).mean())),
    }


def _quadratic_features(x: np.ndarray) -> np.ndarray:
    """x, its squares and pairwise products."""
    rows, cols = np.triu_indices(x.shape[1])
    return np.concatenate([x, x[:, rows] * x[:, cols]], axis=1)


def _posterior_mean(embedding: EmbeddingModel, context: th.Tensor) -> th.Tensor:
    with th.no_grad():
        mask = th.ones(context.shape[0], context.shape[1], 1, device=context.device)
        return embedding.encoder.posterior(*embedding.encoder.context_sum(context, mask))[0]


def _spread_tasks(tasks: np.ndarray, n_tasks: int) -> np.ndarray:
    """Up to ``n_tasks`` of ``tasks`` (sorted ids), evenly spaced: the same subset on every call while no task is added."""
    if len(tasks) <= n_tasks:
        return tasks
    return tasks[np.linspace(0, len(tasks) - 1, n_tasks).round().astype(np.int64)]


def _ratio(numerator: float, denominator: float) -> float:
    """numerator / denominator, +inf for a positive numerator over 0 (and 0 / 0 = nan)."""
    if denominator > 0.0:
        return numerator / denominator
    return float("inf") if numerator > 0.0 else float("nan")


def belief_diagnostics(
    model: "ELUE",
    n_tasks: int = 8,
    n_contexts: int = 8,
    context_size: int | None = None,
    n_heldout: int = 16,
    seed: int | None = None,
    context_source: ContextSource = "buffer",
) -> dict[str, float]:
    """
    Diagnostics of ELUE's belief on the data in ``model.replay_buffer`` (no gradient, no parameter change).

    On up to ``n_tasks`` tasks with data (evenly spaced among ``replay_buffer.task_ids()``), ``n_contexts`` contexts of
    ``context_size`` transitions each are drawn from the task's buffer (``context_source="buffer"``: uniformly with
    replacement, as in training at the default; ``"trajectory"``: the first ``context_size`` transitions of a stored
    trial, in order, as the online belief sees them in the first steps of a trial; ``"window"``: consecutive stored
    transitions from anywhere in a trial, as a sliding-window online belief sees them) and encoded into N(mu, sigma); a
    fresh uniform draw of ``n_heldout`` transitions of the task per context gives the held-out transitions that the
    decoders score. Returned (plain floats):

    - ``kl``: mean KL(q(z | c) || N(0, I)) in nats, summed over latent dimensions;
    - ``sigma``: mean posterior standard deviation (over contexts and latent dimensions);
    - ``mu_within_std``: sqrt of the mean (over tasks and latent dimensions) variance of mu across one task's contexts;
    - ``sigma_over_within``: ``sigma / mu_within_std``: near 1 is calibrated, above 1 cautious, far below 1 over-confident
      (+inf when mu does not move at all);
    - ``between_within_ratio``: variance across tasks of each task's mean mu over the mean within-task variance (both
      summed over latent dimensions). About ``1 / n_contexts`` when mu carries no task information (the per-task means
      of ``n_contexts`` noisy draws still vary that much), large when mu separates tasks;
    - ``reward_nll_own`` / ``_other`` / ``_prior``: mean negative log-likelihood in nats per held-out transition under
      the reward decoder with z = mu of the task's own context, of another task's context (the task axis rolled by
      one) and z = 0; ``reward_gain = reward_nll_prior - reward_nll_own``, ``reward_other_gap = reward_nll_other -
      reward_nll_own`` (> 0: the decoder uses the belief, and the belief is task-specific);
    - ``state_nll_own`` / ``_other`` / ``_prior``, ``state_gain``, ``state_other_gap``: the same for the next-state
      decoder, per held-out transition AND per state dimension (divided by ``obs_dim``), comparable across families.

    The held-out transitions are a fresh draw from the same buffer as the contexts: with N transitions per task a
    fraction of about k / N of them also lie in the context they are scored against (so N >> k for a true held-out
    score). NLLs are means over transitions: one over-confident decoder output can dominate them.

    RNG: the draws use numpy's global RNG (``MultiTaskReplayBuffer.sample_tasks``), so by default a call advances it
    and a training run that calls this takes other samples afterwards (equally random, not the same run). Torch's RNG
    is not used (z is the posterior mean). With ``seed`` the draws come from that seed and numpy's global state is
    restored afterwards: the call is then reproducible and leaves training's random stream untouched.

    Cost: one encoder pass over ``n_tasks * n_contexts * context_size`` transitions and three passes of each decoder
    over ``n_tasks * n_contexts * n_heldout`` (on one CPU thread at the defaults: ~3 ms with PointGoal's demo networks,
    20 to 30 ms with the library's default networks on Meta-World's 39-dim states and k = 64).

    :param model: an ELUE model with an embedding (``use_embedding=True``) and data of at least 2 tasks in its replay
        buffer; only ``model.embedding``, ``model.replay_buffer`` and ``model.max_context`` are read
    :param n_tasks: largest number of tasks to evaluate (at least 2)
    :param n_contexts: resampled contexts per task (at least 2, for the within-task variance)
    :param context_size: transitions per context (default ``model.max_context``)
    :param n_heldout: held-out transitions scored by the decoders per context
    :param seed: seed of the draws (None: numpy's global RNG, advanced by the call)
    :param context_source: ``"buffer"`` (uniform draws), ``"trajectory"`` (trial prefixes) or ``"window"``; see above
    :return: the metrics above, keyed by name (see ``BELIEF_METRICS``)
    """
    embedding: EmbeddingModel | None = getattr(model, "embedding", None)
    k = int(model.max_context if context_size is None else context_size)
    tasks = _check_arguments(embedding, model.replay_buffer, n_tasks, n_contexts, k, n_heldout)
    check_context_source(context_source)
    assert embedding is not None
    rows = np.repeat(tasks, n_contexts)  # task-major: row t * n_contexts + j is context j of task t
    context, held_out = _draw(model.replay_buffer, rows, k, n_heldout, seed, context_source)
    with th.no_grad():
        mask = th.ones(context.shape[0], k, 1, device=context.device)
        mu, sigma = embedding.encoder.posterior(*embedding.encoder.context_sum(context, mask))  # [tasks * contexts, latent]
        metrics = _posterior_metrics(mu, sigma, len(tasks), n_contexts)
        metrics.update(_decoder_metrics(embedding, mu, held_out, len(tasks), n_contexts))
    return metrics


def _check_arguments(
    embedding: EmbeddingModel | None,
    buffer: MultiTaskReplayBuffer,
    n_tasks: int,
    n_contexts: int,
    context_size: int,
    n_heldout: int,
) -> np.ndarray:
    """The tasks to evaluate, or a clear error for arguments (or a model) the diagnostics cannot work with."""
    if embedding is None:
        raise ValueError(
            "belief_diagnostics needs a model with a task embedding: this one has none (use_embedding=False, the NoEmb "
            "ablation), so there is no belief to diagnose."
        )
    if context_size < 1:
        raise ValueError(f"context_size must be >= 1 (transitions per context), got {context_size}.")
    if n_heldout < 1:
        raise ValueError(f"n_heldout must be >= 1 (held-out transitions per context), got {n_heldout}.")
    if n_tasks < 2 or n_contexts < 2:
        raise ValueError(
            f"belief_diagnostics needs n_tasks >= 2 (between-task and other-task metrics) and n_contexts >= 2 "
            f"(within-task variance), got n_tasks={n_tasks}, n_contexts={n_contexts}."
        )
    available = buffer.task_ids()
    if len(available) < 2:
        raise ValueError(
            f"belief_diagnostics needs data of at least 2 tasks in the replay buffer (the between-task and other-task "
            f"metrics compare tasks), got {len(available)} (tasks with data: {available.tolist()}). Collect more "
            "episodes first (each trial of the env is one task), or load a replay buffer."
        )
    return _spread_tasks(available, n_tasks)


def _draw(
    buffer: MultiTaskReplayBuffer,
    rows: np.ndarray,
    context_size: int,
    n_heldout: int,
    seed: int | None,
    context_source: ContextSource,
) -> tuple[th.Tensor, th.Tensor]:
    """A context and held-out transitions for each row's task; with ``seed``, numpy's global state is kept."""
    saved_rng = None
    if seed is not None:
        saved_rng = np.random.get_state()
        np.random.seed(seed)
    try:
        lengths = np.full(len(rows), context_size)
        context = sample_contexts(buffer, context_source, rows, context_size, lengths).reshape(len(rows), context_size, -1)
        held_out = buffer.sample_tasks(rows, n_heldout).transitions()
    finally:
        if saved_rng is not None:
            np.random.set_state(saved_rng)
    return context, held_out


def _posterior_metrics(mu: th.Tensor, sigma: th.Tensor, n_tasks: int, n_contexts: int) -> dict[str, float]:
    """``kl``, ``sigma``, ``mu_within_std``, ``sigma_over_within``, ``between_within_ratio`` of the posteriors."""
    mu_tasks = mu.reshape(n_tasks, n_contexts, -1)
    within_var = mu_tasks.var(dim=1)  # [n_t, latent], unbiased over contexts
    between_var = mu_tasks.mean(dim=1).var(dim=0)  # [latent], unbiased over tasks
    sigma_mean = float(sigma.mean())
    mu_within_std = float(within_var.mean()) ** 0.5
    return {
        "kl": float(kl_to_standard_normal(mu, sigma).mean()),
        "sigma": sigma_mean,
        "mu_within_std": mu_within_std,
        "sigma_over_within": _ratio(sigma_mean, mu_within_std),
        "between_within_ratio": _ratio(float(between_var.sum()), float(within_var.mean(dim=0).sum())),
    }


def _decoder_metrics(
    embedding: EmbeddingModel, mu: th.Tensor, held_out: th.Tensor, n_tasks: int, n_contexts: int
) -> dict[str, float]:
    """The decoders' NLLs of the held-out transitions with z of the own context, of another task's, and z = 0."""
    n_heldout = held_out.shape[1]
    # z of the own context, of the same-index context of the next task, and the prior mean, for each held-out row
    z_other = mu.reshape(n_tasks, n_contexts, -1).roll(shifts=1, dims=0).reshape_as(mu)
    z = th.stack([mu, z_other, th.zeros_like(mu)]).unsqueeze(2).expand(-1, -1, n_heldout, -1)
    log_p_r, log_p_s = embedding.log_likelihood(held_out.unsqueeze(0).expand(3, -1, -1, -1), z)
    metrics: dict[str, float] = {}
    for name, nll in (("reward", -log_p_r.mean(dim=(1, 2))), ("state", -log_p_s.mean(dim=(1, 2)) / embedding.obs_dim)):
        own, other, prior = (float(x) for x in nll)
        metrics.update(
            {
                f"{name}_nll_own": own,
                f"{name}_nll_other": other,
                f"{name}_nll_prior": prior,
                f"{name}_gain": prior - own,
                f"{name}_other_gap": other - own,
            }
        )
    return metrics
