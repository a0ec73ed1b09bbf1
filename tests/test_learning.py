"""
ELUE learns, on a fixed seed, where its belief is needed on PointGoal (tasks differ in the reward): held-out
first-episode returns beat the untrained model and the same model with its belief held at the prior.
"""

import pytest
from learning_check import train_and_score

from sb3_elue.demo import ENV_ID, POINT_GOAL_ENV_KWARGS, POINT_GOAL_HYPERPARAMS

TRAIN_STEPS = 7_500  # the learning check of docs/benchmarks.md runs 10k; three quarters of it keep CI in its 10 minutes
N_TEST_TASKS = 10


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_meta_training_beats_untrained_and_prior_belief():
    (untrained, online, prior), report = train_and_score(
        ENV_ID, TRAIN_STEPS, N_TEST_TASKS, POINT_GOAL_HYPERPARAMS, POINT_GOAL_ENV_KWARGS
    )
    assert online > untrained + 3.0, report
    assert online > prior + 1.0, report
