"""
The learning checks' protocol: a seed-0 ELUE scored on held-out tasks' first episodes before and after training, with
its belief online and held at the prior (the paper's NoBelUpdate). Every trial starts from a seeded reset. Each check
has its own file so that the suite's workers (pytest-xdist, ``--dist loadfile``) run them side by side.
"""

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta

EVAL_SEED = 2000


def first_episode_returns(model: ELUE, env_id: str, n_tasks: int, env_kwargs: dict) -> tuple[float, float]:
    """Mean first-episode return on ``n_tasks`` held-out tasks: with the online belief, and with it at the prior."""
    test_env = make_meta_vec_env(env_id, split="test", seed=1, **env_kwargs)
    online = evaluate_meta(model, test_env, n_tasks, episodes_per_task=1, seed=EVAL_SEED)
    prior = evaluate_meta(model, test_env, n_tasks, episodes_per_task=1, belief="prior", seed=EVAL_SEED)
    return float(online.mean[0]), float(prior.mean[0])


def train_and_score(
    env_id: str, steps: int, n_tasks: int, hyperparams: dict, env_kwargs: dict
) -> tuple[tuple[float, float, float], str]:
    """First-episode returns of a seed-0 ELUE untrained, then trained ``steps`` steps (online and prior belief)."""
    model = ELUE("BeliefPolicy", make_meta_vec_env(env_id, seed=0, **env_kwargs), seed=0, **hyperparams)
    untrained, _ = first_episode_returns(model, env_id, n_tasks, env_kwargs)
    model.learn(steps)
    online, prior = first_episode_returns(model, env_id, n_tasks, env_kwargs)
    return (
        untrained,
        online,
        prior,
    ), f"first-episode return: untrained {untrained:.2f}, online {online:.2f}, prior {prior:.2f}"
