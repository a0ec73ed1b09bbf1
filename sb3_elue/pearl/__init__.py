from sb3_elue.pearl.pearl import PEARL, PEARL_ADAPTATION_MODES
from sb3_elue.pearl.policies import PEARLPolicy

__all__ = ["PEARL", "PEARL_ADAPTATION_MODES", "PEARLPolicy"]
