"""How much of the task the first observation shows: whether a task-blind agent (NoEmb, SAC) sees what ELUE infers.

    python benchmarks/task_visibility.py --envs sb3_elue/ML1-reach-v3 sb3_elue/ML1-window-open-v3

For each env, one reset into each task of a split (or its first ``--num-tasks``); the task vector (the Oracle's input:
Meta-World's goal position, PointGoal's goal, ...) is regressed on the first state by least squares, over the state
dimensions that vary across tasks, and scored leave-one-task-out. Reported per task-vector dimension that varies: the
share of its variance across tasks that the first state leaves unexplained (0: the state shows the task, 1: it tells
nothing). Where it is 0, a task-blind agent has the task in its input from the first step, and a belief can only
repeat it: ELUE can beat such an agent there by learning faster, not by knowing more.
"""

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import sb3_elue  # noqa: F401  (registers the families)
from sb3_elue.baselines.oracle import task_vector
from sb3_elue.envs.meta_env import OBSERVATION_KEY

VARYING = 1e-6  # a dimension whose std across tasks is below this is the same in every task


def first_states_and_tasks(env_id: str, num_tasks: int | None, split: str) -> tuple[np.ndarray, np.ndarray]:
    """The first state [n, obs_dim] and task vector [n, task_dim] of each task of the split, in order."""
    kwargs = {} if num_tasks is None else {"num_tasks": num_tasks}
    env = gym.make(env_id, split=split, task_sampling="cycle", episodes_per_task=1, **kwargs)
    meta = env.unwrapped
    num_tasks = len(meta.task_ids)
    vector = task_vector(meta)  # the Oracle's: a clear error for a family without a task vector
    states, tasks = [], []
    for k in range(num_tasks):
        obs, _ = env.reset(seed=k)
        states.append(np.asarray(obs[OBSERVATION_KEY], dtype=np.float64))
        tasks.append(np.asarray(vector.fn(meta), dtype=np.float64))
    env.close()
    return np.array(states), np.array(tasks)


def unexplained_share(states: np.ndarray, tasks: np.ndarray) -> dict[int, float]:
    """Leave-one-task-out residual variance of a linear fit of each varying task dimension, over its variance."""
    x = states[:, states.std(axis=0) > VARYING]
    n = len(x)
    if x.shape[1] >= n - 1:
        raise ValueError(f"{x.shape[1]} varying state dimensions for {n} tasks: pass a larger --num-tasks.")
    design = np.hstack([x, np.ones((n, 1))])
    shares: dict[int, float] = {}
    for dim in np.flatnonzero(tasks.std(axis=0) > VARYING):
        y = tasks[:, dim]
        residuals = []
        for held in range(n):
            keep = np.arange(n) != held
            coef, *_ = np.linalg.lstsq(design[keep], y[keep], rcond=None)
            residuals.append(y[held] - design[held] @ coef)
        shares[int(dim)] = float(np.mean(np.square(residuals)) / y.var())
    return shares


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", required=True, help="env ids of task families with a task vector")
    parser.add_argument("--num-tasks", type=int, help="the first tasks of the split to reset into (default: all)")
    parser.add_argument("--split", default="train", choices=["train", "test"])
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()

    results = {}
    print(f"{'env':40s} {'varying state dims':>18s}  unexplained share of each varying task dimension")
    for env_id in args.envs:
        states, tasks = first_states_and_tasks(env_id, args.num_tasks, args.split)
        shares = unexplained_share(states, tasks)
        n_varying = int((states.std(axis=0) > VARYING).sum())
        results[env_id] = {"num_tasks": len(states), "varying_state_dims": n_varying, "unexplained": shares}
        cells = ", ".join(f"dim {dim}: {share:.3f}" for dim, share in shares.items())
        cells = cells or "none varies (the tasks differ in the state alone)"
        print(f"{env_id:40s} {n_varying:18d}  {cells}")
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
