"""Does a saved agent move a Meta-World task's object, or only earn the reward's shaping? Distances to the target.

    python benchmarks/object_progress.py --env sb3_elue/ML1-dial-turn-v3 --models A.zip B.zip ... [--tasks 20]
        [--env-kwargs JSON] [--json OUT]

Each ELUE or PEARL model plays the first episode of a trial (online belief or posterior built in it, deterministic
actions) on each of the first ``--tasks`` held-out tasks, from the start states of ``sample_efficiency.py``'s
evaluation (task i from ``reset(seed=EVAL_SEED + i)``), so the returns are that evaluation's first-episode returns.
Per episode: the return, success, and Meta-World's ``info["obj_to_target"]`` (the object's distance to its target)
at the first step, its minimum over the episode and at the last step. Meta-World's shaped rewards pay for reaching
and grasping as well as for the object's progress, so a policy can earn a good share of the return without moving
the object at all; a minimum distance at the start distance says it never did.
"""

import argparse
import json
from typing import Any

import numpy as np
from meta_algorithms import EVAL_SEED, meta_test_env

from sb3_elue.adapt import load_for_adaptation
from sb3_elue.common.evaluation import TrialRunner, meta_test_trials

DISTANCE_KEY = "obj_to_target"  # Meta-World's v3 envs report it in every step's info
MOVED = 1e-3  # a minimum distance this far below the start distance: the object was moved toward the target


def first_episodes(model: Any, env: Any, n_tasks: int) -> list[dict[str, float]]:
    """The first episode on each of the first ``n_tasks`` tasks of ``env``'s split, task i from EVAL_SEED + i."""
    episodes = []
    with meta_test_trials(env, n_tasks, episodes_per_task=1) as (gym_env, _, n_tasks):
        runner = TrialRunner(gym_env, model, deterministic=True)
        for task in range(n_tasks):
            runner.start(task, seed=EVAL_SEED + task)
            distances, episode_return, success = [], 0.0, 0.0
            while not runner.done:
                step = runner.step()
                if DISTANCE_KEY not in step.info:
                    raise ValueError(f"the env's info has no {DISTANCE_KEY!r}: object_progress takes a Meta-World env.")
                distances.append(float(step.info[DISTANCE_KEY]))
                episode_return += step.reward
                success = max(success, float(step.info.get("is_success", False)))
            episodes.append(
                {
                    "return": episode_return,
                    "success": success,
                    "start_distance": distances[0],
                    "min_distance": min(distances),
                    "end_distance": distances[-1],
                    "moved": float(min(distances) < distances[0] - MOVED),
                }
            )
    return episodes


def summary(episodes: list[dict[str, float]]) -> dict[str, float]:
    """The mean of every figure over the episodes ("moved": the share of tasks where the object was moved)."""
    return {key: float(np.mean([episode[key] for episode in episodes])) for key in episodes[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="a Meta-World family's env id, e.g. sb3_elue/ML1-dial-turn-v3")
    parser.add_argument("--models", nargs="+", required=True, help="saved ELUE or PEARL models (.zip) of that family")
    parser.add_argument("--tasks", type=int, default=20, help="held-out tasks, one first episode each")
    parser.add_argument("--env-kwargs", type=json.loads, default={}, help="JSON dict of the family's arguments")
    parser.add_argument("--json", default=None, help="also write every episode's figures to this JSON file")
    args = parser.parse_args()

    results = {}
    for path in args.models:
        env = meta_test_env(args.env, seed=0, env_kwargs=args.env_kwargs)
        episodes = first_episodes(load_for_adaptation(path, env), env, args.tasks)
        results[path] = {"mean": summary(episodes), "episodes": episodes}
        print(path, ", ".join(f"{key} {value:.3f}" for key, value in results[path]["mean"].items()), flush=True)
    if args.json is not None:
        with open(args.json, "w") as file:
            json.dump({"env": args.env, "env_kwargs": args.env_kwargs, "models": results}, file, indent=1)


if __name__ == "__main__":
    main()
