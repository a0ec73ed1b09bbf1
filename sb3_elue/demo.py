"""The README's main job: meta-train ELUE on PointGoal, save, load, and meta-test on held-out tasks.

python -m sb3_elue.demo [--timesteps N] [--seed S] [--out DIR]

Also the PointGoal settings of every algorithm, which the tests and the benchmarks use, read from the zoo YAMLs.
"""

import argparse
import os
import time
from typing import Any

import torch as th

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.baselines.oracle import oracle_hyperparams
from sb3_elue.common.evaluation import MetaEvaluation, evaluate_meta
from sb3_elue.hyperparams import zoo_entry
from sb3_elue.plots import plot_meta_test_episodes

ENV_ID = "sb3_elue/PointGoal-v0"


# The PointGoal settings of the demo, the tests and the benchmarks, read from their one home, the zoo YAMLs' PointGoal
# entries: small networks and a short horizon (PEARL uses gamma 0.9 on its point robot), learnt in minutes on 2 CPU
# cores. The Oracle (SB3's SAC) takes ELUE's RL settings.
def zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The constructor arguments of ``env_id``'s entry in the zoo's ``<algo>.yml``; an error when there is none."""
    hyperparams, _ = zoo_entry(algo, env_id)
    if not hyperparams:
        raise FileNotFoundError(f"No {algo}.yml zoo config with an entry for {env_id} (sb3_elue.hyperparams.ZOO_CONFIGS).")
    return hyperparams


POINT_GOAL_HYPERPARAMS = zoo_hyperparams("elue", ENV_ID)
# The entry's train split (200 goals): the held-out goals are drawn after the train goals, so the test env takes it too.
POINT_GOAL_ENV_KWARGS = zoo_entry("elue", ENV_ID)[1]
PEARL_POINT_GOAL_HYPERPARAMS = zoo_hyperparams("pearl", ENV_ID)
ORACLE_POINT_GOAL_HYPERPARAMS = oracle_hyperparams(POINT_GOAL_HYPERPARAMS)
# Other families: the Oracle takes the RL settings of elue.yml's default (ML1) entry.
ORACLE_DEFAULT_HYPERPARAMS = oracle_hyperparams(zoo_hyperparams("elue", "default"))


def print_evaluation(title: str, evaluation: MetaEvaluation) -> None:
    print(f"{title}:")
    for episode, (mean, std, success) in enumerate(zip(evaluation.mean, evaluation.std, evaluation.success_rate, strict=True)):
        print(f"  episode {episode + 1}: return {mean:8.2f} +/- {std:5.2f}   success {success:4.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=10_000, help="meta-training environment steps")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--n-test-tasks", type=int, default=10, help="held-out tasks to meta-test on")
    parser.add_argument("--out", default="runs/demo", help="folder for the saved model and the meta-test curve")
    args = parser.parse_args()
    th.set_num_threads(1)  # these networks are too small for two threads to pay off

    env = make_meta_vec_env(ENV_ID, n_envs=1, seed=args.seed, **POINT_GOAL_ENV_KWARGS)
    model = ELUE("BeliefPolicy", env, seed=args.seed, verbose=0, **POINT_GOAL_HYPERPARAMS)
    print(f"Meta-training ELUE on {ENV_ID} for {args.timesteps} steps")
    start = time.time()
    model.learn(args.timesteps, progress_bar=True)
    print(f"done in {time.time() - start:.0f} s")

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "elue_point_goal")
    model.save(path)
    test_env = make_meta_vec_env(ENV_ID, split="test", n_envs=1, seed=args.seed + 1, **POINT_GOAL_ENV_KWARGS)
    loaded = ELUE.load(path, env=test_env)
    print(f"Saved and reloaded {path}.zip; meta-test on {args.n_test_tasks} held-out tasks, 3 episodes each")
    online = evaluate_meta(loaded, test_env, args.n_test_tasks, 3, belief="online")
    prior = evaluate_meta(loaded, test_env, args.n_test_tasks, 3, belief="prior")
    print_evaluation("belief updated online (ELUE)", online)
    print_evaluation("belief held at the prior (NoBelUpdate)", prior)
    curve = os.path.join(args.out, "meta_test.png")
    plot_meta_test_episodes({"ELUE (online belief)": online, "NoBelUpdate (prior)": prior}, curve)
    print(f"meta-test curve: {curve}")


if __name__ == "__main__":
    main()
