"""Meta-test adaptation of a saved ELUE or PEARL model to one held-out task (Algorithm 2), from the command line.

python -m sb3_elue.adapt --model PATH --env ID --mode belgrad --timesteps N --out DIR
python -m sb3_elue.adapt -f logs --algo elue --env ID [--exp-id N] --timesteps N --out DIR   # a zoo run

Writes, in DIR: adapt_<mode>.csv (one row per episode: adapt/ keys, SB3's CSV format), adapt_<mode>.png (the
meta-test learning curve), adapt_modes.png when DIR holds the CSVs of several modes, and the adapted model
<algo>_adapted_<mode>.zip; with --video FILE, a trial of the adapted model on the task as a video. The mode a run
is named after is the one it ran: a training mode whose run ends within the initial sampling runs (and is named) as
the algorithm's mode without updates, with a warning.
"""

import argparse
import ast
import glob
import json
import os
from collections.abc import Sequence
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_elue.common.adaptation import adaptation_csv_path
from sb3_elue.common.save_util import saved_algorithm_name, saved_train_task_draw
from sb3_elue.elue.elue import ELUE
from sb3_elue.envs import make_meta_vec_env
from sb3_elue.pearl.pearl import PEARL

ADAPTABLE_ALGORITHMS: dict[str, type[ELUE] | type[PEARL]] = {"ELUE": ELUE, "PEARL": PEARL}


def load_for_adaptation(path: str, env: GymEnv, device: th.device | str = "auto") -> ELUE | PEARL:
    """
    The saved ELUE or PEARL model at ``path`` loaded with ``env`` (however many envs it was trained with), with an
    error naming the model's and the env's spaces when they differ.

    :param path: the saved model
    :param env: the meta-test env
    :param device: torch device
    """
    name = saved_algorithm_name(path)
    if name not in ADAPTABLE_ALGORITHMS:
        raise ValueError(f"{path} was saved by {name}; adaptation takes a model of {', '.join(ADAPTABLE_ALGORITHMS)}.")
    return ADAPTABLE_ALGORITHMS[name].load(path, env=env, device=device)  # other spaces: an error naming both


def parse_env_kwargs(tokens: Sequence[str]) -> dict[str, Any]:
    """
    ``--env-kwargs`` as the zoo writes them, ``key:value ...`` with Python literal values (``num_tasks:10
    task_name:"'reach-v3'"``), or one JSON object (``'{"num_tasks": 10}'``).

    :param tokens: the flag's arguments
    """
    if len(tokens) == 1 and tokens[0].lstrip().startswith("{"):
        return json.loads(tokens[0])
    kwargs = {}
    for token in tokens:
        key, sep, value = token.partition(":")
        try:
            if not sep:
                raise ValueError
            kwargs[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError) as error:
            raise argparse.ArgumentTypeError(
                f"--env-kwargs entry {token!r}: write key:value with a Python literal value, as in the zoo "
                "(num_tasks:10 task_name:\"'reach-v3'\"), or one JSON object."
            ) from error
    return kwargs


