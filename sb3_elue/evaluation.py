"""Meta-test evaluation, at the import path of the docs: ``from sb3_elue.evaluation import evaluate_meta``."""

from sb3_elue.common.evaluation import MetaEvaluation, evaluate_meta
from sb3_elue.elue.metaworld_agent import MetaWorldAgent

__all__ = ["MetaEvaluation", "MetaWorldAgent", "evaluate_meta"]
