from sb3_elue.pearl.defaults import PEARL_POINT_GOAL_HYPERPARAMS
from sb3_elue.pearl.pearl import PEARL
from sb3_elue.pearl.policies import PEARLPolicy

__all__ = ["PEARL", "PEARL_POINT_GOAL_HYPERPARAMS", "PEARLPolicy"]
