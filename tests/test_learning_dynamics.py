"""
ELUE learns, on a fixed seed, where tasks differ only in the dynamics (PointRotation): held-out first-episode returns
beat the untrained model and the same model with its belief held at the prior.
"""

import pytest
from learning_check import train_and_score

from sb3_elue.hyperparams import zoo_entry

ROTATION_ID = "sb3_elue/PointRotation-v0"
ROTATION_STEPS = 6_000
ROTATION_TEST_TASKS = 24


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
