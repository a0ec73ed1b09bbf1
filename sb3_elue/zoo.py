"""
RL Zoo integration: run rl_zoo3's own scripts with ELUE (and the PEARL baseline, ``--algo pearl`` with
``zoo_configs/pearl.yml``) registered in its registries.

    python -m sb3_elue.zoo train --algo elue --env sb3_elue/PointGoal-v0 -conf zoo_configs/elue.yml
    python -m sb3_elue.zoo enjoy --algo elue --env sb3_elue/PointGoal-v0 -f logs --no-render
    python -m sb3_elue.zoo train --algo elue --env sb3_elue/PointGoal-v0 -conf zoo_configs/elue.yml \\
        -optimize --storage sqlite:///elue.db --study-name point-goal --n-trials 20

The commands are the zoo's ``train`` and ``enjoy``, with all their flags (rl_zoo3's plot scripts need no ELUE: run
them with ``python -m rl_zoo3.cli``); ELUE and PEARL only add themselves to ``ALGOS``, ``HYPERPARAMS_SAMPLER``
and ``HYPERPARAMS_CONVERTER``. One default differs, because meta-RL is scored on held-out tasks: unless a ``split``
is given, the zoo's evaluation env (``train``: ``--eval-env-kwargs``, used by EvalCallback and by each trial of
``-optimize``) and the env of ``enjoy`` (``--env-kwargs``) use the test split. See docs/zoo.md.
"""

import argparse
import sys
from typing import Any

import optuna
from rl_zoo3.enjoy import enjoy
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.train import train
from rl_zoo3.utils import ALGOS

from sb3_elue import ELUE, PEARL

ALGO = "elue"
PEARL_ALGO = "pearl"
TEST_SPLIT = "split:'test'"  # a zoo StoreDict entry: "key:python expression"
ENV_KWARGS_FLAGS = ("--env-kwargs", "--eval-env-kwargs")

# Sizes of the networks the sampler chooses from ("large" is the authors' configuration).
NET_ARCHS = {"small": [64, 64], "medium": [256, 256], "large": [256, 256, 256]}
EMBEDDING_WIDTHS = {"small": 64, "medium": 128, "large": 300}
PEARL_ENCODER_ARCHS = {"small": [64, 64], "medium": [128, 128], "large": [200, 200, 200]}  # "large": PEARL's


def convert_elue_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    ELUE keyword arguments from the raw values a trial sampled (``trial.params``). The zoo calls this when it
    retrains a stored trial (``--trial-id``); :func:`sample_elue_params` uses it too, so both give the same model.

    :param sampled_params: the values drawn by :func:`sample_elue_params`
    :return: keyword arguments of ``ELUE``; ``policy_kwargs`` replaces the YAML's (as for the zoo's own samplers)
    """
    params = dict(sampled_params)
    meta_batch_size = params.pop("meta_batch_size")
    # A multiple of meta_batch_size by construction: each task of a meta-batch gets task_batch_size transitions.
    batch_size = meta_batch_size * params.pop("task_batch_size")
    gamma = 1.0 - params.pop("one_minus_gamma")
    width = EMBEDDING_WIDTHS[params.pop("embedding_arch")]
    policy_kwargs = {
        "net_arch": NET_ARCHS[params.pop("net_arch")],
        "latent_dim": params.pop("latent_dim"),
        "representation_dim": params.pop("representation_dim"),
        "encoder_arch": {"f": [width], "g": [width]},
        "decoder_arch": [width, width],
    }
    return {
        **params,
        "gamma": gamma,
        "meta_batch_size": meta_batch_size,
        "batch_size": batch_size,
        "policy_kwargs": policy_kwargs,
    }


def sample_elue_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna search space of ELUE (``HYPERPARAMS_SAMPLER["elue"]``): embedding, bottleneck, context and RL settings.
    Arguments as the zoo's samplers.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused)
    :param n_envs: number of training envs (unused)
    :param additional_args: the zoo's extra arguments (unused: ELUE has no HER)
    :return: keyword arguments of ``ELUE``
    """
    sampled = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.15, log=True),
        "tau": trial.suggest_float("tau", 1e-3, 0.02, log=True),
        "reward_scale": trial.suggest_float("reward_scale", 1.0, 10.0, log=True),
        "meta_batch_size": trial.suggest_categorical("meta_batch_size", [4, 8, 16]),
        "task_batch_size": trial.suggest_categorical("task_batch_size", [8, 16, 32]),
        "max_context": trial.suggest_categorical("max_context", [16, 32, 64, 128]),
        "embedding_train_freq": trial.suggest_categorical("embedding_train_freq", [1, 2, 4]),
        "kl_weight": trial.suggest_float("kl_weight", 0.01, 1.0, log=True),
        "bottleneck_coef": trial.suggest_float("bottleneck_coef", 1e-4, 0.1, log=True),
        "latent_dim": trial.suggest_int("latent_dim", 2, 16),
        "representation_dim": trial.suggest_categorical("representation_dim", [16, 32, 64]),
        "embedding_arch": trial.suggest_categorical("embedding_arch", list(EMBEDDING_WIDTHS)),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    hyperparams = convert_elue_params(sampled)
    # Shown in the study next to the raw values, as the zoo's samplers do
    trial.set_user_attr("gamma", hyperparams["gamma"])
    trial.set_user_attr("batch_size", hyperparams["batch_size"])
    return hyperparams


