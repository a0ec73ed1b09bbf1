"""Is a saved ELUE policy stuck? Its critic against Monte-Carlo returns, and how far its sampled actions spread.

    python benchmarks/policy_diagnostics.py --model M.zip --env sb3_elue/ML1-window-open-v3 [--env-kwargs JSON]
        [--tasks T] [--samples S] [--horizon H] [--json OUT]

One deterministic episode on each of the first ``--tasks`` train tasks in order (the env seeded once, the online
belief built in the episode as at meta-test). Per episode: its return and success; the critic's min_j Q_j(s, b, a)
and V(s, b) (none without a V network, ``critic_layout="v2"``), over the reward scale, against the discounted return
that followed (Monte-Carlo), averaged over the first ``--horizon`` steps (the later steps' returns are cut by the
episode's end); and, at the visited states and beliefs, the spread of the actions the collection policy samples there
(``--samples`` draws of w and of pi2's noise: its exploration), per action dimension, with the share of the
deterministic actions at a bound (beyond +/-0.99).

A critic near the Monte-Carlo return on a policy that does not solve the task says the policy is in a local optimum
its critic knows well; a critic far above it, that Q overestimates. A dimension whose sampled spread is near 0 and
whose actions sit at a bound is one the policy no longer explores: with no entropy term on pi2 (ELUE's default),
nothing pushes it back (docs/diagnostics.md, ``train/action_saturation``).
"""

import argparse
import json
from typing import Any

import numpy as np
import torch as th

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.envs.meta_env import OBSERVATION_KEY

SATURATED = 0.99


def episode_diagnostics(model: ELUE, env: Any, samples: int, horizon: int) -> dict[str, Any]:
    """One deterministic episode from the env's next reset, and what the critic and the sampled actions say of it."""
    policy = model.policy
    obs = env.reset()
    state = None
    states, beliefs, actions, rewards = [], [], [], []
    success = 0.0
    done = False
    while not done:
        obs_tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            belief, state = policy.task_input(obs_tensor, state, None, True)
            action = policy.actor(obs_tensor[OBSERVATION_KEY], belief, deterministic=True).actions
        states.append(obs_tensor[OBSERVATION_KEY][0])
        beliefs.append(belief[0])
        actions.append(action[0])
        obs, reward, dones, infos = env.step(policy.unscale_action(action.cpu().numpy()))
        rewards.append(float(reward[0]))
        success = max(success, float(infos[0].get("is_success", 0.0)))
        done = bool(dones[0])
    s, b, a = th.stack(states), th.stack(beliefs), th.stack(actions)
    with th.no_grad():
        q = policy.critic.min_q(s, b, a).squeeze(-1).cpu().numpy() / model.reward_scale
        v_net = policy.critic.v_net  # None in critic_layout "v2"
        v = None if v_net is None else v_net(s, b, sample=False)[0].squeeze(-1).cpu().numpy() / model.reward_scale
        sampled = policy.actor(s.repeat(samples, 1), b.repeat(samples, 1)).actions.view(samples, len(s), -1)
    returns = np.zeros(len(rewards))
    following = 0.0
    for t in reversed(range(len(rewards))):
        following = rewards[t] + model.gamma * following
        returns[t] = following
    h = min(horizon, len(rewards))
    return {
        "return": float(np.sum(rewards)),
        "success": success,
        "length": len(rewards),
        "q_over_scale": float(q[:h].mean()),
        "v_over_scale": None if v is None else float(v[:h].mean()),
        "monte_carlo": float(returns[:h].mean()),
        "sampled_action_std": [round(float(x), 4) for x in sampled.std(dim=0).mean(dim=0)],
        "saturated_share": [round(float(x), 3) for x in (a.abs() > SATURATED).float().mean(dim=0)],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="saved ELUE model (.zip)")
    parser.add_argument("--env", required=True, help="env id of the model's family")
    parser.add_argument("--env-kwargs", type=json.loads, default={}, help="JSON dict of env arguments (train split)")
    parser.add_argument("--tasks", type=int, default=5, help="train tasks, one episode each")
    parser.add_argument("--samples", type=int, default=64, help="sampled actions per visited state")
    parser.add_argument("--horizon", type=int, default=100, help="steps from the start over which Q and MC are averaged")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    th.manual_seed(0)

    env = make_meta_vec_env(args.env, seed=0, task_sampling="cycle", episodes_per_task=1, **args.env_kwargs)
    model = ELUE.load(args.model, env=env)
    env.seed(0)
    episodes = [episode_diagnostics(model, env, args.samples, args.horizon) for _ in range(args.tasks)]
    for k, ep in enumerate(episodes):
        v_over_scale = "none" if ep["v_over_scale"] is None else format(ep["v_over_scale"], ".1f")
        print(
            f"task {k}: return {ep['return']:.1f}, success {ep['success']:.0f}; Q/scale {ep['q_over_scale']:.1f}, "
            f"V/scale {v_over_scale}, Monte-Carlo {ep['monte_carlo']:.1f}; sampled action std per dim "
            f"{ep['sampled_action_std']}, share at a bound {ep['saturated_share']}"
        )
    if args.json is not None:
        with open(args.json, "w") as f:
            json.dump({"model": args.model, "env": args.env, "env_kwargs": args.env_kwargs, "episodes": episodes}, f, indent=1)


if __name__ == "__main__":
    main()
