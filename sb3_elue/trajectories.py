"""
The positions visited in meta-test trials, written to CSV (no matplotlib needed): one row per observation, the
agent's, the object's and the goal's x, y, z as the family's ``trajectory_positions`` gives them. Drawn by
``sb3_elue.plots.plot_trajectories`` (``python -m sb3_elue.plots trajectories CSV``).
"""

import csv
import os
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_elue.common.evaluation import BeliefMode, MetaEvaluation, evaluate_meta, single_env
from sb3_elue.envs.meta_env import TRAJECTORY_POSITIONS, MetaTaskEnv, family_attribute
from sb3_elue.envs.vec_env import unwrap_meta_env

PathLike = str | os.PathLike
TRAJECTORY_COLUMNS = (
    "task",
    "episode",
    "step",
    "x",
    "y",
    "z",
    "object_x",
    "object_y",
    "object_z",
    "goal_x",
    "goal_y",
    "goal_z",
)


def _first_coordinates(state: np.ndarray) -> list[float]:
    return [float(state[0]), float(state[1]) if len(state) > 1 else np.nan, *[np.nan] * (TRAJECTORY_POSITIONS - 2)]


def positions_of(meta: MetaTaskEnv) -> Callable[[np.ndarray], list[float]]:
    """
    State -> the trajectory CSV's positions (x, y, z of the agent, the object and the goal; NaN where none): the
    family's ``trajectory_positions`` (``sb3_elue.envs.meta_env.TrajectoryFamily``). A family without one is drawn
    from the state's first two coordinates, with a warning that says what to add.
    """
    positions = family_attribute(meta, "trajectory_positions")
    family = type(meta.env).__name__
    if not callable(positions):
        warnings.warn(
            f"{family} has no trajectory_positions(state): the trajectory's x and y are the state's first two "
            "coordinates. Give the family (or a wrapper of it) a trajectory_positions(state) method that returns the "
            "positions of the agent, the object and the goal (sb3_elue.envs.meta_env.TrajectoryFamily)."
        )
        return _first_coordinates

    def checked(state: np.ndarray) -> list[float]:
        row = [float(x) for x in positions(state)]
        if len(row) != TRAJECTORY_POSITIONS:
            raise ValueError(
                f"{family}.trajectory_positions(state) must give {TRAJECTORY_POSITIONS} numbers (x, y, z of the agent, "
                f"of the object and of the goal; NaN where there is none), it gave {len(row)}."
            )
        return row

    return checked


def record_trajectories(
    model: Any,
    env: Any,
    path: PathLike,
    n_tasks: int = 1,
    episodes_per_task: int = 5,
    belief: BeliefMode = "online",
    deterministic: bool = True,
) -> MetaEvaluation:
    """
    Run :func:`evaluate_meta` and write every visited position to a CSV (columns ``TRAJECTORY_COLUMNS``), as the
    family's ``trajectory_positions`` gives them (:func:`positions_of`): the point for PointGoal; the end effector
    (the paper plots the fingers' centre, a few cm away) and the object for Meta-World; the goal where the env knows
    it.

    :param model: an ELUE model
    :param env: a MetaTaskEnv of held-out tasks (or a DummyVecEnv of one)
    :param path: CSV to write
    :param n_tasks: the first ``n_tasks`` tasks of the split, one trial each
    :param episodes_per_task: episodes per trial (the paper shows the first, third and fifth)
    :param belief: "online" or "prior"
    :param deterministic: deterministic actions
    :return: the evaluation's returns and successes
    """
    positions = positions_of(unwrap_meta_env(single_env(env)))
    rows: list[list[float]] = []
    steps: dict[tuple[int, int], int] = {}

    def record(task: int, episode: int, obs: dict[str, np.ndarray]) -> None:
        step = steps.get((task, episode), 0)
        steps[(task, episode)] = step + 1
        rows.append([task, episode + 1, step, *positions(obs["observation"])])

    evaluation = evaluate_meta(model, env, n_tasks, episodes_per_task, deterministic, belief, step_callback=record)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(TRAJECTORY_COLUMNS)
        writer.writerows(rows)
    return evaluation
