"""
ELUE learns, on a fixed seed, where its belief is needed: on PointGoal (tasks differ in the reward) and on
PointRotation (tasks differ only in the dynamics), held-out first-episode returns beat the untrained model and the
same model with its belief held at the prior (the paper's NoBelUpdate). Every trial starts from a seeded reset.
"""

import pytest

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.demo import ENV_ID, POINT_GOAL_ENV_KWARGS, POINT_GOAL_HYPERPARAMS
from sb3_elue.hyperparams import zoo_entry

TRAIN_STEPS = 7_500  # the learning check of docs/benchmarks.md runs 10k; three quarters of it keep CI in its 10 minutes
N_TEST_TASKS = 10
ROTATION_ID = "sb3_elue/PointRotation-v0"
ROTATION_STEPS = 6_000
ROTATION_TEST_TASKS = 24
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


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_meta_training_beats_untrained_and_prior_belief():
    (untrained, online, prior), report = train_and_score(
        ENV_ID, TRAIN_STEPS, N_TEST_TASKS, POINT_GOAL_HYPERPARAMS, POINT_GOAL_ENV_KWARGS
    )
    assert online > untrained + 3.0, report
    assert online > prior + 1.0, report


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_belief_learns_the_dynamics_on_point_rotation():
    """The task shows only in (s, a, s'): the belief must come from the next-state half of the embedding."""
    hyperparams, env_kwargs = zoo_entry("elue", ROTATION_ID)
    (untrained, online, prior), report = train_and_score(
        ROTATION_ID, ROTATION_STEPS, ROTATION_TEST_TASKS, hyperparams, env_kwargs
    )
    assert online > untrained + 6.0, report
    assert online > prior + 6.0, report
