"""Belief diagnostics of a saved ELUE model: is its belief broken (over-confident, uninformative, unused) or slow?

    python benchmarks/belief_diagnostics.py --model M.zip --env sb3_elue/PointGoal-v0 [--env-kwargs JSON]
        [--steps N] [--seed S] [--tasks T] [--contexts C] [--context-size K] [--context-source buffer|trajectory|window]
        [--replay-buffer PATH] [--refit-steps N [--refit-kwargs JSON]] [--returns T] [--task-decoding] [--json OUT]

The model is loaded with an env of its family (train split). Its replay buffer is not in the .zip: it is either
loaded (``--replay-buffer``, a file written by ``model.save_replay_buffer``) or filled by running the model's own
(stochastic) policy for ``--steps`` env steps, belief carried as in training. The collection is ``learn`` with
``learning_starts=0`` and ``gradient_steps=0``: SB3 then never calls ``train``, and the parameters are checked to be
unchanged afterwards. Then ``sb3_elue.elue.diagnostics.belief_diagnostics`` runs, and the metrics are printed with
a healthy range each (see docs/diagnostics.md) and optionally written as JSON.

``--refit-steps N`` asks what other embedding options would make of the belief on the same data, without the
hours of an RL run: after the diagnostics of the model as saved, N embedding steps alone (no RL step) run on the
buffer with ``--refit-kwargs`` in place of the model's own options (e.g. ``'{"context_source": "trajectory",
"embedding_target": "held_out"}'``), and the diagnostics run again. Only the copy in memory changes, never the file.

``--returns T`` asks whether the policy turns the belief into return: one seeded, deterministic episode on each of T
train tasks with data, with four beliefs: the online one (built in the episode, as at meta-test), the prior, the
belief of a uniform buffer context of ``max_context`` transitions of the task (the one the diagnostics score), and
that of another task's context, all with the model as saved (before any refit). Own context far above the other
task's: the policy uses the belief; online far below own context: the in-trial belief is the weak link.

``--task-decoding`` asks whether the belief names the task as a function pi can carry to unseen tasks, or only as a
label of each training task (``sb3_elue.elue.diagnostics.task_decoding``): on every task with data, ``--contexts``
buffer contexts are encoded and each task's vector (the Oracle's) is predicted from mu by a regression fitted on the
other tasks. Families without a task vector cannot be asked.
"""

import argparse
import json
import math
import time
from typing import Any

import numpy as np
import torch as th

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.baselines.oracle import task_vector
from sb3_elue.common.evaluation import TrialRunner, meta_test_trials, prior_observation
from sb3_elue.common.train_logs import new_train_logs
from sb3_elue.elue.adaptation import fixed_belief_policy
from sb3_elue.elue.diagnostics import BELIEF_METRICS, TASK_DECODING_METRICS, belief_diagnostics, task_decoding
from sb3_elue.elue.options import CONTEXT_SOURCES, check_context_arguments, check_embedding_arguments
from sb3_elue.envs.vec_env import unwrap_meta_env

DEFAULT_STEPS = 2000

# One line per metric: what a healthy belief gives (reasoned in docs/diagnostics.md).
HEALTHY: dict[str, str] = {
    "kl": "about 1 to log(train tasks) + 2 nats; ~0: belief unused (collapse); >> log(tasks): encodes context noise",
    "sigma": "in (0, 1]; judge it against mu_within_std, not alone; ~1 with low between_within_ratio: collapse",
    "mu_within_std": "small next to the spread of mu across tasks (see between_within_ratio)",
    "sigma_over_within": ">= ~0.5 (1: calibrated, > 1: cautious); << 1 (e.g. 0.06): over-confident",
    "between_within_ratio": ">= ~4 separates tasks from one context; ~1/contexts (floor): mu carries no task",
    "reward_nll_own": "nats per transition; lower is better; floor -5.08 (decoder std at exp(-6))",
    "reward_nll_other": ">= reward_nll_own",
    "reward_nll_prior": ">= reward_nll_own",
    "reward_gain": "> 0; large values can also mean z = 0 is off-distribution for the decoder",
    "reward_other_gap": "> 0 (>~0.1) where rewards depend on the task; ~0: reward decoder ignores the belief",
    "state_nll_own": "nats per transition and state dim; floor -5.08",
    "state_nll_other": ">= state_nll_own",
    "state_nll_prior": ">= state_nll_own",
    "state_gain": "> 0 only means something with other_gap > 0 too; ~0 where dynamics do not depend on the task",
    "state_other_gap": "> 0 where dynamics depend on the task; ~0 expected otherwise (e.g. PointGoal)",
}


