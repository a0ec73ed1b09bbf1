"""
RL Zoo integration: run rl_zoo3's own scripts with ELUE (and the PEARL baseline, ``--algo pearl``) registered in its
registries; ``python -m sb3_elue.zoo --help`` says what differs from the plain zoo.

    python -m sb3_elue.zoo train --algo elue --env sb3_elue/PointGoal-v0
    python -m sb3_elue.zoo enjoy --algo elue --env sb3_elue/PointGoal-v0 -f logs
    python -m sb3_elue.zoo train --algo elue --env sb3_elue/PointGoal-v0 \\
        -optimize --storage sqlite:///elue.db --study-name point-goal --n-trials 20

The commands are the zoo's ``train`` and ``enjoy``, with all their flags (rl_zoo3's plot scripts need no ELUE: run
them with ``python -m rl_zoo3.cli``); ELUE and PEARL only add themselves to ``ALGOS``, ``HYPERPARAMS_SAMPLER``
and ``HYPERPARAMS_CONVERTER``. The launcher changes defaults only, each where meta-RL or our YAMLs need it:
``-conf`` defaults to the package's YAML of the algorithm (``sb3_elue/zoo_configs/``); unless a ``split`` is given,
the zoo's evaluation env (``train``: ``--eval-env-kwargs``, used by EvalCallback and by each trial of ``-optimize``)
and the env of ``enjoy`` (``--env-kwargs``) use the test split; ``--trial-id`` fails where the zoo would ignore it;
``-optimize`` creates its study before the zoo joins it, so that workers started at once do not race. See
docs/zoo.md.
"""

import argparse
import random
import sys
import time
from pathlib import Path
from typing import Any

import optuna
from rl_zoo3.enjoy import enjoy
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.train import train
from rl_zoo3.utils import ALGOS
from sqlalchemy import exc as sqlalchemy_exc

from sb3_elue import ELUE, PEARL
from sb3_elue.envs.factory import SPLIT_SIZES
from sb3_elue.envs.rendering import display_available
from sb3_elue.hyperparams import ZOO_CONFIGS, yaml_entry

ALGO = "elue"
PEARL_ALGO = "pearl"
TEST_SPLIT = "split:'test'"  # a zoo StoreDict entry: "key:python expression"
ENV_KWARGS_FLAGS = ("--env-kwargs", "--eval-env-kwargs")
PROG = "python -m sb3_elue.zoo"
COMMANDS = {"train": train, "enjoy": enjoy}
# The flags the launcher reads itself, per command (exact names only: it refuses abbreviations, which it could not read)
READ_FLAGS = {
    "train": (
        *ENV_KWARGS_FLAGS,
        *("--algo", "-conf", "--conf-file", "-optimize", "--optimize-hyperparameters"),
        *("--storage", "--study-name", "--trial-id"),
    ),
    "enjoy": ENV_KWARGS_FLAGS,
}
# Full zoo flags that are prefixes of flags read above: the zoo reads a prefix of them as its own or as ambiguous.
SHORTER_ZOO_FLAGS = ("--env",)
ZOO_DEFAULT_ALGO, ZOO_DEFAULT_ENV = "ppo", "CartPole-v1"  # rl_zoo3.train's defaults of --algo and --env
# -conf defaults: our algorithms' YAMLs always; rl2.yml configures the zoo's own ppo_lstm, for our task families only.
CONFIG_FILES = {ALGO: "elue.yml", PEARL_ALGO: "pearl.yml"}
TASK_FAMILY_CONFIG_FILES = {"ppo_lstm": "rl2.yml"}
TASK_FAMILY_PREFIX = "sb3_elue/"
# What a new study's storage raises in the workers that lose the race to create its schema: sqlite "UNIQUE constraint
# failed: alembic_version" (IntegrityError), "table ... already exists" and "database is locked" (OperationalError);
# PostgreSQL duplicate keys of pg_type (IntegrityError) or "relation ... already exists" (ProgrammingError).
STORAGE_RACE_ERRORS = (
    sqlalchemy_exc.IntegrityError,
    sqlalchemy_exc.OperationalError,
    sqlalchemy_exc.ProgrammingError,
    optuna.exceptions.StorageInternalError,
)
STUDY_RETRY_DELAY = 1.0  # seconds, times a random factor in [1, 2): enough for the other worker to finish the schema

