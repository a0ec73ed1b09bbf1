import os

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.common.callbacks import MetaEvalCallback
from sb3_elue.elue import ELUE, BeliefPolicy
from sb3_elue.envs import MetaTaskEnv, make_meta_vec_env
from sb3_elue.pearl import PEARL, PEARLPolicy

# Read version from file
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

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