# ELUE's embedding options that a refit may set: the attributes its embedding step reads
REFIT_OPTIONS = ("context_source", "context_sizes", "embedding_target", "embedding_reduction", "kl_weight")


def refit_embedding(model: ELUE, steps: int, options: dict[str, Any]) -> None:
    """``steps`` embedding steps alone on the model's replay buffer, with ``options`` set on the model first."""
    unknown = sorted(set(options) - set(REFIT_OPTIONS))
    if unknown:
        raise ValueError(f"--refit-kwargs accepts only {REFIT_OPTIONS}, got {unknown}.")
    chosen = {name: options.get(name, getattr(model, name)) for name in REFIT_OPTIONS}
    check_context_arguments(chosen["context_sizes"], chosen["context_source"])
    check_embedding_arguments(
        model.max_context, chosen["embedding_reduction"], chosen["embedding_target"], model.embedding_train_freq
    )
    for name, value in chosen.items():
        setattr(model, name, value)
    logs = new_train_logs()
    for _ in range(steps):
        model._embedding_step(logs)


RETURN_BELIEFS = ("online", "prior", "own_context", "other_task_context")


def context_beliefs(model: ELUE, task_ids: list[int]) -> th.Tensor:
    """The belief of one uniform buffer context of ``max_context`` transitions per task [tasks, belief_dim]."""
    assert model.embedding is not None
    encoder, k = model.embedding.encoder, model.max_context
    context = model.replay_buffer.sample_tasks(np.asarray(task_ids), k).transitions()
    with th.no_grad():
        feature_sum, count = encoder.context_sum(context, th.ones(len(task_ids), k, 1, device=context.device))
        return encoder.belief(feature_sum, count)


def policy_returns(model: ELUE, env: Any, n_tasks: int, seed: int) -> dict[str, list[float]]:
    """One episode per belief of ``RETURN_BELIEFS`` on each of the first ``n_tasks`` train tasks with data."""
    online = model.policy
    with meta_test_trials(env, None, 1) as (gym_env, meta, n_split):
        stored = set(model.replay_buffer.task_ids().tolist())
        tasks = [t for t in range(n_split) if meta.task_ids[t] in stored][:n_tasks]
        if len(tasks) < 2:
            raise ValueError(f"--returns needs at least 2 train tasks with data in the buffer, got {len(tasks)}.")
        beliefs = context_beliefs(model, [meta.task_ids[t] for t in tasks])
        returns: dict[str, list[float]] = {name: [] for name in RETURN_BELIEFS}
        try:
            for i, task in enumerate(tasks):
                fixed_beliefs = {"own_context": beliefs[i], "other_task_context": beliefs[(i + 1) % len(tasks)]}
                for name in RETURN_BELIEFS:
                    fixed = fixed_beliefs.get(name)
                    model.policy = online  # the copy is made of the meta-trained policy
                    if fixed is not None:
                        model.policy = fixed_belief_policy(model, fixed)
                    observe = prior_observation if name == "prior" else None
                    runner = TrialRunner(gym_env, model, True, observe)
                    runner.start(task, seed=seed + task)
                    while not runner.done:
                        runner.step()
                    returns[name].append(runner.episode_return)
        finally:
            model.policy = online
    return returns


def task_vectors(env: Any, task_ids: np.ndarray) -> np.ndarray:
    """The Oracle's vector of each task id [tasks, task_dim], read by starting a trial of each on ``env``."""
    meta = unwrap_meta_env(env.envs[0])
    vector = task_vector(meta)
    position = {task_id: i for i, task_id in enumerate(meta.task_ids)}
    vectors = []
    for task_id in task_ids:
        meta.reset(options={"task": position[int(task_id)]})
        vectors.append(np.asarray(vector.fn(meta), dtype=np.float64).reshape(-1))
    return np.stack(vectors)