# Sizes of the networks the sampler chooses from ("large" is the authors' configuration).
NET_ARCHS = {"small": [64, 64], "medium": [256, 256], "large": [256, 256, 256]}
EMBEDDING_WIDTHS = {"small": 64, "medium": 128, "large": 300}
PEARL_ENCODER_ARCHS = {"small": [64, 64], "medium": [128, 128], "large": [200, 200, 200]}  # "large": PEARL's


def _convert_rl_params(params: dict[str, Any]) -> dict[str, Any]:
    """Pop the raw RL values both search spaces share from ``params``; return them as constructor arguments."""
    meta_batch_size = params.pop("meta_batch_size")
    # A multiple of meta_batch_size by construction: each task of a meta-batch gets task_batch_size transitions.
    batch_size = meta_batch_size * params.pop("task_batch_size")
    return {"gamma": 1.0 - params.pop("one_minus_gamma"), "meta_batch_size": meta_batch_size, "batch_size": batch_size}


def _sample_rl_params(trial: optuna.Trial, max_reward_scale: float) -> dict[str, Any]:
    """The RL values both search spaces draw, first and in this order (a stored study replays them)."""
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.15, log=True),
        "tau": trial.suggest_float("tau", 1e-3, 0.02, log=True),
        "reward_scale": trial.suggest_float("reward_scale", 1.0, max_reward_scale, log=True),
        "meta_batch_size": trial.suggest_categorical("meta_batch_size", [4, 8, 16]),
        "task_batch_size": trial.suggest_categorical("task_batch_size", [8, 16, 32]),
    }


def _show_derived(trial: optuna.Trial, hyperparams: dict[str, Any]) -> dict[str, Any]:
    # Shown in the study next to the raw values, as the zoo's samplers do
    trial.set_user_attr("gamma", hyperparams["gamma"])
    trial.set_user_attr("batch_size", hyperparams["batch_size"])
    return hyperparams


def convert_elue_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    ELUE keyword arguments from the raw values a trial sampled (``trial.params``). The zoo calls this when it
    retrains a stored trial (``--trial-id``); :func:`sample_elue_params` uses it too, so both give the same model.

    :param sampled_params: the values drawn by :func:`sample_elue_params`
    :return: keyword arguments of ``ELUE``; ``policy_kwargs`` replaces the YAML's (as for the zoo's own samplers)
    """
    params = dict(sampled_params)
    rl_params = _convert_rl_params(params)
    width = EMBEDDING_WIDTHS[params.pop("embedding_arch")]
    policy_kwargs = {
        "net_arch": NET_ARCHS[params.pop("net_arch")],
        "latent_dim": params.pop("latent_dim"),
        "representation_dim": params.pop("representation_dim"),
        "encoder_arch": {"f": [width], "g": [width]},
        "decoder_arch": [width, width],
    }
    return {**params, **rl_params, "policy_kwargs": policy_kwargs}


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
        **_sample_rl_params(trial, max_reward_scale=10.0),
        "max_context": trial.suggest_categorical("max_context", [16, 32, 64, 128]),
        "embedding_train_freq": trial.suggest_categorical("embedding_train_freq", [1, 2, 4]),
        "kl_weight": trial.suggest_float("kl_weight", 0.01, 1.0, log=True),
        "bottleneck_coef": trial.suggest_float("bottleneck_coef", 1e-4, 0.1, log=True),
        "latent_dim": trial.suggest_int("latent_dim", 2, 16),
        "representation_dim": trial.suggest_categorical("representation_dim", [16, 32, 64]),
        "embedding_arch": trial.suggest_categorical("embedding_arch", list(EMBEDDING_WIDTHS)),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    return _show_derived(trial, convert_elue_params(sampled))


def convert_pearl_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    PEARL keyword arguments from the raw values a trial sampled (``trial.params``), as :func:`convert_elue_params`.

    :param sampled_params: the values drawn by :func:`sample_pearl_params`
    :return: keyword arguments of ``PEARL``; ``policy_kwargs`` replaces the YAML's
    """
    params = dict(sampled_params)
    rl_params = _convert_rl_params(params)
    policy_kwargs = {
        "net_arch": NET_ARCHS[params.pop("net_arch")],
        "latent_dim": params.pop("latent_dim"),
        "encoder_arch": PEARL_ENCODER_ARCHS[params.pop("encoder_arch")],
    }
    return {**params, **rl_params, "policy_kwargs": policy_kwargs}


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
        **_sample_rl_params(trial, max_reward_scale=100.0),
        "context_size": trial.suggest_categorical("context_size", [16, 32, 64, 128]),
        "context_buffer_size": trial.suggest_categorical("context_buffer_size", [100, 400, 1000]),
        "kl_weight": trial.suggest_float("kl_weight", 0.01, 1.0, log=True),
        "latent_dim": trial.suggest_int("latent_dim", 2, 16),
        "encoder_arch": trial.suggest_categorical("encoder_arch", list(PEARL_ENCODER_ARCHS)),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    return _show_derived(trial, convert_pearl_params(sampled))


