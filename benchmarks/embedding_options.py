"""The embedding loss's options against the belief diagnostics, on fixed data: which belief does each one learn?

    python benchmarks/embedding_options.py --env sb3_elue/ML1-reach-v3 --steps 6000 --embedding-steps 500 \\
        --json runs/embedding_options_reach.json

Collects ``--steps`` random-action env steps once (ELUE's initial sampling: ``learn`` with ``learning_starts`` at the
budget, so no gradient step), then for each combination of ``embedding_reduction``, ``embedding_target`` and
``kl_weight`` trains a fresh embedding for ``--embedding-steps`` steps on those same transitions (same seed, the
policy untouched) and reports ``sb3_elue.elue.diagnostics.belief_diagnostics`` on them (fixed draw seed). The
diagnostics say whether the belief separates tasks, is calibrated and is used by the decoders; whether it helps the
policy is for ``sample_efficiency.py`` to measure.
"""

import argparse
import copy
import itertools
import json
import os
import time
from typing import Any

import torch as th

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.train_logs import new_train_logs
from sb3_elue.elue.diagnostics import belief_diagnostics
from sb3_elue.elue.embedding import EMBEDDING_REDUCTIONS, EMBEDDING_TARGETS

SHOWN = ("kl", "sigma", "sigma_over_within", "between_within_ratio", "reward_gain", "reward_other_gap", "state_gain")


def collect(env_id: str, steps: int, seed: int, env_kwargs: dict[str, Any], elue_kwargs: dict[str, Any]) -> ELUE:
    """An untrained ELUE whose replay buffer holds ``steps`` random-action transitions."""
    env = make_meta_vec_env(env_id, seed=seed, **env_kwargs)
    model = ELUE("BeliefPolicy", env, seed=seed, learning_starts=steps, **elue_kwargs)
    model.learn(steps)
    assert model._n_updates == 0 and model._n_embedding_updates == 0
    return model


def train_embedding(model: ELUE, embedding_steps: int, seed: int, **options: Any) -> ELUE:
    """A copy of ``model`` with a fresh embedding trained ``embedding_steps`` steps with ``options``."""
    trial = copy.copy(model)
    th.manual_seed(seed)
    trial.policy = copy.deepcopy(model.policy)
    trial._create_aliases()
    for module in trial.embedding.modules():  # type: ignore[union-attr]
        if hasattr(module, "reset_parameters"):
            module.reset_parameters()
    trial.embedding.optimizer = trial.policy.optimizer_class(  # type: ignore[union-attr]
        trial.embedding.parameters(),  # type: ignore[union-attr]
        lr=model.lr_schedule(1.0),
        **trial.policy.optimizer_kwargs,
    )
    for name, value in options.items():
        setattr(trial, name, value)
    logs = new_train_logs()
    for _ in range(embedding_steps):
        trial._embedding_step(logs)
    return trial


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="sb3_elue/PointRotation-v0")
    parser.add_argument("--env-kwargs", type=json.loads, default={}, help="JSON dict for the env factory")
    parser.add_argument(
        "--elue-kwargs", type=json.loads, default={}, help="JSON dict of ELUE arguments (networks, max_context)"
    )
    parser.add_argument("--steps", type=int, default=4000, help="random-action env steps collected once")
    parser.add_argument("--embedding-steps", type=int, default=500)
    parser.add_argument("--reductions", nargs="+", default=list(EMBEDDING_REDUCTIONS), choices=EMBEDDING_REDUCTIONS)
    parser.add_argument("--targets", nargs="+", default=list(EMBEDDING_TARGETS), choices=EMBEDDING_TARGETS)
    parser.add_argument("--kl-weights", nargs="+", type=float, default=[1.0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    th.set_num_threads(1)

    model = collect(args.env, args.steps, args.seed, args.env_kwargs, args.elue_kwargs)
    rows = []
    print(f"{args.env}: {args.steps} random-action steps, {args.embedding_steps} embedding steps per row")
    print(f"{'reduction':9s} {'target':8s} {'kl_w':>5s} " + " ".join(f"{name:>10s}" for name in SHOWN))
    for reduction, target, kl_weight in itertools.product(args.reductions, args.targets, args.kl_weights):
        start = time.perf_counter()
        options = dict(embedding_reduction=reduction, embedding_target=target, kl_weight=kl_weight)
        trial = train_embedding(model, args.embedding_steps, args.seed, **options)
        diagnostics = belief_diagnostics(trial, seed=args.seed)
        rows.append({**options, **diagnostics, "seconds": time.perf_counter() - start})
        print(
            f"{reduction:9s} {target:8s} {kl_weight:5.2f} " + " ".join(f"{diagnostics[name]:10.3f}" for name in SHOWN),
            flush=True,
        )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as file:
            json.dump({"args": vars(args), "rows": rows}, file, indent=1)
    return rows


if __name__ == "__main__":
    main()