def zoo_run_model(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """
    The model file and the training env kwargs of a zoo run (``-f FOLDER --algo A --env ID --exp-id N``), found as
    the zoo's ``enjoy`` finds them (rl_zoo3's ``get_model_path``; env kwargs from the run's ``args.yml``, else its
    ``config.yml``); the split comes from ``--split``, never from the training run.
    """
    import yaml
    from rl_zoo3.utils import EnvironmentName, get_model_path  # the zoo extra

    _, model_path, log_path = get_model_path(
        args.exp_id, args.folder, args.algo, EnvironmentName(args.env), args.load_best, args.load_checkpoint
    )
    env_kwargs: dict[str, Any] = {}
    saved = os.path.join(log_path, EnvironmentName(args.env))
    for name in ("config.yml", "args.yml"):  # args.yml last: the command line's env kwargs won in training
        path = os.path.join(saved, name)
        if os.path.isfile(path):
            with open(path) as file:
                entries = yaml.load(file, Loader=yaml.UnsafeLoader)  # the zoo's own files, read as the zoo reads them
            env_kwargs = dict(entries.get("env_kwargs") or env_kwargs)
    env_kwargs.pop("split", None)
    return model_path, env_kwargs


def _all_modes() -> dict[str, str]:
    return {name: mode.description for cls in ADAPTABLE_ALGORITHMS.values() for name, mode in cls.adaptation_modes.items()}


def _parser() -> argparse.ArgumentParser:
    modes = "; ".join(f"{name}: {description}" for name, description in _all_modes().items())
    parser = argparse.ArgumentParser(
        prog="python -m sb3_elue.adapt", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    source = parser.add_argument_group("the model: --model PATH, or a zoo run (-f FOLDER --algo A [--exp-id N])")
    source.add_argument("--model", help="saved ELUE or PEARL model (.zip), meta-trained on the family of --env")
    source.add_argument("-f", "--folder", help="a zoo log folder (python -m sb3_elue.zoo train -f FOLDER ...)")
    source.add_argument("--algo", choices=("elue", "pearl"), help="the zoo run's algorithm (with -f)")
    source.add_argument("--exp-id", type=int, default=0, help="the zoo run's id (with -f; default: 0, the latest)")
    source.add_argument("--load-best", action="store_true", help="the zoo run's best_model.zip (with -f)")
    source.add_argument("--load-checkpoint", help="the zoo run's checkpoint at this many steps (with -f)")
    parser.add_argument("--env", required=True, help="registered task family, e.g. sb3_elue/PointGoal-v0")
    parser.add_argument(
        "--mode",
        default=None,
        choices=list(_all_modes()),
        help=f"update method (default: belgrad for ELUE, pearlorg for PEARL; {modes})",
    )
    parser.add_argument(
        "--timesteps", type=int, required=True, help="environment steps on the task, initial sampling included"
    )
    parser.add_argument("--out", required=True, help="folder for the CSV, the PNGs and the adapted model")
    parser.add_argument("--task", type=int, default=0, help="index of the task in the split (default: 0)")
    parser.add_argument(
        "--split", default="test", choices=("test", "train"), help="split of the task (default: test, held out)"
    )
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        default=None,
        help="keyword arguments of the env factory as in the zoo, key:value with Python values (e.g. "
        "max_episode_steps:150), or one JSON object; they update a zoo run's own (default: the zoo run's, else none; "
        "num_train_tasks, num_test_tasks and task_seed default to the model's training draw, so the test split is its)",
    )
    parser.add_argument(
        "--learning-starts",
        type=int,
        default=None,
        help="initial sampling steps, with the belief updated every step, before it is fixed (default: the model's)",
    )
    parser.add_argument("--batch-size", type=int, default=None, help="transitions per gradient step (default: the model's)")
    parser.add_argument("--train-freq", type=int, default=1, help="gradient steps every this many env steps (default: 1)")
    parser.add_argument("--gradient-steps", type=int, default=None, help="gradient steps each time (default: the model's)")
    parser.add_argument(
        "--learning-rate", type=float, default=None, help="learning rate of the adaptation (default: the model's initial one)"
    )
    parser.add_argument("--deterministic", action="store_true", help="act deterministically (default: sample actions)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the RNGs and the env (default: 0)")
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda (default: auto)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--window", type=int, default=1, help="moving average over episodes in the PNGs (default: 1)")
    parser.add_argument("--no-save", action="store_true", help="do not save the adapted model")
    parser.add_argument(
        "--video", default=None, help="also record a trial of the adapted model on the task, to this .mp4 or .gif file"
    )
    parser.add_argument("--video-episodes", type=int, default=3, help="episodes in the recorded trial (default: 3)")
    parser.add_argument("--verbose", type=int, default=0, help="1 prints each episode's row (default: 0)")
    return parser


def _model_and_env_kwargs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    if (args.model is None) == (args.folder is None):
        parser.error("give the model either as --model PATH or as a zoo run with -f FOLDER --algo ALGO")
    env_kwargs: dict[str, Any] = {}
    model_path = args.model
    if args.folder is not None:
        if args.algo is None:
            parser.error("-f needs --algo (elue or pearl): the zoo keeps each algorithm's runs in FOLDER/<algo>/")
        model_path, env_kwargs = zoo_run_model(args)
    try:
        env_kwargs.update(parse_env_kwargs(args.env_kwargs or []))
    except (argparse.ArgumentTypeError, json.JSONDecodeError) as error:
        parser.error(str(error))
    # A family that draws its tasks draws the test split after the train split: the model's own draw, unless given.
    for key, value in (saved_train_task_draw(model_path) or {}).items():
        env_kwargs.setdefault(key, value)
    return model_path, env_kwargs


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the command line; returns the adaptation's result as a dict (with the paths written)."""
    from sb3_elue import plots  # the plots extra (matplotlib)

    parser = _parser()
    args = parser.parse_args(argv)
    model_path, env_kwargs = _model_and_env_kwargs(parser, args)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    env = make_meta_vec_env(args.env, n_envs=1, split=args.split, seed=args.seed, **env_kwargs)
    model = load_for_adaptation(model_path, env, device=args.device)
    mode = args.mode or model.default_adaptation_mode
    if mode not in model.adaptation_modes:
        parser.error(f"--mode {mode} is not a mode of {type(model).__name__}: use one of {', '.join(model.adaptation_modes)}")
    result = model.adapt(
        env,
        args.timesteps,
        mode=mode,
        task=args.task,
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
        learning_rate=args.learning_rate,
        deterministic=args.deterministic,
        seed=args.seed,
        log_dir=args.out,
        verbose=args.verbose,
    )
    csv_path = adaptation_csv_path(args.out, result.mode)
    written = {"csv": csv_path, "png": os.path.join(args.out, f"adapt_{result.mode}.png")}
    title = f"{args.env}, task {result.task_id}"
    plots.plot_adaptation([csv_path], written["png"], window=args.window, title=f"{title}: {result.mode}")
    all_modes = sorted(glob.glob(adaptation_csv_path(args.out, "*")))
    if len(all_modes) > 1:
        written["modes_png"] = os.path.join(args.out, "adapt_modes.png")
        plots.plot_adaptation(all_modes, written["modes_png"], window=args.window, title=title)
    if not args.no_save:
        written["model"] = os.path.join(args.out, f"{type(model).__name__.lower()}_adapted_{result.mode}.zip")
        model.save(written["model"])
    if args.video is not None:
        from sb3_elue.common.video import record_trial_video  # the video extra

        video_env_kwargs = {**env_kwargs, "split": args.split}
        record_trial_video(
            model, args.env, args.video, task=args.task, n_episodes=args.video_episodes, seed=args.seed,
            env_kwargs=video_env_kwargs, deterministic=args.deterministic,
        )  # fmt: skip
        written["video"] = args.video
    _print_summary(result, written)
    return {**result.as_dict(), "written": written}


def _print_summary(result: Any, written: dict[str, str]) -> None:
    n = len(result.returns)
    if n:
        print(
            f"{result.mode} on task {result.task_id}: {n} episodes, return first {result.returns[0]:.2f}, "
            f"last {result.returns[-1]:.2f}; success rate over the last {min(n, 10)}: {result.successes[-10:].mean():.2f}"
        )
    for name, path in written.items():
        print(f"wrote {name}: {path}")


if __name__ == "__main__":
    main()
