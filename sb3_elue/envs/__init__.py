"""Task-sampling Gymnasium envs; importing this module registers the ``sb3_elue/<name>`` ids."""

from gymnasium.envs.registration import register, registry

from sb3_elue.envs.meta_env import CONTRACT_KEYS, NEW_TASK_KEY, OBSERVATION_KEY, TRANSITION_KEY, MetaTaskEnv
from sb3_elue.envs.metaworld import ML1_ENV_NAMES
from sb3_elue.envs.vec_env import make_meta_vec_env, unwrap_meta_env


def _register(env_id: str, entry_point: str, **kwargs) -> None:
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, kwargs=kwargs, disable_env_checker=True)


def register_envs() -> None:
    """Register every built-in task family (idempotent)."""
    _register("sb3_elue/PointGoal-v0", "sb3_elue.envs.point:make_point_goal")
    _register("sb3_elue/PointRotation-v0", "sb3_elue.envs.point:make_point_rotation")
    # String entry points: metaworld and mujoco are imported only when one of these is made.
    for task_name in ML1_ENV_NAMES:
        _register(f"sb3_elue/ML1-{task_name}", "sb3_elue.envs.metaworld:make_ml1", task_name=task_name)
    _register("sb3_elue/ML10", "sb3_elue.envs.metaworld:make_ml10")
    _register("sb3_elue/ML45", "sb3_elue.envs.metaworld:make_ml45")
    _register("sb3_elue/HalfCheetahVel-v0", "sb3_elue.envs.mujoco:make_half_cheetah_vel")
    _register("sb3_elue/AntFwdBack-v0", "sb3_elue.envs.mujoco:make_ant_fwd_back")
    _register("sb3_elue/HumanoidDir-v0", "sb3_elue.envs.mujoco:make_humanoid_dir")
    _register("sb3_elue/HopperRandParams-v0", "sb3_elue.envs.rand_params:make_rand_params", robot="hopper")
    _register("sb3_elue/Walker2dRandParams-v0", "sb3_elue.envs.rand_params:make_rand_params", robot="walker2d")


register_envs()

__all__ = [
    "CONTRACT_KEYS",
    "NEW_TASK_KEY",
    "OBSERVATION_KEY",
    "TRANSITION_KEY",
    "MetaTaskEnv",
    "make_meta_vec_env",
    "register_envs",
    "unwrap_meta_env",
]
