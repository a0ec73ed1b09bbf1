"""How much noise is in the actions an agent collects with, over training: ELUE / NoEmb against SB3's SAC.

    python benchmarks/action_noise.py --algo noemb --env sb3_elue/PointRotation-v0 --steps 10000 --json OUT
    python benchmarks/action_noise.py --algo sac ...         # SB3's SAC on the state, its defaults
    python benchmarks/action_noise.py --algo noemb --override '{"policy_kwargs": {"action_log_std_min": -2.0}}' ...

The agent at ``--config defaults`` (``meta_algorithms.py``'s builders, the benchmarks' train tasks), trained for
``--steps``; every ``--every`` steps, on one fixed bank of states (512 drawn from the replay buffer at the first
record, so every record sees the same states), with the belief at the prior for ELUE: the mean of pi2's log-std
before tanh, and the spread (std over ``--samples`` draws, averaged over states and action dimensions) of the
sampled actions, for ELUE and NoEmb also with w at its mean (pi2's own noise: what the bottleneck's noise adds is
the difference). SAC's records add its temperature. One JSON line per record on stdout; ``--json`` writes the list.
"""

import argparse
import json
from typing import Any

import torch as th
from meta_algorithms import ALGOS
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

BANK_SIZE = 512


class ActionNoise(BaseCallback):
    def __init__(self, every: int, samples: int):
        super().__init__()
        self.every, self.samples = every, samples
        self.bank: th.Tensor | None = None
        self.records: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every or self.num_timesteps < self.model.learning_starts:
            return True
        if self.bank is None:
            obs = self.model.replay_buffer.sample(BANK_SIZE).observations
            self.bank = obs["observation"] if isinstance(obs, dict) else obs
        record = {"steps": self.num_timesteps, **self.measure(self.bank)}
        self.records.append(record)
        print(json.dumps(record), flush=True)
        return True

    def measure(self, states: th.Tensor) -> dict[str, float]:
        def spread(draws: list[th.Tensor]) -> float:
            return float(th.stack(draws).std(dim=0).mean())

        with th.no_grad():
            if isinstance(self.model, SAC):
                actor = self.model.actor
                _, log_std, _ = actor.get_action_dist_params(states)
                return {
                    "log_std": float(log_std.mean()),
                    "spread": spread([actor(states, deterministic=False) for _ in range(self.samples)]),
                    "alpha": float(self.model.log_ent_coef.exp()),
                }
            policy = self.model.policy
            belief = policy.empty_belief(states.shape[0])
            sampled = [policy.actor(states, belief) for _ in range(self.samples)]
            assert sampled[0].gaussian is not None
            return {
                "log_std": float(sampled[0].gaussian.chunk(2, dim=-1)[1].mean()),
                "spread": spread([out.actions for out in sampled]),
                "spread_w_at_mean": spread(
                    [policy.actor(states, belief, sample_w=False).actions for _ in range(self.samples)]
                ),
            }


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=("elue", "noemb", "sac"), default="noemb")
    parser.add_argument("--env", default="sb3_elue/PointRotation-v0")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--override", type=json.loads, default={}, help="constructor arguments (JSON) over the defaults")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    model = ALGOS[args.algo].build(args.env, args.seed, "defaults", None, **args.override)
    callback = ActionNoise(args.every, args.samples)
    model.learn(args.steps, callback=callback)
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"args": vars(args), "records": callback.records}, file, indent=1)
    return callback.records


if __name__ == "__main__":
    main()
