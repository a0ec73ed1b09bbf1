"""The methods the benchmarks compare, and the held-out protocol they are all scored by.

``ALGOS`` names each curve of ``sample_efficiency.py``: how its model is built (the hyperparameters of each family:
on PointGoal the ``*_POINT_GOAL_HYPERPARAMS`` dicts, ELUE's from ``sb3_elue.demo``; elsewhere ELUE, NoEmb and
ELUE-SACent the env's entry of ``zoo_configs/elue.yml``, PEARL ``zoo_configs/pearl.yml``, RL2 and the Oracle their
``*_DEFAULT_HYPERPARAMS``), which env of held-out tasks it meets and how a trial there is scored. A module of its own
so that other benchmarks (``task_input.py``) share the protocol without importing the sample-efficiency runner.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.baselines import (
    RL2_DEFAULT_HYPERPARAMS,
    RL2_DEFAULT_N_ENVS,
    RL2_POINT_GOAL_HYPERPARAMS,
    RL2_POINT_GOAL_N_ENVS,
    evaluate_trials,
    make_oracle_vec_env,
    make_rl2_vec_env,
    make_state_vec_env,
)
from sb3_elue.common.evaluation import MetaEvaluation, evaluate_meta
from sb3_elue.demo import ENV_ID as POINT_GOAL
from sb3_elue.demo import ORACLE_DEFAULT_HYPERPARAMS, ORACLE_POINT_GOAL_HYPERPARAMS, POINT_GOAL_HYPERPARAMS
from sb3_elue.envs.factory import SPLIT_SIZES
from sb3_elue.hyperparams import zoo_entry

POINT_FAMILIES = (POINT_GOAL, "sb3_elue/PointRotation-v0")  # the small-network settings of the point robot
EPISODES_PER_TASK = 3  # the paper's first- and third-episode axes
SACENT_COEF = 0.01  # ELUE-SACent: SAC's entropy on actions weighted as the bottleneck was (bottleneck_coef 0.01)
TEST_SEED_OFFSET = 1000  # eval envs' seeds, away from the training workers' seed + i
EVAL_SEED = 2000  # reset seed of the first test task's trial (task i: EVAL_SEED + i), the same for every method


def task_kwargs(env_id: str, env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    The training tasks every algorithm gets: ELUE's zoo entry's ``env_kwargs`` (e.g. 20 train tasks for ML1), then
    ``--env-kwargs`` over them.
    """
    return {**zoo_entry("elue", env_id)[1], **(env_kwargs or {})}


