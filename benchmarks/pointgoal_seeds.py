"""PointGoal learning check over several seeds: held-out returns per episode of a trial, online belief vs prior.

    python benchmarks/pointgoal_seeds.py --seeds 0 1 2 --steps 10000 --jobs 2

Uses ``sb3_elue.demo.POINT_GOAL_HYPERPARAMS`` and its train split ``POINT_GOAL_ENV_KWARGS``, the settings of the
README's demo and of tests/test_learning.py. Every trial starts from a seeded reset, the same for every seed's model.
"""

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch as th

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.demo import ENV_ID, POINT_GOAL_ENV_KWARGS, POINT_GOAL_HYPERPARAMS

EVAL_SEED = 2000  # the trials' resets, as the learning checks' (tests/learning_check.py)


def run(seed: int, steps: int, n_test_tasks: int) -> dict:
    th.set_num_threads(1)
    env = make_meta_vec_env(ENV_ID, seed=seed, **POINT_GOAL_ENV_KWARGS)
    model = ELUE("BeliefPolicy", env, seed=seed, **POINT_GOAL_HYPERPARAMS)
    test_env = make_meta_vec_env(ENV_ID, split="test", seed=seed + 1, **POINT_GOAL_ENV_KWARGS)
    untrained = evaluate_meta(model, test_env, n_test_tasks, seed=EVAL_SEED)
    start = time.time()
    model.learn(steps)
    seconds = time.time() - start
    online = evaluate_meta(model, test_env, n_test_tasks, seed=EVAL_SEED)
    prior = evaluate_meta(model, test_env, n_test_tasks, belief="prior", seed=EVAL_SEED)
    return dict(seed=seed, seconds=seconds, untrained=untrained.mean, online=online.mean, prior=prior.mean)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--n-test-tasks", type=int, default=24, help="held-out tasks (PointGoal's test split has 24)")
    parser.add_argument("--jobs", type=int, default=2, help="seeds run in parallel processes")
    args = parser.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(run, args.seeds, [args.steps] * len(args.seeds), [args.n_test_tasks] * len(args.seeds)))
    print("| seed | untrained ep. 1 | online ep. 1 | online ep. 2 | online ep. 3 | prior | train s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        on = r["online"]
        print(
            f"| {r['seed']} | {r['untrained'][0]:.1f} | {on[0]:.1f} | {on[1]:.1f} | {on[2]:.1f} | {r['prior'][0]:.1f} "
            f"| {r['seconds']:.0f} |"
        )
    online_first = np.array([r["online"][0] for r in rows])
    prior_first = np.array([r["prior"][0] for r in rows])
    print(
        f"\nfirst episode, mean +/- std over seeds: online {online_first.mean():.2f} +/- {online_first.std():.2f}, "
        f"prior {prior_first.mean():.2f} +/- {prior_first.std():.2f}"
    )


if __name__ == "__main__":
    main()
