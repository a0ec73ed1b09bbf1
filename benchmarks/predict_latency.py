"""Predict latency with many transitions folded into the belief against one: the online belief costs O(1) per step;
and the latency of one predict call for a batch of envs against one env.

    python benchmarks/predict_latency.py [--transitions 10000] [--batch-envs 16] [--repeats 2000]

The belief is never frozen here (``online_belief_limit=None``), so every step really adds a transition.
"""

import argparse
import time

import numpy as np
import torch as th

from sb3_elue import ELUE, make_meta_vec_env

ENV_ID = "sb3_elue/ML1-reach-v3"


def fold(model: ELUE, obs: dict[str, np.ndarray], n: int) -> tuple[np.ndarray, ...]:
    """A belief state with ``n`` transitions in it (the same transition n times: cost does not depend on values)."""
    obs = {k: v.copy() for k, v in obs.items()}
    obs["new_task"][:] = 0.0
    obs["transition"][:] = 0.1
    state = None
    for _ in range(n):
        _, state = model.predict(obs, state=state)
    assert state is not None and int(state[1][0, 0]) == n
    return state


def latency_ms(model: ELUE, obs: dict[str, np.ndarray], state: tuple[np.ndarray, ...], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model.predict(obs, state=state)  # the returned state is dropped: every call sees the same count
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--batch-envs", type=int, default=16, help="envs in one predict call, against one env")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    env = make_meta_vec_env(ENV_ID, seed=0)
    # a never-frozen belief rules out the default rl_beliefs, whose history beliefs need a frozen one: the paper's
    model = ELUE("BeliefPolicy", env, seed=0, rl_beliefs="context", policy_kwargs=dict(online_belief_limit=None))
    obs = env.reset()
    obs["new_task"][:] = 0.0
    one, many = fold(model, obs, 1), fold(model, obs, args.transitions)
    rows = []
    for _ in range(3):  # interleaved, so that load on the machine hits both alike
        rows.append((latency_ms(model, obs, one, args.repeats), latency_ms(model, obs, many, args.repeats)))
    t_one, t_many = np.median(np.array(rows), axis=0)
    print(
        f"predict latency (1 env, {args.threads} thread): 1 transition {t_one:.3f} ms, "
        f"{args.transitions} transitions {t_many:.3f} ms, ratio {t_many / t_one:.3f}"
    )

    n = args.batch_envs
    batch_obs = {k: np.repeat(v, n, axis=0) for k, v in obs.items()}
    batch_state = tuple(np.repeat(x, n, axis=0) for x in one)
    rows = []
    for _ in range(3):
        rows.append((latency_ms(model, obs, one, args.repeats), latency_ms(model, batch_obs, batch_state, args.repeats)))
    t_single, t_batch = np.median(np.array(rows), axis=0)
    print(
        f"predict latency ({args.threads} thread): 1 env {t_single:.3f} ms, {n} envs in one call {t_batch:.3f} ms, "
        f"ratio {t_batch / t_single:.3f}"
    )


if __name__ == "__main__":
    main()
