"""
The paper's figures from logged CSVs, at any scale (matplotlib, Agg canvas; no pyplot, no display needed):

- :func:`plot_meta_training`: first- and third-episode meta-test return against meta-training steps
  (``MetaEvalCallback``'s ``meta_eval.csv``, or SB3's ``progress.csv`` with its ``eval/`` keys);
- :func:`plot_adaptation`: meta-test learning curves per mode (``ELUE.adapt``'s ``adapt_<mode>.csv``);
- :func:`plot_trajectories`: positions per episode of a trial (the point for PointGoal; the end effector and the
  object for Meta-World, e.g. pick-place), from ``sb3_elue.trajectories.record_trajectories``'s CSV;
- :func:`plot_meta_test_episodes`: return per episode index of a trial (e.g. ELUE against NoBelUpdate);
- :func:`plot_monitor`: training episode return (and success) against steps of RL Zoo runs (SB3's ``monitor.csv``);
- :func:`plot_evaluations`: the zoo's evaluation curve (its EvalCallback's ``evaluations.npz``; the test split).

Several files under one label are runs (seeds): their mean is drawn with a band of one standard deviation.

python -m sb3_elue.plots {training,adapt,trajectories} CSV [CSV ...] --out PNG
python -m sb3_elue.plots {monitor,evaluations} RUN_FOLDER [RUN_FOLDER ...] --out PNG   (a zoo run: logs/<algo>/<env>_<n>)
"""

import argparse
import csv
import glob
import json
import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np

try:
    from matplotlib.axes import Axes
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
except ImportError as error:  # pragma: no cover
    raise ImportError("sb3_elue.plots needs matplotlib: pip install sb3-elue[plots]") from error

from sb3_elue.common.evaluation import MetaEvaluation

PathLike = str | os.PathLike
Runs = Mapping[str, Sequence[PathLike]] | Sequence[PathLike]
Series = tuple[np.ndarray, np.ndarray]
MONITOR_FILES = "*monitor.csv"  # SB3's Monitor writes <rank>.monitor.csv, one per env (the zoo: 0.monitor.csv, ...)
MONITOR_COLUMNS = {"r", "l", "t"}  # return, length, time of each episode
EVALUATIONS_FILE = "evaluations.npz"  # SB3's EvalCallback (the zoo's --eval-freq): timesteps, results, successes
BOOLEANS = {"True": 1.0, "False": 0.0}  # Monitor's info_keywords, e.g. is_success
KINDS = ("training", "adapt", "trajectories", "monitor", "evaluations")


def _number(cell: str | None) -> float:
    if cell in ("", None):
        return np.nan
    return BOOLEANS[cell] if cell in BOOLEANS else float(cell)


def read_csv(path: PathLike) -> dict[str, np.ndarray]:
    """
    The numeric columns of a CSV as float arrays: empty or missing cells (as in SB3's CSVs) are NaN, True / False
    are 1 / 0, text columns are left out. Leading lines that start with ``#`` (the JSON line that opens SB3's
    ``monitor.csv``) are skipped.
    """
    with open(path, newline="") as file:
        lines = list(file)
    while lines and lines[0].startswith("#"):
        lines.pop(0)
    reader = csv.DictReader(lines)
    rows = list(reader)
    columns: dict[str, np.ndarray] = {}
    for key in reader.fieldnames or []:
        try:
            columns[key] = np.array([_number(row[key]) for row in rows])
        except ValueError:
            continue  # text columns (e.g. adapt/mode)
    return columns


def _folder_of(path: PathLike) -> str:
    return os.path.basename(os.path.dirname(os.path.abspath(path)))


def _as_runs(runs: Runs, label_of: Callable[[PathLike], str] = _folder_of) -> dict[str, list[PathLike]]:
    """Runs grouped by label; unlabelled CSVs get ``label_of(path)``."""
    if isinstance(runs, Mapping):
        return {label: list(paths) for label, paths in runs.items()}
    grouped: dict[str, list[PathLike]] = {}
    for path in runs:
        grouped.setdefault(label_of(path), []).append(path)
    return grouped


