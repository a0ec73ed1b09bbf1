"""Time per environment step of ``learn()``, ELUE against SB3's SAC on ML1 reach-v3, split into env, acting, updating.

    python benchmarks/wallclock.py --threads 1 --clock cpu                # the YAML's learning_starts, then 3000 steps
    python benchmarks/wallclock.py --after 1000 --learning-starts 2000    # a quick look

ELUE runs the shipped zoo entry (``sb3_elue.hyperparams.zoo_entry("elue", "sb3_elue/ML1-reach-v3")``, its env
kwargs included); SAC runs on the same env's state alone (as benchmarks/throughput.py builds it) with the entry's
update ratio (``train_freq``, ``gradient_steps``), batch size, learning_starts, widths, learning rate, gamma and tau.
Each ``learn()`` is timed in two parts: the warm-up (random actions until ``learning_starts``) and ``--after``
environment steps with updates, the latter without the first ``train()`` call (ELUE's ``initial_embedding_steps``,
reported on its own). Per environment step: env stepping (``VecEnv.step``), acting (``_sample_action``: ``predict``,
which for ELUE includes folding the transition into the belief), updating (``train``) and the rest of ``learn``'s
loop (buffer writes, callbacks, logging).
"""

import argparse
import json
import platform
import warnings
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import torch as th
from gymnasium.wrappers import FilterObservation, FlattenObservation
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv
from throughput import add_timing_arguments, apply_timing_arguments

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.hyperparams import zoo_entry

ENV_ID = "sb3_elue/ML1-reach-v3"
PARTS = ("env", "acting", "updating")
# The SAC arguments taken from ELUE's entry, so that both learn at the same update ratio and batch
SHARED = ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq", "gradient_steps")


def models(learning_starts: int | None, device: str) -> dict[str, BaseAlgorithm]:
    """ELUE at its zoo entry and SAC with the entry's shared arguments, seed 0."""
    hyperparams, env_kwargs = zoo_entry("elue", ENV_ID)
    if learning_starts is not None:
        hyperparams["learning_starts"] = learning_starts
    net_arch = hyperparams.get("policy_kwargs", {}).get("net_arch", [256, 256, 256])
    elue = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0, **env_kwargs), device=device, seed=0, **hyperparams)

    def state_only_env() -> gym.Env:
        return FlattenObservation(FilterObservation(gym.make(ENV_ID, seed=0, **env_kwargs), ["observation"]))

    shared = {key: hyperparams[key] for key in SHARED if key in hyperparams}
    sac = SAC(
        "MlpPolicy", DummyVecEnv([state_only_env]), policy_kwargs=dict(net_arch=net_arch), device=device, seed=0, **shared
    )
    return {"SAC": sac, "ELUE": elue}


def time_parts(model: BaseAlgorithm, totals: dict[str, float], clock: Callable[[], float]) -> None:
    """Accumulate the time of env stepping, acting and updating into ``totals`` (instance attributes shadow them)."""
    env = model.get_env()
    assert env is not None

    def timer(fn: Callable, part: str) -> Callable:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            result = fn(*args, **kwargs)
            totals[part] += clock() - start
            return result

        return wrapper

    env.step = timer(env.step, "env")  # type: ignore[method-assign]
    model._sample_action = timer(model._sample_action, "acting")  # type: ignore[attr-defined]
    model.train = timer(model.train, "updating")  # type: ignore[method-assign]


def run(model: BaseAlgorithm, after: int, clock: Callable[[], float]) -> dict[str, dict[str, float]]:
    """learn() to learning_starts, the first train() call, then ``after`` steps; ms per env step of each part."""
    totals: dict[str, float] = defaultdict(float)
    time_parts(model, totals, clock)
    phases: dict[str, dict[str, float]] = {}
    learning_starts = model.learning_starts  # type: ignore[attr-defined]
    # SB3 trains once num_timesteps > learning_starts: the step after the warm-up makes the first train() call
    for phase, steps in (("warm-up", learning_starts), ("first train() call", 1), ("learning", after)):
        totals.clear()
        start = clock()
        model.learn(steps, reset_num_timesteps=phase == "warm-up")
        total = clock() - start
        parts = {part: 1000 * totals[part] / steps for part in PARTS}
        parts["rest of learn()"] = 1000 * total / steps - sum(parts.values())
        phases[phase] = {**parts, "total": 1000 * total / steps, "steps": steps}
    return phases


def cpu_name() -> str:
    """The CPU's model name (Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--after", type=int, default=3000, help="environment steps timed after learning_starts")
    parser.add_argument("--learning-starts", type=int, default=None, help="override the entry's learning_starts")
    parser.add_argument("--device", default="cpu")
    add_timing_arguments(parser)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    clock = apply_timing_arguments(parser, args)
    warnings.filterwarnings("ignore", message="learn\\(\\) ends at")  # the warm-up's learn() takes no gradient step

    results = {name: run(model, args.after, clock) for name, model in models(args.learning_starts, args.device).items()}
    print(f"{cpu_name()}, torch {th.__version__}, torch threads {th.get_num_threads()}, clock {args.clock}")
    print(f"{'ms per env step':30s}" + "".join(f"{name:>12s}" for name in results))
    for phase in results["ELUE"]:
        print(f"{phase} ({int(results['ELUE'][phase]['steps'])} steps)")
        for part in (*PARTS, "rest of learn()", "total"):
            print(f"  {part:28s}" + "".join(f"{results[name][phase][part]:12.2f}" for name in results))
    learning = {name: result["learning"]["total"] for name, result in results.items()}
    print(f"learning, ELUE / SAC time per env step: {learning['ELUE'] / learning['SAC']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
