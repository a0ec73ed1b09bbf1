"""Baselines: RL2 (sb3-contrib's RecurrentPPO over trials), the Oracle (SAC, task observed), SAC on the state alone."""

from sb3_elue.baselines.evaluation import evaluate_trials
from sb3_elue.baselines.oracle import (
    StateObservedEnv,
    TaskObservedEnv,
    TaskVector,
    make_oracle_vec_env,
    make_state_vec_env,
    oracle_hyperparams,
)
from sb3_elue.baselines.rl2 import (
    RL2_DEFAULT_HYPERPARAMS,
    RL2_DEFAULT_N_ENVS,
    RL2_POINT_GOAL_HYPERPARAMS,
    RL2_POINT_GOAL_N_ENVS,
    TrialEnv,
    make_rl2_vec_env,
)
from sb3_elue.baselines.vec_env import make_wrapped_vec_env

__all__ = [
    "RL2_DEFAULT_HYPERPARAMS",
    "RL2_DEFAULT_N_ENVS",
    "RL2_POINT_GOAL_HYPERPARAMS",
    "RL2_POINT_GOAL_N_ENVS",
    "StateObservedEnv",
    "TaskObservedEnv",
    "TaskVector",
    "TrialEnv",
    "evaluate_trials",
    "make_oracle_vec_env",
    "make_rl2_vec_env",
    "make_state_vec_env",
    "make_wrapped_vec_env",
    "oracle_hyperparams",
]