def _series(path: PathLike, x_key: str, y_key: str) -> Series:
    columns = read_csv(path)
    for key in (x_key, y_key):
        if key not in columns:
            hint = ""
            if MONITOR_COLUMNS <= set(columns):
                hint = (
                    " It is an SB3 Monitor file (a zoo run's 0.monitor.csv): plot it with `python -m sb3_elue.plots monitor`."
                )
            raise KeyError(f"{path} has no column {key!r}; its columns: {sorted(columns)}.{hint}")
    x, y = columns[x_key], columns[y_key]
    keep = np.isfinite(x) & np.isfinite(y)
    order = np.argsort(x[keep], kind="stable")
    return x[keep][order], y[keep][order]


def _moving_average(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(y) == 0:
        return y
    kernel = np.ones(min(window, len(y)))
    return np.convolve(y, kernel, mode="same") / np.convolve(np.ones_like(y), kernel, mode="same")


def _mean_curve(series: Sequence[Series], window: int = 1) -> tuple[np.ndarray, ...]:
    """Mean and std over runs, each (smoothed and) interpolated onto the first run's x."""
    grid = series[0][0]
    ys = np.stack([np.interp(grid, x, _moving_average(y, window)) for x, y in series])
    return grid, ys.mean(axis=0), ys.std(axis=0)


def _columns(x_key: str, y_key: str) -> Callable[[PathLike], Series]:
    return lambda path: _series(path, x_key, y_key)


def _draw_runs(ax: Axes, runs: dict[str, list[PathLike]], load: Callable[[PathLike], Series], window: int = 1) -> None:
    """One line per label: the mean over its runs, ``load(path)`` giving a run's (x, y); a std band over runs."""
    for label, paths in runs.items():
        x, mean, std = _mean_curve([load(path) for path in paths], window)
        (line,) = ax.plot(x, mean, label=label if len(paths) == 1 else f"{label} ({len(paths)} runs)")
        if len(paths) > 1:
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def new_figure(n_panels: int, width: float = 5.0, height: float = 3.6) -> tuple[Figure, list[Axes]]:
    """A figure of ``n_panels`` side by side in the house style (no pyplot state: safe in workers and tests)."""
    figure = Figure(figsize=(width * n_panels, height), layout="constrained")
    FigureCanvasAgg(figure)
    return figure, list(figure.subplots(1, n_panels, squeeze=False)[0])


def save_figure(figure: Figure, path: PathLike | None) -> Figure:
    """Write ``figure`` to ``path`` (PNG, folders created) unless it is None; return the figure."""
    if path is not None:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        figure.savefig(path, dpi=120)
    return figure


def plot_meta_training(
    runs: Runs,
    path: PathLike | None = None,
    episodes: Sequence[str] = ("first", "third"),
    x_key: str = "time/total_timesteps",
    title: str | None = None,
) -> Figure:
    """
    Meta-test return of the first and third episodes of a trial against meta-training steps (the paper's main
    figures), one panel per episode.

    :param runs: CSVs of ``MetaEvalCallback`` (``meta_eval.csv``) or SB3's ``progress.csv``; a mapping label ->
        CSVs of that method's runs, or a list (labelled by folder)
    :param path: PNG to write (None: only return the figure)
    :param episodes: which episodes, by the callback's names ("first", "second", "third")
    :param x_key: column of the meta-training steps
    :param title: figure title
    """
    grouped = _as_runs(runs)
    figure, axes = new_figure(len(episodes))
    for ax, episode in zip(axes, episodes, strict=True):
        _draw_runs(ax, grouped, _columns(x_key, f"eval/{episode}_episode_return"))
        ax.set(title=f"{episode} episode", xlabel="meta-training steps", ylabel="meta-test return")
        ax.legend(fontsize="small")
    if title:
        figure.suptitle(title)
    return save_figure(figure, path)


def plot_adaptation(
    runs: Runs,
    path: PathLike | None = None,
    window: int = 1,
    with_success: bool = True,
    title: str | None = None,
) -> Figure:
    """
    Meta-test learning curves: episode return (and success) against adaptation steps, one line per mode.

    :param runs: ``adapt_<mode>.csv`` files; a mapping label -> CSVs, or a list (labelled by their ``adapt/mode``)
    :param path: PNG to write (None: only return the figure)
    :param window: moving average over this many episodes
    :param with_success: add a panel of the success rate
    :param title: figure title
    """
    grouped = _as_runs(runs, label_of=_mode_of)
    panels = [("adapt/episode_return", "episode return")]
    if with_success:
        panels.append(("adapt/episode_success", "success"))
    figure, axes = new_figure(len(panels))
    for ax, (key, label) in zip(axes, panels, strict=True):
        _draw_runs(ax, grouped, _columns("adapt/timesteps", key), window)
        ax.set(xlabel="meta-test steps", ylabel=label)
        ax.legend(fontsize="small")
    figure.suptitle(title or "meta-test adaptation")
    return save_figure(figure, path)


def _mode_of(path: PathLike) -> str:
    with open(path, newline="") as file:
        row = next(csv.DictReader(file), None)
    return (row or {}).get("adapt/mode") or os.path.splitext(os.path.basename(path))[0]


def _run_name(path: PathLike) -> str:
    """A zoo run's name (e.g. ``sb3_elue-PointGoal-v0_1``): its folder's, or that of the folder a file lies in."""
    path = os.path.abspath(path)
    return os.path.basename(path if os.path.isdir(path) else os.path.dirname(path))


def monitor_files(run: PathLike) -> list[str]:
    """
    The Monitor CSVs of a run: those of a zoo run folder (``*monitor.csv``, one per env of ``n_envs``), or the file.

    :param run: a zoo run folder (``logs/<algo>/<env>_<n>``) or one monitor CSV
    """
    if not os.path.isdir(run):
        return [os.fspath(run)]
    files = sorted(glob.glob(os.path.join(run, MONITOR_FILES)))
    if not files:
        raise FileNotFoundError(
            f"{run} holds no {MONITOR_FILES}: give a zoo run folder (logs/<algo>/<env>_<n>) or an SB3 monitor.csv."
        )
    return files


def _monitor_start(path: PathLike) -> float:
    # The JSON line that opens SB3's monitor.csv: {"t_start": <unix time>, "env_id": ...}; "t" counts from it.
    with open(path) as file:
        first = file.readline()
    return float(json.loads(first[1:]).get("t_start", 0.0)) if first.startswith("#") else 0.0


def read_monitor(run: PathLike) -> dict[str, np.ndarray]:
    """
    The episodes of a run in the order they ended, as SB3's ``load_results`` and ``ts2xy`` (and so rl_zoo3's
    ``plot_train``) read them: the columns of its Monitor CSVs (``r`` return, ``l`` length, ``t`` time and the
    ``info_keywords``, e.g. ``is_success``, ``task_id``), every env's episodes merged by end time, plus ``timesteps``,
    the environment steps (over all envs) when each episode ended.

    :param run: a zoo run folder or one monitor CSV
    :return: column -> one value per episode
    """
    tables = []
    for path in monitor_files(run):
        table = read_csv(path)
        if not MONITOR_COLUMNS <= set(table):
            raise ValueError(f"{path} is not an SB3 Monitor file: it has columns {sorted(table)}, not r, l and t.")
        tables.append({**table, "t": table["t"] + _monitor_start(path)})
    keys = set.intersection(*(set(table) for table in tables))
    episodes = {key: np.concatenate([table[key] for table in tables]) for key in keys}
    order = np.argsort(episodes["t"], kind="stable")
    episodes = {key: values[order] for key, values in episodes.items()}
    episodes["timesteps"] = np.cumsum(episodes["l"])
    return episodes


def read_evaluations(run: PathLike) -> dict[str, np.ndarray]:
    """
    The evaluations of a zoo run (SB3's EvalCallback, every ``--eval-freq`` steps, ``--eval-episodes`` each; the
    test split by default with ``python -m sb3_elue.zoo``).

    :param run: a zoo run folder or its ``evaluations.npz``
    :return: ``timesteps``, ``return`` (mean over the episodes of each evaluation) and, where the env reports
        ``is_success``, ``success`` (the fraction of successful episodes)
    """
    path = os.path.join(run, EVALUATIONS_FILE) if os.path.isdir(run) else os.fspath(run)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{path} does not exist: the zoo writes it when it evaluates during training (--eval-freq > 0; "
            "with -optimize only under --optimization-log-path)."
        )
    with np.load(path) as data:
        evaluations = {"timesteps": data["timesteps"], "return": data["results"].mean(axis=1)}
        if "successes" in data and data["successes"].size:
            evaluations["success"] = data["successes"].mean(axis=1)
    return evaluations


def _table_columns(tables: Mapping[PathLike, Mapping[str, np.ndarray]], key: str) -> Callable[[PathLike], Series]:
    return lambda path: (tables[path]["timesteps"], tables[path][key])


def _draw_tables(
    tables: Mapping[PathLike, Mapping[str, np.ndarray]],
    runs: dict[str, list[PathLike]],
    panels: Sequence[tuple[str, str]],
    xlabel: str,
    window: int = 1,
) -> Figure:
    """One panel per (column, y label) of ``panels``, drawn against each run's ``timesteps``."""
    figure, axes = new_figure(len(panels))
    for ax, (key, ylabel) in zip(axes, panels, strict=True):
        _draw_runs(ax, runs, _table_columns(tables, key), window)
        ax.set(xlabel=xlabel, ylabel=ylabel)
        ax.legend(fontsize="small")
    return figure


def plot_monitor(
    runs: Runs, path: PathLike | None = None, window: int = 1, with_success: bool | None = None, title: str | None = None
) -> Figure:
    """
    Training curves of RL Zoo runs from their Monitor CSVs: episode return (and success) against environment steps,
    one curve per run. These are the training env's episodes (train tasks, exploration noise); the zoo's evaluations
    on the test split are :func:`plot_evaluations`.

    :param runs: zoo run folders (``logs/<algo>/<env>_<n>``) or monitor CSVs; a mapping label -> runs, or a list
        (labelled by run name)
    :param path: PNG to write (None: only return the figure)
    :param window: moving average over this many episodes
    :param with_success: add a panel of the success rate (default: when every run logs ``is_success``)
    :param title: figure title
    """
    grouped = _as_runs(runs, label_of=_run_name)
    tables = {run: read_monitor(run) for paths in grouped.values() for run in paths}
    for run, table in tables.items():
        if not len(table["timesteps"]):
            raise ValueError(f"{run}: no episode has ended yet.")
    if with_success is None:
        with_success = all("is_success" in table for table in tables.values())
    panels = [("r", "training episode return"), *([("is_success", "training success")] if with_success else [])]
    figure = _draw_tables(tables, grouped, panels, "environment steps", window)
    figure.suptitle(title or "training episodes (Monitor)")
    return save_figure(figure, path)


def plot_evaluations(
    runs: Runs, path: PathLike | None = None, with_success: bool | None = None, title: str | None = None
) -> Figure:
    """
    Learning curves of RL Zoo runs from their ``evaluations.npz``: mean evaluation return (and success rate)
    against environment steps, one curve per run.

    :param runs: zoo run folders or ``evaluations.npz`` files; a mapping label -> runs, or a list (labelled by run
        name)
    :param path: PNG to write (None: only return the figure)
    :param with_success: add a panel of the success rate (default: when every run logged successes)
    :param title: figure title
    """
    grouped = _as_runs(runs, label_of=_run_name)
    tables = {run: read_evaluations(run) for paths in grouped.values() for run in paths}
    if with_success is None:
        with_success = all("success" in table for table in tables.values())
    panels = [("return", "mean evaluation return"), *([("success", "evaluation success rate")] if with_success else [])]
    figure = _draw_tables(tables, grouped, panels, "environment steps")
    figure.suptitle(title or "evaluations (EvalCallback)")
    return save_figure(figure, path)


def plot_meta_test_episodes(
    evaluations: Mapping[str, MetaEvaluation], path: PathLike | None = None, title: str | None = None
) -> Figure:
    """
    Mean return (band: std over tasks) per episode index of a trial, one line per label: the paper's comparison
    of belief updates against NoBelUpdate.

    :param evaluations: label -> result of :func:`evaluate_meta`
    :param path: PNG to write (None: only return the figure)
    :param title: figure title
    """
    figure, (ax,) = new_figure(1)
    for label, evaluation in evaluations.items():
        episodes = np.arange(1, len(evaluation.mean) + 1)
        (line,) = ax.plot(episodes, evaluation.mean, marker="o", label=label)
        ax.fill_between(
            episodes, evaluation.mean - evaluation.std, evaluation.mean + evaluation.std, color=line.get_color(), alpha=0.2
        )
    ax.set(xlabel="episode of the trial", ylabel="return", title=title or "meta-test on held-out tasks")
    ax.set_xticks(np.arange(1, max(len(e.mean) for e in evaluations.values()) + 1))
    ax.legend(fontsize="small")
    return save_figure(figure, path)


def plot_trajectories(
    paths: PathLike | Sequence[PathLike],
    path: PathLike | None = None,
    episodes: Sequence[int] = (1, 3, 5),
    title: str | None = None,
) -> Figure:
    """
    Positions in the x-y plane per episode of a trial, one panel per episode: the agent (point or end effector) as a
    line, the object (when there is one) as circles; the initial positions marked "x", the goals "*". Every task of
    every CSV (e.g. one per run) is drawn.

    :param paths: CSVs of ``sb3_elue.trajectories.record_trajectories``
    :param path: PNG to write (None: only return the figure)
    :param episodes: episode indices (1-based) to draw; those a CSV lacks are skipped
    :param title: figure title
    """
    tables = [read_csv(p) for p in ([paths] if isinstance(paths, str | os.PathLike) else paths)]
    present = sorted({int(e) for table in tables for e in np.unique(table["episode"])})
    chosen = [e for e in episodes if e in present] or present
    figure, axes = new_figure(len(chosen), width=4.2, height=4.0)
    for ax, episode in zip(axes, chosen, strict=True):
        for table in tables:
            for task in np.unique(table["task"]):
                rows = (table["episode"] == episode) & (table["task"] == task)
                if not rows.any():
                    continue
                x, y = table["x"][rows], table["y"][rows]
                (line,) = ax.plot(x, y, linewidth=1.2)
                color = line.get_color()
                ax.plot(x[0], y[0], marker="x", color=color, markersize=8)
                ox, oy = table["object_x"][rows], table["object_y"][rows]
                if np.isfinite(ox).any():
                    ax.plot(ox[::5], oy[::5], linestyle="none", marker="o", markersize=3, color=color, alpha=0.6)
                    ax.plot(ox[0], oy[0], marker="x", color=color, markersize=6, alpha=0.6)
                gx, gy = table["goal_x"][rows], table["goal_y"][rows]
                if np.isfinite(gx).any():
                    ax.plot(gx[-1], gy[-1], marker="*", color=color, markersize=12, markeredgecolor="black")
        ax.set(title=f"episode {episode}", xlabel="x", ylabel="y", aspect="equal")
    if title:
        figure.suptitle(title)
    return save_figure(figure, path)


def _labelled(items: Sequence[str], label_of: Callable[[PathLike], str]) -> dict[str, list[PathLike]]:
    """Paths by label: ``LABEL=PATH`` puts a path under LABEL, a bare path gets ``label_of(path)``."""
    labelled: dict[str, list[PathLike]] = {}
    for item in items:
        label, sep, path = item.partition("=")
        labelled.setdefault(label if sep else label_of(item), []).append(path if sep else item)
    return labelled


def _plot(args: argparse.Namespace) -> None:
    if args.kind == "trajectories":
        plot_trajectories(args.csv, args.out, title=args.title)
        return
    label_of = {"adapt": _mode_of, "monitor": _run_name, "evaluations": _run_name}.get(args.kind, _folder_of)
    runs = _labelled(args.csv, label_of)
    if args.kind == "training":
        plot_meta_training(runs, args.out, title=args.title)
    elif args.kind == "adapt":
        plot_adaptation(runs, args.out, window=args.window, title=args.title)
    elif args.kind == "monitor":
        plot_monitor(runs, args.out, window=args.window, title=args.title)
    else:
        plot_evaluations(runs, args.out, title=args.title)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_elue.plots", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("kind", choices=KINDS, help="which figure")
    parser.add_argument(
        "csv",
        nargs="+",
        metavar="PATH",
        help="CSV files (monitor, evaluations: zoo run folders, or their monitor.csv / evaluations.npz); LABEL=PATH "
        "puts a path under LABEL (several paths per label are runs: mean and std)",
    )
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--window", type=int, default=1, help="adapt, monitor: moving average over this many episodes")
    parser.add_argument("--title", default=None, help="figure title")
    args = parser.parse_args(argv)
    try:
        _plot(args)
    except (OSError, KeyError, ValueError) as error:  # what the readers say about a wrong or missing file
        parser.error(str(error.args[0] if isinstance(error, KeyError) else error))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
