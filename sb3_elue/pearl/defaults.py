"""
PEARL's settings for PointGoal: ELUE's PointGoal settings (small networks, PEARL's gamma 0.9 for its point robot), a
context of one episode and a reward scale chosen on PointGoal (docs/algorithm.md, section "PEARL").
"""

from typing import Any

PEARL_POINT_GOAL_HYPERPARAMS: dict[str, Any] = dict(
    learning_rate=1e-3,
    learning_starts=800,
    gamma=0.9,
    batch_size=128,
    meta_batch_size=8,
    context_size=20,
    context_buffer_size=100,
    reward_scale=20.0,
    policy_kwargs=dict(net_arch=[64, 64], encoder_arch=[64, 64]),
)