def register() -> None:
    """Add ELUE and PEARL to rl_zoo3's registries (idempotent); the zoo's ``--algo`` choices are read from ``ALGOS``."""
    ALGOS[ALGO] = ELUE
    HYPERPARAMS_SAMPLER[ALGO] = sample_elue_params
    HYPERPARAMS_CONVERTER[ALGO] = convert_elue_params
    ALGOS[PEARL_ALGO] = PEARL
    HYPERPARAMS_SAMPLER[PEARL_ALGO] = sample_pearl_params
    HYPERPARAMS_CONVERTER[PEARL_ALGO] = convert_pearl_params


HELP = f"""usage: {PROG} {{train,enjoy}} [rl_zoo3 arguments]

rl_zoo3's own scripts (rl_zoo3 2.9) with ELUE and PEARL in its registries (--algo elue, --algo pearl). Every zoo
flag keeps its meaning: `{PROG} train --help` lists them.

commands:
  train        train an agent (rl_zoo3.train); with -optimize, an Optuna hyperparameter search
  enjoy        run a trained agent (rl_zoo3.enjoy); --no-render is added where there is no display

what differs from python -m rl_zoo3.train / enjoy:
  -conf        defaults to the package's YAML of the algorithm (sb3_elue/zoo_configs/, also zoo_configs/ in a
               checkout): elue.yml for --algo elue, pearl.yml for --algo pearl, rl2.yml for --algo ppo_lstm on an
               sb3_elue/ env; the zoo's own hyperparams folder otherwise
  test split   evaluation uses the held-out tasks unless you give a split: train adds --eval-env-kwargs
               <your --env-kwargs> split:'test' (the EvalCallback, each -optimize trial; without --env-kwargs,
               the YAML entry's num_train_tasks and num_test_tasks); enjoy adds split:'test' to its --env-kwargs
  --trial-id   fails without --storage and --study-name, and for trial 0 (the zoo would silently train with the
               YAML's values instead)
  -optimize    with --storage and --study-name, creates the study (direction maximize) before the zoo joins it,
               retrying once, so workers started at the same moment on a new sqlite or PostgreSQL study do not race
  full names   the flags the launcher reads must be written in full: --env-kwargs, --eval-env-kwargs, --algo,
               -conf/--conf-file, -optimize/--optimize-hyperparameters, --storage, --study-name, --trial-id

examples:
  {PROG} train --algo elue --env sb3_elue/PointGoal-v0
  {PROG} enjoy --algo elue --env sb3_elue/PointGoal-v0 -f logs --no-render
  {PROG} train --algo elue --env sb3_elue/PointGoal-v0 -optimize --n-trials 20 \\
      --storage sqlite:///elue.db --study-name point-goal     # the same command in every worker

docs/zoo.md has the details."""


def _parser(*flags: str) -> argparse.ArgumentParser:
    # Exact flag names only: ``--env`` (another zoo flag) is a prefix of ``--env-kwargs``.
    parser = argparse.ArgumentParser(prog=PROG, add_help=False, allow_abbrev=False)
    for flag in flags:
        parser.add_argument(flag, nargs="+")
    return parser


def _check_not_abbreviated(args: list[str], flags: tuple[str, ...] = ENV_KWARGS_FLAGS) -> None:
    for token in args:
        name = token.split("=")[0]
        dashes = len(name) - len(name.lstrip("-"))
        if not dashes or len(name) == dashes or any(full.startswith(name) for full in SHORTER_ZOO_FLAGS):
            continue
        for flag in flags:
            if name != flag and flag.startswith(name) and not flag.startswith("-" * (dashes + 1)):
                raise SystemExit(f"{PROG}: write {flag} in full, not {name} (the launcher reads it, and only in full).")


def _has_split(entries: list[str] | None) -> bool:
    return any(entry.split(":")[0] == "split" for entry in entries or [])