def convert_pearl_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    PEARL keyword arguments from the raw values a trial sampled (``trial.params``), as :func:`convert_elue_params`.

    :param sampled_params: the values drawn by :func:`sample_pearl_params`
    :return: keyword arguments of ``PEARL``; ``policy_kwargs`` replaces the YAML's
    """
    params = dict(sampled_params)
    meta_batch_size = params.pop("meta_batch_size")
    batch_size = meta_batch_size * params.pop("task_batch_size")
    gamma = 1.0 - params.pop("one_minus_gamma")
    policy_kwargs = {
        "net_arch": NET_ARCHS[params.pop("net_arch")],
        "latent_dim": params.pop("latent_dim"),
        "encoder_arch": PEARL_ENCODER_ARCHS[params.pop("encoder_arch")],
    }
    return {
        **params,
        "gamma": gamma,
        "meta_batch_size": meta_batch_size,
        "batch_size": batch_size,
        "policy_kwargs": policy_kwargs,
    }


def sample_pearl_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna search space of PEARL (``HYPERPARAMS_SAMPLER["pearl"]``): context, KL, reward scale and RL settings.
    Arguments as the zoo's samplers.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused)
    :param n_envs: number of training envs (unused)
    :param additional_args: the zoo's extra arguments (unused)
    :return: keyword arguments of ``PEARL``
    """
    sampled = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.15, log=True),
        "tau": trial.suggest_float("tau", 1e-3, 0.02, log=True),
        "reward_scale": trial.suggest_float("reward_scale", 1.0, 100.0, log=True),
        "meta_batch_size": trial.suggest_categorical("meta_batch_size", [4, 8, 16]),
        "task_batch_size": trial.suggest_categorical("task_batch_size", [8, 16, 32]),
        "context_size": trial.suggest_categorical("context_size", [16, 32, 64, 128]),
        "context_buffer_size": trial.suggest_categorical("context_buffer_size", [100, 400, 1000]),
        "kl_weight": trial.suggest_float("kl_weight", 0.01, 1.0, log=True),
        "latent_dim": trial.suggest_int("latent_dim", 2, 16),
        "encoder_arch": trial.suggest_categorical("encoder_arch", list(PEARL_ENCODER_ARCHS)),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    hyperparams = convert_pearl_params(sampled)
    trial.set_user_attr("gamma", hyperparams["gamma"])
    trial.set_user_attr("batch_size", hyperparams["batch_size"])
    return hyperparams


def register() -> None:
    """Add ELUE and PEARL to rl_zoo3's registries (idempotent); the zoo's ``--algo`` choices are read from ``ALGOS``."""
    ALGOS[ALGO] = ELUE
    HYPERPARAMS_SAMPLER[ALGO] = sample_elue_params
    HYPERPARAMS_CONVERTER[ALGO] = convert_elue_params
    ALGOS[PEARL_ALGO] = PEARL
    HYPERPARAMS_SAMPLER[PEARL_ALGO] = sample_pearl_params
    HYPERPARAMS_CONVERTER[PEARL_ALGO] = convert_pearl_params


