"""Environment steps per second of ELUE's collection with the policy in the loop: one env against SubprocVecEnv.

    python benchmarks/collection.py [--steps 3000] [--repeats 3] [--n-envs 2]

ELUE acts with its own policy from the first step (``learning_starts=0``) and makes no gradient step
(``gradient_steps=0``), so what is timed is env stepping, the belief update and the policy's forward pass: what
``learn`` does between updates. For reference, the same two VecEnvs are also stepped with random actions and no
policy (the cost of the envs and of SubprocVecEnv's inter-process round trips alone). Runs alternate between the
settings so that load on the machine hits them alike.
"""

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from sb3_elue import ELUE, make_meta_vec_env

ENV_ID = "sb3_elue/ML1-reach-v3"


def steps_per_second(env: VecEnv, steps: int) -> float:
    model = ELUE("BeliefPolicy", env, learning_starts=0, gradient_steps=0, seed=0)
    model.learn(env.num_envs * 150)  # warm-up: one episode per env
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def env_only_steps_per_second(env: VecEnv, steps: int) -> float:
    env.reset()
    rng = np.random.default_rng(0)
    start, done = time.perf_counter(), 0
    while done < steps:
        env.step(rng.uniform(-1, 1, (env.num_envs, *env.action_space.shape)).astype(np.float32))
        done += env.num_envs
    return done / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000, help="env steps per timed run (all envs together)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--n-envs", type=int, default=2, help="SubprocVecEnv workers")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the acting process")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    rates: dict[tuple[str, int], list[float]] = {}
    for _ in range(args.repeats):
        for measure, name in ((steps_per_second, "policy in the loop"), (env_only_steps_per_second, "envs only")):
            for cls, n_envs in ((DummyVecEnv, 1), (SubprocVecEnv, args.n_envs)):
                env = make_meta_vec_env(ENV_ID, n_envs=n_envs, seed=0, vec_env_cls=cls)
                rates.setdefault((name, n_envs), []).append(measure(env, args.steps))
                env.close()
    for name in ("policy in the loop", "envs only"):
        one, many = float(np.median(rates[(name, 1)])), float(np.median(rates[(name, args.n_envs)]))
        print(
            f"{ENV_ID}, {name}, {args.threads} torch thread(s): 1 env {one:.0f} steps/s, "
            f"SubprocVecEnv x{args.n_envs} {many:.0f} steps/s, ratio {many / one:.2f}"
        )


if __name__ == "__main__":
    main()