def meta_test_defaults(command: str, args: list[str]) -> list[str]:
    """
    The zoo arguments with the test split made the default for evaluation (``train``) and for ``enjoy``.

    ``train``: without ``--eval-env-kwargs`` the zoo evaluates with the ``--env-kwargs`` (or the env's defaults),
    so ``--eval-env-kwargs <the --env-kwargs> split:'test'`` is added; an explicit ``--eval-env-kwargs`` is kept.
    Without ``--env-kwargs`` the zoo trains on the ``-conf`` entry's ``env_kwargs``: their split sizes
    (``num_train_tasks``, ``num_test_tasks``) are added too, as a family that draws its tasks draws the test split
    after the train split.
    ``enjoy``: its ``--env-kwargs`` update the training run's env kwargs; ``split:'test'`` is added to them unless
    they give a split.

    :param command: ``train`` or ``enjoy``
    :param args: the arguments of the zoo script
    :return: the arguments to run it with
    """
    _check_not_abbreviated(args)
    if command == "train":
        known, _ = _parser(*ENV_KWARGS_FLAGS).parse_known_args(args)
        if known.eval_env_kwargs is not None:
            return args
        env_kwargs = known.env_kwargs or _entry_split_sizes(args)
        return [*args, "--eval-env-kwargs", *env_kwargs, *([] if _has_split(env_kwargs) else [TEST_SPLIT])]
    known, rest = _parser("--env-kwargs").parse_known_args(args)
    if _has_split(known.env_kwargs):
        return args
    # The zoo keeps the last --env-kwargs only: the user's entries move into ours.
    return [*rest, "--env-kwargs", *(known.env_kwargs or []), TEST_SPLIT]


def _entry_split_sizes(args: list[str]) -> list[str]:
    """The split sizes of the ``-conf`` YAML entry's ``env_kwargs`` that ``train`` would use, as zoo entries."""
    options = train_options(args)
    if options.conf_file is None or not options.conf_file.endswith((".yml", ".yaml")):
        return []
    env_kwargs = yaml_entry(options.conf_file, options.env).get("env_kwargs") or {}
    return [f"{key}:{env_kwargs[key]!r}" for key in SPLIT_SIZES if key in env_kwargs]


def train_options(args: list[str]) -> argparse.Namespace:
    """
    The flags of the zoo's ``train`` that the launcher reads (written in full), with the zoo's defaults.

    :param args: arguments of ``train``
    :return: ``algo``, ``env``, ``conf_file``, ``optimize``, ``storage``, ``study_name`` and ``trial_id``
    """
    _check_not_abbreviated(args, READ_FLAGS["train"])
    parser = argparse.ArgumentParser(prog=f"{PROG} train", add_help=False, allow_abbrev=False)
    parser.add_argument("--algo", default=ZOO_DEFAULT_ALGO)
    parser.add_argument("--env", default=ZOO_DEFAULT_ENV)
    parser.add_argument("-conf", "--conf-file")
    parser.add_argument("-optimize", "--optimize-hyperparameters", dest="optimize", action="store_true")
    for flag in ("--storage", "--study-name", "--trial-id"):
        parser.add_argument(flag)
    return parser.parse_known_args(args)[0]


def check_trial_id(args: list[str]) -> None:
    """
    Fail where rl_zoo3 2.9 would silently train with the YAML's values instead of a stored trial's: it loads the
    trial only when ``--storage``, ``--study-name`` and a non-zero ``--trial-id`` are all given.

    :param args: arguments of ``train``
    """
    options = train_options(args)
    if options.trial_id is None:
        return
    if options.storage is None or options.study_name is None:
        raise SystemExit("--trial-id needs --storage and --study-name (the study that holds the trial).")
    if int(options.trial_id) == 0:
        raise SystemExit(
            "rl_zoo3 ignores --trial-id 0 (it tests the id for truth): write trial 0's values into a config file "
            "(docs/zoo.md, 'Optimize hyperparameters') and train with -conf."
        )


def default_config(algo: str, env_id: str) -> Path | None:
    """
    The YAML that ``-conf`` defaults to: the package's file of ``algo`` (``sb3_elue/zoo_configs/``).

    :param algo: the zoo's ``--algo``
    :param env_id: the zoo's ``--env``
    :return: the file, or None where the zoo's own ``hyperparams/<algo>.yml`` stays the default
    """
    name = CONFIG_FILES.get(algo)
    if name is None and env_id.startswith(TASK_FAMILY_PREFIX):
        name = TASK_FAMILY_CONFIG_FILES.get(algo)
    return None if name is None else ZOO_CONFIGS / name


