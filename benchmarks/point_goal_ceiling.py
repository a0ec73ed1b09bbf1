"""How good can a first episode on PointGoal be without the goal? A scripted agent that infers it from the rewards.

    python benchmarks/point_goal_ceiling.py [--num-train-tasks 200] [--eval-tasks 24]

No learning: on the held-out goals of the benchmarks' protocol (the test split drawn after ``--num-train-tasks``,
one episode each from a seeded reset), three scripted agents act in PointGoal's first episode:

- ``straight``: knows the goal and moves straight to it at full speed (about what SAC seeing the goal learns);
- ``inference``: does not know it. Every goal lies on the upper unit half circle and each dense reward is minus the
  distance to it, so after each step the goals whose distances from the visited points match the rewards seen are
  found by least squares on a grid of angles; the agent moves up first (no reward seen yet), up and to the right
  while two mirror-image goals still fit, then straight to the one that fits;
- ``random``: uniform random actions.

The normalised first-episode score of the issue, (R - R_random) / (R_oracle - R_random), of ``inference`` against
``straight`` says how much of the Oracle's score is within reach of an agent that has to find the goal: what is left
between ELUE's first episode and it is learning, not the task's own cost of search.
"""

import argparse

import gymnasium as gym
import numpy as np

import sb3_elue  # noqa: F401  (registers the families)
from sb3_elue.envs.meta_env import OBSERVATION_KEY, family_attribute
from sb3_elue.envs.point import MAX_STEP

ANGLES = np.linspace(0.0, np.pi, 3601)
GOALS = np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=1)  # every goal PointGoal can draw
UP, UP_RIGHT = np.array([0.0, 1.0]), np.array([1.0, 1.0])
MIRROR = 0.05  # goals that fit and lie further apart than this in x: a left/right ambiguity left to resolve


def inferred_direction(points: list[np.ndarray], distances: list[float], position: np.ndarray) -> np.ndarray:
    """Where ``inference`` heads next: up, up and right, or to the goal that fits the distances seen from the points."""
    if not points:
        return UP
    error = np.square(np.linalg.norm(np.array(points)[:, None] - GOALS[None], axis=-1) - np.array(distances)[:, None])
    fitting = GOALS[error.sum(axis=0) <= error.sum(axis=0).min() + 1e-9]
    if np.ptp(fitting[:, 0]) > MIRROR:
        return UP_RIGHT
    return (fitting[len(fitting) // 2] - position) / MAX_STEP


def first_episode(env: gym.Env, agent: str, rng: np.random.Generator, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    goal = family_attribute(env.unwrapped, "current_task_vector")()
    position = obs[OBSERVATION_KEY].astype(float)
    points: list[np.ndarray] = []
    distances: list[float] = []
    episode_return, done = 0.0, False
    while not done:
        if agent == "straight":
            action = (goal - position) / MAX_STEP
        elif agent == "inference":
            action = inferred_direction(points, distances, position)
        else:
            action = rng.uniform(-1.0, 1.0, size=2)
        obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
        position = obs[OBSERVATION_KEY].astype(float)
        points.append(position)
        distances.append(-float(reward))
        episode_return += float(reward)
        done = terminated or truncated
    return episode_return


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-train-tasks", type=int, default=200, help="train split size (the test split follows it)")
    parser.add_argument("--eval-tasks", type=int, default=24, help="held-out goals, one first episode each")
    args = parser.parse_args()
    env = gym.make(
        "sb3_elue/PointGoal-v0",
        split="test",
        num_train_tasks=args.num_train_tasks,
        num_tasks=args.eval_tasks,
        task_sampling="cycle",
        episodes_per_task=1,
    )
    rng = np.random.default_rng(0)
    agents = ("straight", "inference", "random")
    returns = {agent: [first_episode(env, agent, rng, k) for k in range(args.eval_tasks)] for agent in agents}
    means = {agent: float(np.mean(values)) for agent, values in returns.items()}
    for agent, mean in means.items():
        print(f"{agent:10s} first-episode return {mean:7.2f} +/- {np.std(returns[agent]):.2f} over {args.eval_tasks} goals")
    score = (means["inference"] - means["random"]) / (means["straight"] - means["random"])
    print(f"inference's normalised score against straight: {score:.3f}")


if __name__ == "__main__":
    main()