def _env_kwargs_parser(*flags: str) -> argparse.ArgumentParser:
    # Exact flag names only: ``--env`` (another zoo flag) is a prefix of ``--env-kwargs``.
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for flag in flags:
        parser.add_argument(flag, nargs="+")
    return parser


def _check_not_abbreviated(args: list[str]) -> None:
    for token in args:
        name = token.split("=")[0]
        for flag in ENV_KWARGS_FLAGS:
            if len(name) > len("--env") and name != flag and flag.startswith(name):
                raise SystemExit(f"sb3_elue.zoo: write {flag} in full (it reads it to default to the test split), not {name}.")


def _has_split(entries: list[str] | None) -> bool:
    return any(entry.split(":")[0] == "split" for entry in entries or [])


def meta_test_defaults(command: str, args: list[str]) -> list[str]:
    """
    The zoo arguments with the test split made the default for evaluation (``train``) and for ``enjoy``.

    ``train``: without ``--eval-env-kwargs`` the zoo evaluates with the ``--env-kwargs`` (or the env's defaults),
    so ``--eval-env-kwargs <the --env-kwargs> split:'test'`` is added; an explicit ``--eval-env-kwargs`` is kept.
    ``enjoy``: its ``--env-kwargs`` update the training run's env kwargs; ``split:'test'`` is added to them unless
    they give a split.

    :param command: ``train`` or ``enjoy``
    :param args: the arguments of the zoo script
    :return: the arguments to run it with
    """
    _check_not_abbreviated(args)
    if command == "train":
        known, _ = _env_kwargs_parser(*ENV_KWARGS_FLAGS).parse_known_args(args)
        if known.eval_env_kwargs is not None:
            return args
        env_kwargs = known.env_kwargs or []
        return [*args, "--eval-env-kwargs", *env_kwargs, *([] if _has_split(env_kwargs) else [TEST_SPLIT])]
    known, rest = _env_kwargs_parser("--env-kwargs").parse_known_args(args)
    if _has_split(known.env_kwargs):
        return args
    # The zoo keeps the last --env-kwargs only: the user's entries move into ours.
    return [*rest, "--env-kwargs", *(known.env_kwargs or []), TEST_SPLIT]


def check_trial_id(args: list[str]) -> None:
    """
    Fail where rl_zoo3 2.9 would silently train with the YAML's values instead of a stored trial's: it loads the
    trial only when ``--storage``, ``--study-name`` and a non-zero ``--trial-id`` are all given.

    :param args: arguments of ``train``
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for flag in ("--trial-id", "--storage", "--study-name"):
        parser.add_argument(flag)
    known, _ = parser.parse_known_args(args)
    if known.trial_id is None:
        return
    if known.storage is None or known.study_name is None:
        raise SystemExit("--trial-id needs --storage and --study-name (the study that holds the trial).")
    if int(known.trial_id) == 0:
        raise SystemExit(
            "rl_zoo3 ignores --trial-id 0 (it tests the id for truth): write trial 0's values into a config file "
            "(docs/zoo.md, 'Optimize hyperparameters') and train with -conf."
        )


def main(argv: list[str] | None = None) -> None:
    """
    ``python -m sb3_elue.zoo train|enjoy [zoo arguments]``: rl_zoo3's script with ELUE and PEARL registered.

    :param argv: the script and its arguments (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else argv
    scripts = {"train": train, "enjoy": enjoy}
    if not argv or argv[0] not in scripts:
        raise SystemExit("usage: python -m sb3_elue.zoo {train,enjoy} [rl_zoo3 arguments]")
    command, args = argv[0], argv[1:]
    if command == "train":
        check_trial_id(args)
    register()
    # The zoo's scripts parse sys.argv
    sys.argv = [f"{sys.argv[0]} {command}", *meta_test_defaults(command, args)]
    scripts[command]()


if __name__ == "__main__":
    main()