def task_decoding_metrics(model: ELUE, env: Any, n_contexts: int, seed: int) -> dict[str, float]:
    """:func:`task_decoding` on every task with data: ``n_contexts`` buffer contexts of ``max_context`` each."""
    assert model.embedding is not None
    stored = model.replay_buffer.task_ids()
    vectors = task_vectors(env, stored)
    latent_dim = model.embedding.encoder.latent_dim
    saved_rng = np.random.get_state()
    np.random.seed(seed)
    try:  # mu is the first half of a belief
        mu = th.stack([context_beliefs(model, stored.tolist())[:, :latent_dim] for _ in range(n_contexts)], dim=1)
    finally:
        np.random.set_state(saved_rng)
    return task_decoding(mu.cpu().numpy().astype(np.float64), vectors)


def parameter_snapshot(model: ELUE) -> dict[str, th.Tensor]:
    return {name: tensor.detach().clone() for name, tensor in model.policy.state_dict().items()}


def collect(model: ELUE, steps: int) -> None:
    """``steps`` env steps with the model's own policy into its replay buffer, without any gradient step."""
    saved = model.learning_starts, model.gradient_steps
    before = parameter_snapshot(model)
    model.learning_starts, model.gradient_steps = 0, 0  # act with the policy; SB3 skips train() at gradient_steps 0
    try:
        model.learn(steps, reset_num_timesteps=True)
    finally:
        model.learning_starts, model.gradient_steps = saved
    after = model.policy.state_dict()
    changed = [name for name, tensor in before.items() if not th.equal(tensor, after[name])]
    if changed:
        raise RuntimeError(f"collection changed parameters {changed[:5]}: the diagnostics would not be of the saved model.")


def json_metrics(metrics: dict[str, float]) -> dict[str, float | str]:
    return {name: (value if np.isfinite(value) else str(value)) for name, value in metrics.items()}


def format_table(metrics: dict[str, float]) -> str:
    lines = [f"{'metric':<22} {'value':>10}   healthy"]
    for name in BELIEF_METRICS:
        lines.append(f"{name:<22} {metrics[name]:>10.4f}   {HEALTHY[name]}")
    return "\n".join(lines)


