"""What folding V into the twin-Q ensemble would buy: the critic's forward and backward in the two layouts.

    python benchmarks/v_in_q_ensemble.py --threads 1 --clock cpu

ELUE's critic evaluates twin Q as one batched ensemble (``BottleneckNet(ensemble_size=2)``) and V as a network of its
own. Where Q and V have the same widths, V could be a third member of the ensemble, its action inputs held at zero
(then its weights on them get no gradient and V computes what it computes now): one chain of batched matmuls in
place of two. This times one forward and backward of Q's and V's losses on a batch of ML1-sized inputs (obs 39,
action 4, belief 10), the bottleneck after layer 2 at ELUE's default width, in both layouts, interleaved.
"""

import argparse

import torch as th
from throughput import add_timing_arguments, apply_timing_arguments
from torch import nn

from sb3_elue.common.networks import BottleneckNet

OBS, ACTION, BELIEF = 39, 4, 10


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--steps", type=int, default=300, help="forward-backward passes per repetition")
    parser.add_argument("--repeats", type=int, default=5)
    add_timing_arguments(parser)
    args = parser.parse_args()
    clock = apply_timing_arguments(parser, args)
    th.manual_seed(0)
    kwargs = dict(net_arch=args.net_arch, bottleneck_layer=2, bottleneck_dim=64, activation_fn=nn.ReLU)
    twin_q = BottleneckNet(OBS + ACTION, BELIEF, 1, ensemble_size=2, **kwargs)
    v_net = BottleneckNet(OBS, BELIEF, 1, **kwargs)
    q_and_v = BottleneckNet(OBS + ACTION, BELIEF, 1, ensemble_size=3, **kwargs)
    n = args.batch_size
    obs, actions, belief = th.randn(n, OBS), th.randn(n, ACTION), th.randn(n, BELIEF)
    # V's member sees (obs, 0): the same input as the Q members' but for the actions
    members_input = th.stack([th.cat([obs, actions], -1)] * 2 + [th.cat([obs, th.zeros_like(actions)], -1)])
    members_belief = belief.expand(3, n, BELIEF)

    def separate() -> None:
        q, q_log_w = twin_q(th.cat([obs, actions], -1), belief, sample=True)
        v, v_log_w = v_net(obs, belief, sample=True)
        (q.square().mean() + q_log_w.mean() + v.square().mean() + v_log_w.mean()).backward()

    def folded() -> None:
        out, log_w = q_and_v(members_input, members_belief, sample=True)
        (out.square().mean() + log_w.mean()).backward()

    timings: dict[str, list[float]] = {"separate": [], "folded": []}
    for _ in range(args.repeats):
        for name, step in (("separate", separate), ("folded", folded)):
            for _ in range(10):
                step()
            start = clock()
            for _ in range(args.steps):
                step()
            timings[name].append(1000 * (clock() - start) / args.steps)
    medians = {name: sorted(times)[len(times) // 2] for name, times in timings.items()}
    print(f"batch {n}, net_arch {args.net_arch}, ms per forward + backward of Q's and V's losses (median of {args.repeats}):")
    for name, ms in medians.items():
        print(f"  {name:9s} {ms:7.2f}   runs: {' '.join(f'{t:.2f}' for t in timings[name])}")
    print(f"  folded / separate: {medians['folded'] / medians['separate']:.3f}")


if __name__ == "__main__":
    main()
