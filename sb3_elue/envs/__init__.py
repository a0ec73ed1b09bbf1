"""
Task-sampling Gymnasium envs; importing this module registers the ``sb3_elue/<name>`` ids.

``python -m sb3_elue.envs`` lists the families with their keyword arguments; docs/envs.md describes them, and how to
add one (a factory made with :func:`task_family`, the family protocol of ``meta_env``).
"""

from sb3_elue.envs.factory import FactoryArgs, task_family
from sb3_elue.envs.meta_env import (
    CONTRACT_KEYS,
    NEW_TASK_KEY,
    OBSERVATION_KEY,
    TRANSITION_KEY,
    MetaTaskEnv,
    TaskVectorFamily,
    TrajectoryFamily,
    family_attribute,
)
from sb3_elue.envs.registry import check_env_id, families, register_envs
from sb3_elue.envs.rendering import NoDisplayError
from sb3_elue.envs.vec_env import make_meta_vec_env, unwrap_meta_env

register_envs()

__all__ = [
    "CONTRACT_KEYS",
    "NEW_TASK_KEY",
    "OBSERVATION_KEY",
    "TRANSITION_KEY",
    "FactoryArgs",
    "MetaTaskEnv",
    "NoDisplayError",
    "TaskVectorFamily",
    "TrajectoryFamily",
    "check_env_id",
    "families",
    "family_attribute",
    "make_meta_vec_env",
    "register_envs",
    "task_family",
    "unwrap_meta_env",
]
