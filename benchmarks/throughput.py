"""Gradient updates per second of ELUE against SB3's own SAC, same batch and widths, in one process and one run.

    python benchmarks/throughput.py                      # CPU, batch 256, [256, 256]
    python benchmarks/throughput.py --device cuda --batch-sizes 256 1024
    python benchmarks/throughput.py --batch-sizes 4096 5120 --meta-batch-sizes 16 20 --steps 10 --autocast bf16

ELUE's figure includes its embedding step at the default frequency (one per ``embedding_train_freq`` RL steps).
Both learn on ML1-reach-v3 data (obs 39, action 4): SAC on the state alone, ELUE on the meta env. With
``--autocast bf16`` a third model, ELUE(autocast="bf16") with the same weights and data, is timed beside the two;
with ``--compile`` ELUE(compile_update=True) too (and under ``--autocast`` both precisions compiled), its compiling
done in the untimed warm-up.

    python benchmarks/throughput.py --compile --threads 1 --clock cpu
    python benchmarks/throughput.py --batch-sizes 5120 --meta-batch-sizes 20 --steps 10 --autocast bf16 --compile
"""

import argparse
import json
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium.wrappers import FilterObservation, FlattenObservation
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_elue import ELUE, make_meta_vec_env

# "cpu" (process CPU time) is immune to other jobs on a shared machine, but only meaningful with --threads 1.
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
ENV_ID = "sb3_elue/ML1-reach-v3"  # its factory takes the paper's 20 train tasks
NET_ARCH = [256, 256]
# the ELUE variants timed beside fp32 eager ELUE, with their labels
VARIANTS = {"elue_autocast": "ELUE bf16", "elue_compiled": "ELUE compiled", "elue_autocast_compiled": "ELUE bf16 compiled"}


def state_only_env() -> gym.Env:
    return FlattenObservation(FilterObservation(gym.make(ENV_ID, seed=0), ["observation"]))


def add_timing_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="wall time, or process CPU time")


def apply_timing_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Callable[[], float]:
    """Set the torch threads and return the chosen clock."""
    if args.threads:
        th.set_num_threads(args.threads)
    if args.clock == "cpu" and th.get_num_threads() != 1:
        parser.error("--clock cpu needs --threads 1 (CPU time adds up over threads)")
    return CLOCKS[args.clock]


def collected_models(
    batch_size: int, collect: int, device: str, meta_batch_size: int = 16, elue_kwargs: dict | None = None
) -> tuple[SAC, ELUE]:
    """SAC and ELUE with widths [256, 256], each after ``collect`` random steps of ML1-reach-v3 (no update yet)."""
    sac = SAC(
        "MlpPolicy",
        DummyVecEnv([state_only_env]),
        batch_size=batch_size,
        learning_starts=collect,
        policy_kwargs=dict(net_arch=NET_ARCH),
        device=device,
        seed=0,
    )
    sac.learn(collect)  # random actions only: learning_starts == collect
    return sac, collected_elue(batch_size, collect, device, meta_batch_size, elue_kwargs)


def collected_elue(batch_size: int, collect: int, device: str, meta_batch_size: int = 16, options: dict | None = None) -> ELUE:
    """
    ELUE with widths [256, 256] after ``collect`` random steps of ML1-reach-v3 (seed 0: the same data each time).

    :param options: further constructor arguments (e.g. ``autocast``), passed only when given, so that the script also
        times code from before an option (a "before" checkout)
    """
    elue = ELUE(
        "BeliefPolicy",
        make_meta_vec_env(ENV_ID, seed=0),
        batch_size=batch_size,
        meta_batch_size=meta_batch_size,
        learning_starts=collect,
        initial_embedding_steps=10,
        policy_kwargs=dict(net_arch=NET_ARCH),
        device=device,
        seed=0,
        **(options or {}),
    )
    elue.learn(collect)
    return elue


