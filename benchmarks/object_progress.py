"""Does a saved agent move a Meta-World task's object, or only earn the reward's shaping? Distances to the target.

    python benchmarks/object_progress.py --env sb3_elue/ML1-dial-turn-v3 --models A.zip B.zip ... [--tasks 20]
        [--env-kwargs JSON] [--json OUT]

Each ELUE or PEARL model plays the first episode of a trial (online belief or posterior built in it, deterministic
actions) on each of the first ``--tasks`` held-out tasks, from the start states of ``sample_efficiency.py``'s
evaluation (task i from ``reset(seed=EVAL_SEED + i)``), so the returns are that evaluation's first-episode returns.
Per episode: the return, success, the first step that succeeded and the share of steps that did (how soon the task
was solved and how long it stayed solved), the share of steps with the gripper near the object
(``info["near_object"]``: Meta-World's rewards multiply the object's progress by the gripper's nearness, so a task
solved and left pays less than one solved and held), and Meta-World's ``info["obj_to_target"]`` (the object's
distance to its target) at the first step, its minimum over the episode and at the last step. Meta-World's shaped
rewards pay for reaching and grasping as well as for the object's progress, so a policy can earn a good share of the
return without moving the object at all; a minimum distance at the start distance says it never did.
"""

import argparse
import json
from typing import Any

import numpy as np
from meta_algorithms import EVAL_SEED, meta_test_env

from sb3_elue.adapt import load_for_adaptation
from sb3_elue.common.evaluation import TrialRunner, meta_test_trials

DISTANCE_KEY = "obj_to_target"  # Meta-World's v3 envs report it in every step's info
NEAR_KEY = "near_object"  # and whether the gripper is within 5 cm of the object
MOVED = 1e-3  # a minimum distance this far below the start distance: the object was moved toward the target


def first_episodes(model: Any, env: Any, n_tasks: int) -> list[dict[str, Any]]:
    """The first episode on each of the first ``n_tasks`` tasks of ``env``'s split, task i from EVAL_SEED + i."""
    episodes = []
    with meta_test_trials(env, n_tasks, episodes_per_task=1) as (gym_env, _, n_tasks):
        runner = TrialRunner(gym_env, model, deterministic=True)
        for task in range(n_tasks):
            runner.start(task, seed=EVAL_SEED + task)
            distances, solved, near, episode_return = [], [], [], 0.0
            while not runner.done:
                step = runner.step()
                if DISTANCE_KEY not in step.info:
                    raise ValueError(f"the env's info has no {DISTANCE_KEY!r}: object_progress takes a Meta-World env.")
                distances.append(float(step.info[DISTANCE_KEY]))
                solved.append(bool(step.info.get("is_success", False)))
                near.append(bool(step.info.get(NEAR_KEY, False)))
                episode_return += step.reward
            episodes.append(
                {
                    "return": episode_return,
                    "success": float(any(solved)),
                    "success_step": float(solved.index(True) + 1) if any(solved) else None,
                    "solved_share": float(np.mean(solved)),
                    "near_share": float(np.mean(near)),
                    "start_distance": distances[0],
                    "min_distance": min(distances),
                    "end_distance": distances[-1],
                    "moved": float(min(distances) < distances[0] - MOVED),
                }
            )
    return episodes


def summary(episodes: list[dict[str, Any]]) -> dict[str, float | None]:
    """
    The mean of every figure over the episodes ("moved": the share of tasks where the object was moved), but
    ``success_step``'s over the episodes that succeeded (None where none did).
    """
    steps = [episode["success_step"] for episode in episodes if episode["success"]]
    means: dict[str, float | None] = {
        key: float(np.mean([episode[key] for episode in episodes])) for key in episodes[0] if key != "success_step"
    }
    means["success_step"] = float(np.mean(steps)) if steps else None
    return means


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
        figures = results[path]["mean"].items()
        print(path, ", ".join(f"{key} {'n/a' if value is None else f'{value:.3f}'}" for key, value in figures), flush=True)
    if args.json is not None:
        with open(args.json, "w") as file:
            json.dump({"env": args.env, "env_kwargs": args.env_kwargs, "models": results}, file, indent=1)


if __name__ == "__main__":
    main()