def with_default_config(args: list[str]) -> list[str]:
    """
    The arguments of ``train`` with ``-conf <default_config(...)>`` added when they give no ``-conf``.

    :param args: arguments of ``train``
    :return: the arguments to run it with
    """
    options = train_options(args)
    config = default_config(options.algo, options.env)
    if options.conf_file is not None or config is None:
        return args
    return [*args, "-conf", str(config)]


def _zoo_storage(storage: str) -> str | optuna.storages.BaseStorage:
    # As rl_zoo3's ExperimentManager.hyperparameters_optimization: a path ending in .log is a journal file.
    if not storage.endswith(".log"):
        return storage
    Path(storage).parent.mkdir(parents=True, exist_ok=True)
    return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))  # type: ignore[attr-defined]


def create_study(storage: str, study_name: str, retry_delay: float = STUDY_RETRY_DELAY) -> optuna.Study:
    """
    Create (or load) the study that ``-optimize`` joins, as the zoo's ``optuna.create_study(storage=...,
    study_name=..., load_if_exists=True, direction="maximize")`` does, retrying once: workers started at once on a
    new storage all create its schema, and all but one fail (``UNIQUE constraint failed: alembic_version``).

    :param storage: the zoo's ``--storage`` (a database URL, or a journal file ending in ``.log``)
    :param study_name: the zoo's ``--study-name``
    :param retry_delay: seconds to wait before the retry (times a random factor in [1, 2), so retries spread out)
    :return: the study
    """

    def attempt() -> optuna.Study:
        return optuna.create_study(
            storage=_zoo_storage(storage), study_name=study_name, load_if_exists=True, direction="maximize"
        )

    try:
        return attempt()
    except STORAGE_RACE_ERRORS:
        time.sleep(retry_delay * (1.0 + random.random()))
    try:
        return attempt()
    except STORAGE_RACE_ERRORS as error:
        raise SystemExit(
            f"{PROG}: could not create or load the study {study_name!r} in --storage {storage} (tried twice): "
            f"{error}\nCheck that the URL is right and the database reachable, or create the study first: optuna "
            f"create-study --storage {storage} --study-name {study_name} --direction maximize"
        ) from error


def prepare_train(args: list[str]) -> list[str]:
    """
    Checks and set-up before the zoo's ``train``: ``--trial-id``, the default ``-conf``, the ``-optimize`` study.

    :param args: arguments of ``train``
    :return: the arguments to run it with
    """
    check_trial_id(args)
    options = train_options(args)
    if options.optimize and options.storage is not None and options.study_name is not None:
        create_study(options.storage, options.study_name)
    return meta_test_defaults("train", with_default_config(args))


def headless_enjoy(args: list[str]) -> list[str]:
    """
    ``enjoy``'s arguments, with ``--no-render`` added where no window can open (the zoo would ask the env for
    ``render_mode="human"``, which needs a display); a video is what to record there instead.

    :param args: the arguments of ``enjoy``
    """
    if "--no-render" in args or display_available():
        return args
    print(
        f"{PROG}: no display found: running enjoy with --no-render (record a trial as a video with "
        "sb3_elue.common.video.record_trial_video or python -m sb3_elue.adapt --video, docs/envs.md)",
        file=sys.stderr,
    )
    return [*args, "--no-render"]


def main(argv: list[str] | None = None) -> None:
    """
    ``python -m sb3_elue.zoo train|enjoy [zoo arguments]``: rl_zoo3's script with ELUE and PEARL registered.

    :param argv: the script and its arguments (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["-h"], ["--help"]):
        print(HELP)
        return
    if not argv or argv[0] not in COMMANDS:
        print(HELP if not argv else f"{PROG}: unknown command {argv[0]!r}\n\n{HELP}", file=sys.stderr)
        raise SystemExit(2)
    command, args = argv[0], argv[1:]
    register()
    args = prepare_train(args) if command == "train" else headless_enjoy(meta_test_defaults(command, args))
    # The zoo's scripts parse sys.argv
    sys.argv = [f"{PROG} {command}", *args]
    COMMANDS[command]()


if __name__ == "__main__":
    main()