def held_out_task_kwargs(env_id: str, env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    The held-out envs' arguments: the train split's size from ELUE's zoo entry (a family that draws its tasks draws
    the test split after the train split, so the two must agree), then ``--env-kwargs`` over them.
    """
    entry = zoo_entry("elue", env_id)[1]
    return {**{key: entry[key] for key in SPLIT_SIZES if key in entry}, **(env_kwargs or {})}


def elue_hyperparams(env_id: str) -> dict[str, Any]:
    return dict(POINT_GOAL_HYPERPARAMS) if env_id == POINT_GOAL else zoo_entry("elue", env_id)[0]


def build_elue(
    env_id: str, seed: int, config: str, env_kwargs: dict[str, Any] | None = None, **overrides: Any
) -> BaseAlgorithm:
    env = make_meta_vec_env(env_id, seed=seed, **task_kwargs(env_id, env_kwargs))
    hyperparams = elue_hyperparams(env_id) if config == "zoo" else {}
    return ELUE("BeliefPolicy", env, seed=seed, **{**hyperparams, **overrides})


def build_pearl(
    env_id: str, seed: int, config: str, env_kwargs: dict[str, Any] | None = None, **overrides: Any
) -> BaseAlgorithm:
    from sb3_elue import PEARL  # imported here: the other algorithms run without PEARL

    if config == "defaults":
        hyperparams: dict[str, Any] = {}
    elif env_id == POINT_GOAL:
        from sb3_elue.demo import PEARL_POINT_GOAL_HYPERPARAMS

        hyperparams = dict(PEARL_POINT_GOAL_HYPERPARAMS)
    else:
        hyperparams = zoo_entry("pearl", env_id)[0]
    env = make_meta_vec_env(env_id, seed=seed, **task_kwargs(env_id, env_kwargs))
    return PEARL("PEARLPolicy", env, seed=seed, **{**hyperparams, **overrides})


def build_rl2(
    env_id: str, seed: int, config: str, env_kwargs: dict[str, Any] | None = None, **overrides: Any
) -> BaseAlgorithm:
    from sb3_contrib import RecurrentPPO

    point = env_id == POINT_GOAL
    hyperparams = RL2_POINT_GOAL_HYPERPARAMS if point else RL2_DEFAULT_HYPERPARAMS
    n_envs = RL2_POINT_GOAL_N_ENVS if point else RL2_DEFAULT_N_ENVS
    env = make_rl2_vec_env(env_id, n_envs=n_envs, seed=seed, **task_kwargs(env_id, env_kwargs))
    return RecurrentPPO("MlpLstmPolicy", env, seed=seed, **{**hyperparams, **overrides})


def sac_hyperparams(env_id: str, config: str) -> dict[str, Any]:
    """The Oracle's and the state-only SAC's settings: ELUE's RL settings (``zoo``) or SAC's own defaults."""
    if config == "defaults":
        return {}
    return ORACLE_POINT_GOAL_HYPERPARAMS if env_id in POINT_FAMILIES else ORACLE_DEFAULT_HYPERPARAMS


def build_oracle(
    env_id: str, seed: int, config: str, env_kwargs: dict[str, Any] | None = None, **overrides: Any
) -> BaseAlgorithm:
    env = make_oracle_vec_env(env_id, seed=seed, **task_kwargs(env_id, env_kwargs))
    return SAC("MlpPolicy", env, seed=seed, **{**sac_hyperparams(env_id, config), **overrides})


def build_state_sac(
    env_id: str, seed: int, config: str, env_kwargs: dict[str, Any] | None = None, **overrides: Any
) -> BaseAlgorithm:
    env = make_state_vec_env(env_id, seed=seed, **task_kwargs(env_id, env_kwargs))
    return SAC("MlpPolicy", env, seed=seed, **{**sac_hyperparams(env_id, config), **overrides})


Evaluator = Callable[[Any, Any, int], MetaEvaluation]  # (model, eval env, n_tasks) -> MetaEvaluation
Builder = Callable[..., BaseAlgorithm]  # (env id, seed, config, env kwargs, **overrides) -> an untrained model


def meta_test_env(env_id: str, seed: int, env_kwargs: dict[str, Any] | None = None) -> Any:
    return make_meta_vec_env(env_id, split="test", seed=seed, **held_out_task_kwargs(env_id, env_kwargs))


@dataclass(frozen=True)
class Algo:
    """
    One curve of the benchmark.

    :param label: legend and table name
    :param run: the training run it is evaluated on (algorithms with the same run share it)
    :param build: (env id, seed, config, env kwargs, **overrides) -> an untrained model
    :param make_eval_env: (env id, seed, env kwargs) -> an env of held-out tasks (``--env-kwargs`` reach it too: a
        family that draws its test split after its train split, as PointGoal, draws it from the same train size)
    :param evaluate: (model, eval env, n_tasks) -> MetaEvaluation, the shared protocol
    :param takes_overrides: whether ``--elue-kwargs`` applies (ELUE and its ablations); ``--override`` applies to any run
    """

    label: str
    run: str
    build: Builder
    make_eval_env: Callable[[str, int, dict[str, Any] | None], Any]
    evaluate: Evaluator
    takes_overrides: bool = False


# Every method's trial on test task i starts from reset(seed=EVAL_SEED + i): the same start states for all.
def _evaluate_online(model: Any, env: Any, n_tasks: int) -> MetaEvaluation:
    return evaluate_meta(model, env, n_tasks, EPISODES_PER_TASK, seed=EVAL_SEED)


def _evaluate_prior(model: Any, env: Any, n_tasks: int) -> MetaEvaluation:
    return evaluate_meta(model, env, n_tasks, EPISODES_PER_TASK, belief="prior", seed=EVAL_SEED)


def _evaluate_trials(model: Any, env: Any, n_tasks: int) -> MetaEvaluation:
    return evaluate_trials(model, env, n_tasks, EPISODES_PER_TASK, seed=EVAL_SEED)


ALGOS: dict[str, Algo] = {
    "elue": Algo("ELUE", "elue", build_elue, meta_test_env, _evaluate_online, takes_overrides=True),
    "nobelupdate": Algo("NoBelUpdate", "elue", build_elue, meta_test_env, _evaluate_prior, takes_overrides=True),
    "noemb": Algo(
        "NoEmb",
        "noemb",
        lambda *args, **kwargs: build_elue(*args, **{**kwargs, "use_embedding": False}),
        meta_test_env,
        _evaluate_online,
        takes_overrides=True,
    ),
    "elue-sacent": Algo(
        "ELUE-SACent",
        "elue-sacent",
        lambda *args, **kwargs: build_elue(*args, **{"ent_coef": SACENT_COEF, **kwargs}),
        meta_test_env,
        _evaluate_online,
        takes_overrides=True,
    ),
    "pearl": Algo("PEARL", "pearl", build_pearl, meta_test_env, _evaluate_online),
    "rl2": Algo(
        "RL2",
        "rl2",
        build_rl2,
        lambda env_id, seed, env_kwargs=None: make_rl2_vec_env(
            env_id, n_envs=1, split="test", seed=seed, **held_out_task_kwargs(env_id, env_kwargs)
        ),
        _evaluate_trials,
    ),
    "oracle": Algo(
        "Oracle",
        "oracle",
        build_oracle,
        lambda env_id, seed, env_kwargs=None: make_oracle_vec_env(
            env_id, split="test", seed=seed, **held_out_task_kwargs(env_id, env_kwargs)
        ),
        _evaluate_trials,
    ),
    "sac": Algo(
        "SAC (state only)",
        "sac",
        build_state_sac,
        lambda env_id, seed, env_kwargs=None: make_state_vec_env(
            env_id, split="test", seed=seed, **held_out_task_kwargs(env_id, env_kwargs)
        ),
        _evaluate_trials,
    ),
}
