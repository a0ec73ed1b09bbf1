from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.callbacks import MetaEvalCallback
from sb3_elue.common.save_util import installed_version
from sb3_elue.elue import ELUE, BeliefPolicy
from sb3_elue.envs import MetaTaskEnv, make_meta_vec_env
from sb3_elue.pearl import PEARL, PEARLPolicy

__version__ = installed_version()  # from version.txt

__all__ = [
    "ELUE",
    "PEARL",
    "BeliefPolicy",
    "MetaEvalCallback",
    "MetaTaskEnv",
    "MultiTaskReplayBuffer",
    "PEARLPolicy",
    "__version__",
    "make_meta_vec_env",
]
