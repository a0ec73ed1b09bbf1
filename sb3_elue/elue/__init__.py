from sb3_elue.elue.elue import ELUE
from sb3_elue.elue.options import PAPER_BELIEF_TRAINING
from sb3_elue.elue.policies import BeliefPolicy

__all__ = ["ELUE", "PAPER_BELIEF_TRAINING", "BeliefPolicy"]
