"""Where an ELUE update's time goes: milliseconds per update in each phase, and SB3's SAC update beside it.

    python benchmarks/update_profile.py                  # CPU, batch 256, [256, 256], ML1-reach-v3 data
    python benchmarks/update_profile.py --device cuda
    python benchmarks/update_profile.py --ops 25         # and torch.profiler's table of ELUE's heaviest ops
    python benchmarks/update_profile.py --autocast bf16 --batch-size 5120 --meta-batch-size 20 --steps 20
    python benchmarks/update_profile.py --compile        # and the update's losses under torch.compile
    python benchmarks/update_profile.py --elue-kwargs '{"rl_beliefs": "mixed"}'   # any ELUE options

Phases (nested: the RL step contains its meta-batch with the beliefs and the network update, which contains the
losses' forward pass and the backward pass with the Adam step and the Polyak average): the embedding step (averaged
over all updates, so at its default frequency: its own backward and Adam step included), the RL step, the meta-batch
of the tasks with history beliefs (``rl_beliefs`` "history", or half of "mixed") and of those with context beliefs
(the context beliefs themselves inside it), the network update, its forward and its backward + Adam + Polyak. Then
the floating-point work of one update of each (torch's FlopCounterMode), which bounds the update-speed ratio when the
matmuls dominate. ``--compile`` sets ``ELUE(compile_update=True)`` (the RL losses and the embedding loss under
``torch.compile``, their backward compiled with them by AOTAutograd) and reports the compile time and its ms per update.
"""

import argparse
import json
import time
from collections import defaultdict
from collections.abc import Callable

import torch as th
from throughput import add_timing_arguments, apply_timing_arguments, collected_models
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

PHASES = {
    "_embedding_step": "embedding step",
    "_rl_step": "RL step",
    "_history_meta_batch": "  history beliefs' batch",
    "_context_meta_batch": "  context beliefs' batch",
    "_training_beliefs": "    context beliefs",
    "update_networks": "  network update",
    "_update_losses": "    forward (losses)",
    "_apply_update": "    backward + Adam + Polyak",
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


def op_table(model, batch_size: int, steps: int, rows: int) -> str:
    """torch.profiler's table of the ``rows`` ops with the most self CPU time over ``steps`` updates."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(gradient_steps=steps, batch_size=batch_size)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def compiled_ms_per_update(model, batch_size: int, steps: int, clock: Callable[[], float]) -> tuple[float, float]:
    """Seconds (wall clock) to compile ELUE's losses with their backward (``compile_update``), then ms per update."""
    model.compile_update = True
    start = time.perf_counter()
    model.train(gradient_steps=2, batch_size=batch_size)  # the first call compiles
    compile_s = time.perf_counter() - start
    start = clock()
    model.train(gradient_steps=steps, batch_size=batch_size)
    return compile_s, 1000 * (clock() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--meta-batch-size", type=int, default=16)
    parser.add_argument("--steps", type=int, default=200, help="updates timed")
    parser.add_argument("--collect", type=int, default=6000)
    parser.add_argument("--autocast", choices=["bf16"], default=None, help="ELUE(autocast=...) (SAC stays fp32)")
    parser.add_argument("--ops", type=int, default=0, help="also print the profiler's table of this many ops")
    parser.add_argument("--compile", action="store_true", help="also time ELUE with compile_update=True")
    parser.add_argument(
        "--elue-kwargs", type=json.loads, default=None, help='JSON dict of ELUE arguments, e.g. \'{"rl_beliefs": "mixed"}\''
    )
    add_timing_arguments(parser)
    args = parser.parse_args()
    clock = apply_timing_arguments(parser, args)

    sac, elue = collected_models(args.batch_size, args.collect, args.device, args.meta_batch_size, args.elue_kwargs)
    if args.autocast:
        elue.autocast = args.autocast
    for model in (sac, elue):
        model.train(gradient_steps=10, batch_size=args.batch_size)  # warm-up

    totals: dict[str, float] = defaultdict(float)
    # the phases this code has (an earlier checkout may lack some), each timed where it runs
    methods = {name: getattr(elue, name) for name in PHASES if hasattr(elue, name)}
    for name in methods:
        # Instance attributes shadow the methods: the calls inside train() go through the timers.
        setattr(elue, name, timed(methods[name], totals, name, elue.device, clock))
    start = clock()
    elue.train(gradient_steps=args.steps, batch_size=args.batch_size)
    elue_total = clock() - start
    for name in methods:
        delattr(elue, name)
    start = clock()
    sac.train(gradient_steps=args.steps, batch_size=args.batch_size)
    sac_total = clock() - start

    print(
        f"device={elue.device} batch={args.batch_size} meta_batch={args.meta_batch_size} autocast={args.autocast} "
        f"threads={th.get_num_threads()} clock={args.clock} elue_kwargs={args.elue_kwargs or {}}"
    )
    print(f"ms per update, over {args.steps} updates:")
    print(f"{'ELUE update':28s} {1000 * elue_total / args.steps:7.2f}")
    for name, label in PHASES.items():
        print(f"{label:28s} {1000 * totals[name] / args.steps:7.2f}" if name in methods else f"{label:28s}     n/a")
    print(f"{'SAC update':28s} {1000 * sac_total / args.steps:7.2f}")
    # Even steps: ELUE's embedding step runs on every other update.
    elue_mflop, sac_mflop = mflop_per_update(elue, args.batch_size), mflop_per_update(sac, args.batch_size)
    print(f"MFLOP per update (matmuls): ELUE {elue_mflop:.0f}, SAC {sac_mflop:.0f}, ratio {elue_mflop / sac_mflop:.2f}")
    if args.ops:
        print(f"ELUE's heaviest ops over 50 updates (self CPU time):\n{op_table(elue, args.batch_size, 50, args.ops)}")
    if args.compile:
        compile_s, compiled_ms = compiled_ms_per_update(elue, args.batch_size, args.steps, clock)
        print(f"torch.compile of the losses: compiled in {compile_s:.1f} s (wall), {compiled_ms:.2f} ms per update")


if __name__ == "__main__":
    main()