def updates_per_second(model, batch_size: int, steps: int, repeats: int, clock=time.perf_counter) -> float:
    model.train(gradient_steps=10, batch_size=batch_size)  # warm-up (and ELUE's initial embedding steps)
    rates = []
    for _ in range(repeats):
        start = clock()
        model.train(gradient_steps=steps, batch_size=batch_size)
        if model.device.type == "cuda":
            th.cuda.synchronize()
        rates.append(steps / (clock() - start))
    return float(np.median(rates))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, auto)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256])
    parser.add_argument(
        "--meta-batch-sizes", type=int, nargs="+", default=None, help="ELUE's tasks per batch, one per batch size (16)"
    )
    parser.add_argument("--steps", type=int, default=100, help="gradient steps per timed repetition")
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions per algorithm (median reported)")
    parser.add_argument("--collect", type=int, default=6000, help="random environment steps collected first (about 20 trials)")
    parser.add_argument("--autocast", choices=["bf16"], default=None, help="also time ELUE(autocast=...)")
    parser.add_argument("--compile", action="store_true", help="also time ELUE(compile_update=True)")
    parser.add_argument(
        "--elue-kwargs", type=json.loads, default=None, help='JSON dict of ELUE arguments, e.g. \'{"ent_coef": "auto"}\''
    )
    add_timing_arguments(parser)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    clock = apply_timing_arguments(parser, args)
    meta_batch_sizes = args.meta_batch_sizes or [16] * len(args.batch_sizes)
    if len(meta_batch_sizes) != len(args.batch_sizes):
        parser.error("--meta-batch-sizes needs one value per batch size")

    results = []
    for batch_size, meta_batch_size in zip(args.batch_sizes, meta_batch_sizes, strict=True):
        row = measure(args, clock, batch_size, meta_batch_size)
        results.append(row)
        line = (
            f"device={row['device']} batch={batch_size} meta_batch={meta_batch_size} net_arch={NET_ARCH}: "
            f"SAC {row['sac_updates_per_s']:.1f} upd/s, ELUE {row['elue_updates_per_s']:.1f} upd/s, "
            f"ratio ELUE/SAC {row['ratio']:.2f}"
        )
        for variant in VARIANTS:
            if f"{variant}_updates_per_s" in row:
                line += (
                    f"; {VARIANTS[variant]} {row[f'{variant}_updates_per_s']:.1f} upd/s, "
                    f"{row[f'{variant}_speedup']:.2f}x ELUE, ratio to SAC {row[f'{variant}_ratio']:.2f}"
                )
        print(line, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


def measure(args: argparse.Namespace, clock: Callable[[], float], batch_size: int, meta_batch_size: int) -> dict:
    """Median updates per second of SAC, ELUE and the asked-for ELUE ``VARIANTS`` at one batch size, interleaved."""
    sac, elue = collected_models(batch_size, args.collect, args.device, meta_batch_size, args.elue_kwargs)
    models = {"sac": sac, "elue": elue}
    variants: dict[str, dict] = {}
    if args.autocast:
        variants["elue_autocast"] = {"autocast": args.autocast}
    if args.compile:
        variants["elue_compiled"] = {"compile_update": True}
    if args.autocast and args.compile:
        variants["elue_autocast_compiled"] = {"autocast": args.autocast, "compile_update": True}
    for name, options in variants.items():
        # the same seed and data, so the same weights: only the precision or the compiling differs
        models[name] = collected_elue(
            batch_size, args.collect, args.device, meta_batch_size, {**(args.elue_kwargs or {}), **options}
        )
    # Interleave the models so that load on the machine hits them alike.
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.repeats):
        for name, model in models.items():
            rates[name].append(updates_per_second(model, batch_size, args.steps, 1, clock))
    row = {
        "device": str(elue.device),
        "batch_size": batch_size,
        "meta_batch_size": meta_batch_size,
        "net_arch": NET_ARCH,
        "threads": th.get_num_threads(),
        "clock": args.clock,
        "elue_kwargs": args.elue_kwargs or {},
        **{f"{name}_updates_per_s": float(np.median(values)) for name, values in rates.items()},
    }
    row["ratio"] = row["elue_updates_per_s"] / row["sac_updates_per_s"]
    row["autocast"] = args.autocast
    for variant in VARIANTS:
        if variant in models:
            row[f"{variant}_speedup"] = row[f"{variant}_updates_per_s"] / row["elue_updates_per_s"]  # over fp32 eager
            row[f"{variant}_ratio"] = row[f"{variant}_updates_per_s"] / row["sac_updates_per_s"]
    return row


if __name__ == "__main__":
    main()