def print_results(
    args: argparse.Namespace,
    metrics: dict[str, float],
    refitted: dict[str, float] | None,
    decoding: dict[str, float] | None,
    returns: dict[str, list[float]] | None,
    n_tasks: int,
) -> None:
    """The metrics' table, then whichever of the refit, the task decoding and the returns were asked for."""
    print(format_table(metrics))
    if refitted is not None:
        options = args.refit_kwargs or "the model's own options"
        print(f"\nafter {args.refit_steps} embedding steps alone with {options}:")
        print(format_table(refitted))
    if decoding is not None:
        print(f"\nthe task vector from mu, {n_tasks} tasks, each held out in turn (0: a smooth function of mu):")
        for name in TASK_DECODING_METRICS:
            print(f"{name:<28} {decoding[name]:>8.3f}")
    if returns is not None:
        print(f"\nepisode return on {len(returns['online'])} train tasks, mean over tasks, by the belief the policy acts on:")
        for name, values in returns.items():
            print(f"{name:<22} {np.mean(values):>10.2f}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="saved ELUE model (.zip)")
    parser.add_argument("--env", required=True, help="env id of the model's family, e.g. sb3_elue/PointGoal-v0")
    parser.add_argument("--env-kwargs", type=json.loads, default={}, help="JSON dict of env arguments")
    parser.add_argument(
        "--steps", type=int, default=None, help=f"env steps to collect (default {DEFAULT_STEPS}; 0 with --replay-buffer)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the env, the collection and the draws")
    parser.add_argument("--tasks", type=int, default=8, help="tasks evaluated (at most)")
    parser.add_argument("--contexts", type=int, default=8, help="resampled contexts per task")
    parser.add_argument("--context-size", type=int, default=None, help="transitions per context (default max_context)")
    parser.add_argument(
        "--context-source",
        choices=CONTEXT_SOURCES,
        default="buffer",
        help="contexts drawn uniformly from the task's buffer, the first k transitions of a stored trial (in-trial), "
        "or k consecutive ones from anywhere in a trial (a sliding window's)",
    )
    parser.add_argument("--heldout", type=int, default=16, help="held-out transitions scored per context")
    parser.add_argument("--replay-buffer", default=None, help="replay buffer file (model.save_replay_buffer)")
    parser.add_argument("--refit-steps", type=int, default=0, help="embedding steps alone, then diagnose again")
    parser.add_argument(
        "--refit-kwargs", type=json.loads, default={}, help=f"JSON dict of embedding options for the refit {REFIT_OPTIONS}"
    )
    parser.add_argument(
        "--returns", type=int, default=0, help="score the policy on this many train tasks with four beliefs (see above)"
    )
    parser.add_argument(
        "--task-decoding", action="store_true", help="how well the task vector is predicted from mu on unseen tasks"
    )
    parser.add_argument("--device", default="cpu", help="torch device")
    parser.add_argument("--json", default=None, help="also write the metrics and the settings to this JSON file")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    env = make_meta_vec_env(args.env, seed=args.seed, **args.env_kwargs)
    model = ELUE.load(args.model, env=env, device=args.device)
    model.set_random_seed(args.seed)
    if args.replay_buffer is not None:
        model.load_replay_buffer(args.replay_buffer)
    steps = args.steps if args.steps is not None else (0 if args.replay_buffer is not None else DEFAULT_STEPS)
    if steps > 0:
        collect(model, steps)
    tasks = model.replay_buffer.task_ids()
    context_size = model.max_context if args.context_size is None else args.context_size

    def diagnose() -> dict[str, float]:
        return belief_diagnostics(
            model, args.tasks, args.contexts, context_size, args.heldout, args.seed, context_source=args.context_source
        )

    start = time.perf_counter()
    metrics = diagnose()
    elapsed_ms = 1000 * (time.perf_counter() - start)
    # returns before any refit: the policy was trained on the saved encoder's beliefs
    returns = policy_returns(model, env, args.returns, args.seed) if args.returns > 0 else None
    decoding = task_decoding_metrics(model, env, args.contexts, args.seed) if args.task_decoding else None
    refitted = None
    if args.refit_steps > 0:
        refit_embedding(model, args.refit_steps, args.refit_kwargs)
        refitted = diagnose()
    n_evaluated = min(len(tasks), args.tasks)
    source = "loaded" if args.replay_buffer is not None else "collected"
    if args.replay_buffer is not None and steps > 0:
        source += f" + {steps} steps collected"
    print(
        f"{args.model} on {args.env}: {model.replay_buffer.size()} transitions of {len(tasks)} tasks ({source}); "
        f"{n_evaluated} tasks x {args.contexts} contexts of {context_size} transitions ({args.context_source}), "
        f"{elapsed_ms:.1f} ms"
    )
    if n_evaluated < args.tasks:
        print(f"note: only {n_evaluated} tasks hold data (asked for {args.tasks}); collect more steps for more tasks")
    print(
        f"without task information between_within_ratio is ~1/contexts = {1 / args.contexts:.3f}; "
        f"log(tasks with data) = {math.log(len(tasks)):.2f} nats"
    )
    print_results(args, metrics, refitted, decoding, returns, len(tasks))

    if args.json is not None:
        report: dict[str, Any] = {
            "model": args.model,
            "env": args.env,
            "env_kwargs": args.env_kwargs,
            "seed": args.seed,
            "steps_collected": steps,
            "replay_buffer": args.replay_buffer,
            "tasks_with_data": len(tasks),
            "tasks_evaluated": int(n_evaluated),
            "contexts": args.contexts,
            "context_size": int(context_size),
            "context_source": args.context_source,
            "heldout": args.heldout,
            "transitions": int(model.replay_buffer.size()),
            "elapsed_ms": elapsed_ms,
            "metrics": json_metrics(metrics),
        }
        if refitted is not None:
            report.update(refit_steps=args.refit_steps, refit_kwargs=args.refit_kwargs, refitted=json_metrics(refitted))
        if returns is not None:
            report["returns"] = returns
        if decoding is not None:
            report["task_decoding"] = json_metrics(decoding)
        with open(args.json, "w") as file:
            json.dump(report, file, indent=1)
        print(f"wrote {args.json}")
    return metrics


if __name__ == "__main__":
    main()
