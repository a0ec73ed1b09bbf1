"""Where an ELUE update's time goes: milliseconds per update in each phase, and SB3's SAC update beside it.

    python benchmarks/update_profile.py                  # CPU, batch 256, [256, 256], ML1-reach-v3 data
    python benchmarks/update_profile.py --device cuda

Phases (nested: the RL step contains the beliefs and the network update, which contains backward + optimizer):
the embedding step (averaged over all updates, so at its default frequency), the RL step, the context beliefs of
the RL step, the network update, and its backward pass with the optimizer steps. Last, the floating-point work of
one update of each (torch's FlopCounterMode), which bounds the update-speed ratio when the matmuls dominate.
"""

import argparse
from collections import defaultdict
from collections.abc import Callable

import torch as th
from throughput import add_timing_arguments, apply_timing_arguments, collected_models
from torch.utils.flop_counter import FlopCounterMode

PHASES = {
    "_embedding_step": "embedding step",
    "_rl_step": "RL step",
    "_training_beliefs": "  context beliefs",
    "update_networks": "  network update",
    "_optimize": "    backward + optimizer",
}


def timed(fn: Callable, totals: dict[str, float], key: str, device: th.device, clock: Callable[[], float]) -> Callable:
    def wrapper(*args, **kwargs):
        if device.type == "cuda":
            th.cuda.synchronize()
        start = clock()
        result = fn(*args, **kwargs)
        if device.type == "cuda":
            th.cuda.synchronize()
        totals[key] += clock() - start
        return result

    return wrapper


def mflop_per_update(model, batch_size: int, steps: int = 50) -> float:
    """Floating-point operations of ``steps`` updates counted by torch (matmuls), per update, in millions."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.train(gradient_steps=steps, batch_size=batch_size)
    return counter.get_total_flops() / steps / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200, help="updates timed")
    parser.add_argument("--collect", type=int, default=6000)
    add_timing_arguments(parser)
    args = parser.parse_args()
    clock = apply_timing_arguments(parser, args)

    sac, elue = collected_models(args.batch_size, args.collect, args.device)
    for model in (sac, elue):
        model.train(gradient_steps=10, batch_size=args.batch_size)  # warm-up

    totals: dict[str, float] = defaultdict(float)
    for name in PHASES:
        # Instance attributes shadow the methods: the calls inside train() go through the timers.
        setattr(elue, name, timed(getattr(elue, name), totals, name, elue.device, clock))
    start = clock()
    elue.train(gradient_steps=args.steps, batch_size=args.batch_size)
    elue_total = clock() - start
    start = clock()
    sac.train(gradient_steps=args.steps, batch_size=args.batch_size)
    sac_total = clock() - start

    print(f"device={elue.device} batch={args.batch_size} threads={th.get_num_threads()} clock={args.clock}")
    print(f"ms per update, over {args.steps} updates:")
    print(f"{'ELUE update':28s} {1000 * elue_total / args.steps:7.2f}")
    for name, label in PHASES.items():
        print(f"{label:28s} {1000 * totals[name] / args.steps:7.2f}")
    print(f"{'SAC update':28s} {1000 * sac_total / args.steps:7.2f}")
    # Even steps: ELUE's embedding step runs on every other update.
    elue_mflop, sac_mflop = mflop_per_update(elue, args.batch_size), mflop_per_update(sac, args.batch_size)
    print(f"MFLOP per update (matmuls): ELUE {elue_mflop:.0f}, SAC {sac_mflop:.0f}, ratio {elue_mflop / sac_mflop:.2f}")


if __name__ == "__main__":
    main()
