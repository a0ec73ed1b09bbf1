"""
Task-sampling Gymnasium envs; importing this module registers the ``sb3_elue/<name>`` ids.

``python -m sb3_elue.envs`` lists the families with their keyword arguments; docs/envs.md describes them.
"""

from sb3_elue.envs.meta_env import CONTRACT_KEYS, NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, MetaTaskEnv
from sb3_elue.envs.registry import check_env_id, families, register_envs
from sb3_elue.envs.rendering import NoDisplayError
from sb3_elue.envs.vec_env import make_meta_vec_env, unwrap_meta_env

register_envs()

__all__ = [
    "CONTRACT_KEYS",
    "NEW_TASK_KEY",
    "OBSERVATION_KEY",
    "TRANSITION_KEY",
    "MetaTaskEnv",
    "NoDisplayError",
    "check_env_id",
    "families",
    "make_meta_vec_env",
    "register_envs",
    "unwrap_meta_env",
]
