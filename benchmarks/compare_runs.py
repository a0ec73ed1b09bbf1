"""Seeds against seeds: the tables of docs/benchmarks.md from ``sample_efficiency.py``'s per-run JSONs.

    python benchmarks/compare_runs.py docs/figures/ml1_dial_turn_defaults.json --paired elue noemb --paired elue pearl
    python benchmarks/compare_runs.py elue=runs/dt_elue_s0,runs/dt_elue_s1 noemb=runs/dt_noemb_s0,runs/dt_noemb_s1 \\
        --paired elue noemb --json docs/figures/dial_turn.json

A source is ``[LABEL=]PATH[,PATH...]``; a PATH is a ``sample_efficiency.py --out`` folder (its ``runs/*.json``),
one per-run JSON, a ``results.json``, or a figure of docs/figures that groups per-run JSONs under keys (``FILE.json``
for every key, ``FILE.json:KEY`` for one). Each curve is a row: the trained algorithm's under the label (by default
the figure's key, or the algorithm's name), the others of the same runs as ``LABEL/CURVE`` (``elue/nobelupdate``:
the ELUE runs scored with the belief at the prior). Per row and evaluation: the mean and spread (std over seeds)
of the ``--episode``'s return over the held-out tasks, its success rate, and each seed's return at the last
evaluation. ``--paired A B``: A - B seed by seed, on the seeds both have, with its standard error and the seeds A
is ahead in, which is how two agents of a few seeds are told apart. ``--window FROM TO``: each seed's return averaged
over its evaluations from FROM to TO steps, per row and per pair, for a curve that swings between evaluations.

Only runs scored on the same held-out tasks compare: every row must share the family, the number of held-out tasks,
the env arguments and the task ids of each evaluation, or the tool refuses. (Which tasks a family draws also depends
on the zoo entry's ``env_kwargs`` at the code's commit, which older runs did not record: compare runs of one commit.)
``--json OUT`` writes the rows' runs as a figure of that grouped form, so a table in the docs can be made again from
its raw file.
"""

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Row:
    """One curve over seeds: ``runs[seed]`` is the per-run JSON (its curve under ``curves[curve]``)."""

    label: str
    curve: str
    runs: dict[int, dict[str, Any]] = field(default_factory=dict)
    files: dict[int, str] = field(default_factory=dict)

    def points(self, seed: int) -> list[dict[str, Any]]:
        return self.runs[seed]["curves"][self.curve]

    def steps(self) -> list[int]:
        """The evaluations every seed reached."""
        reached = [{point["steps"] for point in self.points(seed)} for seed in self.runs]
        return sorted(set.intersection(*reached))

    def at(self, seed: int, steps: int) -> dict[str, Any]:
        return next(point for point in self.points(seed) if point["steps"] == steps)


def _per_run(run: dict[str, Any]) -> bool:
    return isinstance(run, dict) and "curves" in run and "spec" in run


def _from_results(results: dict[str, Any], path: str) -> dict[str, dict[str, Any]]:
    """A ``results.json`` as per-run JSONs (the spec rebuilt from what it records)."""
    runs = {}
    for name, entry in results["algos"].items():
        for run in entry["runs"]:
            spec = {
                "env_id": results["env"],
                "run": run["run"],
                "seed": run["seed"],
                "eval_tasks": results["eval_tasks"],
                "env_kwargs": results.get("env_kwargs"),
            }
            key = f"{path}:{run['run']}_seed{run['seed']}"
            runs.setdefault(key, {"spec": spec, "curves": {}, "train_seconds": run["train_seconds"]})
            runs[key]["curves"][name] = run["curve"]
    return runs


def read_source(path: str) -> dict[str, dict[str, dict[str, Any]]]:
    """``{group: {file: per-run JSON}}`` from one PATH; the group is a figure's key, else ``""``."""
    file, key = path, ""
    if ".json:" in path:
        head, _, key = path.rpartition(".json:")
        file = head + ".json"
    source = Path(file)
    if source.is_dir():
        files = sorted((source / "runs").glob("*.json"))
        if not files:
            raise FileNotFoundError(f"{source}/runs holds no per-run JSON: is {source} a sample_efficiency.py --out folder?")
        return {"": {f"{source.name}/{f.name}": json.loads(f.read_text()) for f in files}}
    if not source.is_file():
        raise FileNotFoundError(f"{source}: no such folder or file.")
    data = json.loads(source.read_text())
    if _per_run(data):
        return {"": {source.name: data}}
    if isinstance(data, dict) and "algos" in data and "env" in data:
        return {"": _from_results(data, source.name)}
    groups = {
        name: runs
        for name, runs in (data.items() if isinstance(data, dict) else [])
        if isinstance(runs, dict) and runs and all(_per_run(run) for run in runs.values())
    }
    if not groups:
        raise ValueError(
            f"{source} is neither a per-run JSON, a results.json nor a figure of per-run JSONs under keys: "
            "compare_runs reads sample_efficiency.py's outputs."
        )
    if key:
        if key not in groups:
            raise KeyError(f"{source} has no group {key!r}; its groups: {sorted(groups)}.")
        return {key: groups[key]}
    return groups


def collect(sources: list[str]) -> dict[str, Row]:
    """The rows of every source, by label; two runs of one seed under one label are refused."""
    rows: dict[str, Row] = {}
    for source in sources:
        label, _, paths = source.rpartition("=")
        for path in paths.split(","):
            for group, runs in read_source(path).items():
                for file, run in runs.items():
                    trained = run["spec"]["run"]
                    base = label or group or trained
                    for curve in run["curves"]:
                        name = base if curve == trained else f"{base}/{curve}"
                        row = rows.setdefault(name, Row(name, curve))
                        seed = run["spec"]["seed"]
                        if seed in row.runs:
                            raise ValueError(
                                f"two runs of seed {seed} under {name!r} ({row.files[seed]} and {file}): "
                                "give them different labels (LABEL=PATH)."
                            )
                        row.runs[seed], row.files[seed] = run, file
    return rows


def check_same_tasks(rows: list[Row]) -> None:
    """Refuse rows scored on different held-out tasks: their returns do not compare."""
    seen: dict[str, tuple[Any, str]] = {}
    for row in rows:
        for seed, run in row.runs.items():
            spec = run["spec"]
            for what, value in (
                ("family", spec["env_id"]),
                ("number of held-out tasks", spec["eval_tasks"]),
                ("env arguments", spec.get("env_kwargs") or {}),
            ):
                first = seen.setdefault(what, (value, f"{row.label} seed {seed}"))
                if value != first[0]:
                    raise ValueError(
                        f"{row.label} seed {seed} was scored with {what} {value!r}, {first[1]} with {first[0]!r}: "
                        "only runs on the same held-out tasks compare."
                    )
            for point in row.points(seed):
                first = seen.setdefault(f"tasks at {point['steps']}", (point["task_ids"], f"{row.label} seed {seed}"))
                if point["task_ids"] != first[0]:
                    raise ValueError(
                        f"{row.label} seed {seed} was scored on other task ids at {point['steps']} steps than {first[1]}."
                    )


def episode_return(point: dict[str, Any], episode: int) -> float:
    return float(np.mean([returns[episode] for returns in point["returns"]]))


def episode_success(point: dict[str, Any], episode: int) -> float:
    return float(np.mean([successes[episode] for successes in point["successes"]]))


def row_table(row: Row, episode: int) -> dict[str, Any]:
    """Per evaluation: seeds, mean and std over them of the return, mean success; the last one's per-seed returns."""
    steps = row.steps()
    evaluations = []
    for step in steps:
        returns = [episode_return(row.at(seed, step), episode) for seed in sorted(row.runs)]
        successes = [episode_success(row.at(seed, step), episode) for seed in sorted(row.runs)]
        evaluations.append(
            {
                "steps": step,
                "seeds": len(returns),
                "mean": float(np.mean(returns)),
                "std": float(np.std(returns)),
                "success": float(np.mean(successes)),
            }
        )
    last = {seed: episode_return(row.at(seed, steps[-1]), episode) for seed in sorted(row.runs)} if steps else {}
    return {"label": row.label, "evaluations": evaluations, "per_seed_at_last": last}


def shared_seeds(a: Row, b: Row) -> list[int]:
    seeds = sorted(set(a.runs) & set(b.runs))
    if not seeds:
        raise ValueError(f"{a.label} and {b.label} share no seed: nothing to pair.")
    return seeds


def standard_error(diffs: list[float]) -> float:
    return float(np.std(diffs, ddof=1) / math.sqrt(len(diffs))) if len(diffs) > 1 else float("nan")


def paired(a: Row, b: Row, episode: int) -> list[dict[str, Any]]:
    """A - B on the seeds both have, at each evaluation both reached: mean, standard error, seeds A is ahead in."""
    seeds = shared_seeds(a, b)
    rows = []
    for step in sorted(set(a.steps()) & set(b.steps())):
        diffs = [episode_return(a.at(s, step), episode) - episode_return(b.at(s, step), episode) for s in seeds]
        success = [episode_success(a.at(s, step), episode) - episode_success(b.at(s, step), episode) for s in seeds]
        rows.append(
            {
                "steps": step,
                "seeds": len(diffs),
                "mean": float(np.mean(diffs)),
                "se": standard_error(diffs),
                "ahead": int(sum(d > 0 for d in diffs)),
                "success": float(np.mean(success)),
                "per_seed": dict(zip(seeds, diffs, strict=True)),
            }
        )
    return rows


def _window_steps(steps: list[int], window: tuple[int, int], what: str) -> list[int]:
    inside = [s for s in steps if window[0] <= s <= window[1]]
    if not inside:
        raise ValueError(f"{what} has no evaluation from {window[0]:,} to {window[1]:,} steps; its evaluations: {steps}.")
    return inside


def window_row(row: Row, episode: int, window: tuple[int, int]) -> dict[str, Any]:
    """Each seed's return averaged over the row's evaluations inside ``window``; their mean and std over seeds."""
    steps = _window_steps(row.steps(), window, row.label)
    per_seed = {seed: float(np.mean([episode_return(row.at(seed, s), episode) for s in steps])) for seed in sorted(row.runs)}
    values = list(per_seed.values())
    return {
        "label": row.label,
        "evaluations": len(steps),
        "mean": float(np.mean(values)),
        "std": float(np.std(values)),
        "per_seed": per_seed,
    }


def window_paired(a: Row, b: Row, episode: int, window: tuple[int, int]) -> dict[str, Any]:
    """A - B of the seeds' window averages, over the evaluations both reached inside ``window``."""
    seeds = shared_seeds(a, b)
    steps = _window_steps(sorted(set(a.steps()) & set(b.steps())), window, f"{a.label} - {b.label}")
    diffs = [
        float(np.mean([episode_return(a.at(seed, s), episode) - episode_return(b.at(seed, s), episode) for s in steps]))
        for seed in seeds
    ]
    return {
        "a": a.label,
        "b": b.label,
        "evaluations": len(steps),
        "seeds": len(diffs),
        "mean": float(np.mean(diffs)),
        "se": standard_error(diffs),
        "ahead": int(sum(d > 0 for d in diffs)),
        "per_seed": dict(zip(seeds, diffs, strict=True)),
    }


def window_markdown(rows: list[dict[str, Any]], pairs: list[dict[str, Any]], window: tuple[int, int]) -> str:
    lines = [f"Mean over the evaluations from {window[0]:,} to {window[1]:,} steps, per seed then over seeds:", ""]
    lines += ["| | mean +/- std [evaluations] | per seed |", "| --- | ---: | --- |"]
    for r in rows:
        per_seed = " / ".join(f"s{seed} {value:.2f}" for seed, value in r["per_seed"].items())
        lines.append(f"| {r['label']} | {r['mean']:.2f} +/- {r['std']:.2f} [{r['evaluations']}] | {per_seed} |")
    for p in pairs:
        per_seed = " / ".join(f"s{seed} {value:+.2f}" for seed, value in p["per_seed"].items())
        lines.append(
            f"| {p['a']} - {p['b']}, paired | {p['mean']:+.2f} +/- {p['se']:.2f} (s.e.), {p['ahead']} of {p['seeds']} "
            f"[{p['evaluations']}] | {per_seed} |"
        )
    return "\n".join(lines) + "\n"


def markdown(tables: list[dict[str, Any]], pairs: list[tuple[str, str, list[dict[str, Any]]]], episode: int) -> str:
    steps = sorted({e["steps"] for table in tables for e in table["evaluations"]})
    head = "| | " + " | ".join(f"{s:,}" for s in steps) + " |"
    rule = "| --- |" + " ---: |" * len(steps)
    lines = [f"Episode {episode + 1} of each trial: return mean +/- std over seeds (success) [seeds]", "", head, rule]
    for table in tables:
        by_step = {e["steps"]: e for e in table["evaluations"]}
        cells = [
            f"{e['mean']:.2f} +/- {e['std']:.2f} ({e['success']:.2f}) [{e['seeds']}]" if (e := by_step.get(s)) else ""
            for s in steps
        ]
        lines.append(f"| {table['label']} | " + " | ".join(cells) + " |")
    lines += ["", "At each row's last evaluation, per seed:", ""]
    for table in tables:
        per_seed = " / ".join(f"s{seed} {value:.2f}" for seed, value in table["per_seed_at_last"].items())
        lines.append(f"- {table['label']}: {per_seed}")
    for a, b, rows in pairs:
        lines += ["", f"{a} - {b}, paired by seed: mean +/- s.e. (success), ahead in k of n seeds", "", head, rule]
        by_step = {r["steps"]: r for r in rows}
        cells = [
            f"{r['mean']:+.2f} +/- {r['se']:.2f} ({r['success']:+.2f}), {r['ahead']} of {r['seeds']}"
            if (r := by_step.get(s))
            else ""
            for s in steps
        ]
        lines.append(f"| {a} - {b} | " + " | ".join(cells) + " |")
        if rows:
            lines.append("")
            lines.append(f"At {rows[-1]['steps']:,}: " + " / ".join(f"s{s} {d:+.2f}" for s, d in rows[-1]["per_seed"].items()))
    return "\n".join(lines) + "\n"


def figure(rows: dict[str, Row]) -> dict[str, dict[str, Any]]:
    """The rows' runs grouped as docs/figures holds them: ``{label: {file: per-run JSON}}`` (trained rows only)."""
    return {row.label: {row.files[s]: row.runs[s] for s in sorted(row.runs)} for row in rows.values() if "/" not in row.label}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sources", nargs="+", help="[LABEL=]PATH[,PATH...]: run folders, per-run JSONs, figures")
    parser.add_argument("--paired", nargs=2, action="append", default=[], metavar=("A", "B"), help="rows A - B by seed")
    parser.add_argument("--episode", type=int, default=1, help="the episode of each trial (1: the first)")
    parser.add_argument("--rows", nargs="+", help="only these rows, in this order (default: all)")
    parser.add_argument("--json", help="write the rows' runs as a grouped figure here")
    parser.add_argument(
        "--window", nargs=2, type=int, metavar=("FROM", "TO"), help="also each seed's mean over the evaluations FROM-TO"
    )
    args = parser.parse_args(argv)
    if args.episode < 1:
        parser.error(f"--episode counts from 1 (the first episode of a trial), got {args.episode}.")
    if args.window and args.window[0] > args.window[1]:
        parser.error(f"--window FROM TO needs FROM <= TO, got {args.window[0]} {args.window[1]}.")
    episode = args.episode - 1
    rows = collect(args.sources)
    for name in [n for pair in args.paired for n in pair] + (args.rows or []):
        if name not in rows:
            parser.error(f"no row {name!r}; the rows: {sorted(rows)}.")
    shown = [rows[name] for name in args.rows] if args.rows else list(rows.values())
    check_same_tasks(list(rows.values()))
    tables = [row_table(row, episode) for row in shown]
    pairs = [(a, b, paired(rows[a], rows[b], episode)) for a, b in args.paired]
    print(markdown(tables, pairs, episode))
    out = {"rows": tables, "paired": [{"a": a, "b": b, "evaluations": r} for a, b, r in pairs]}
    if args.window:
        window = (args.window[0], args.window[1])
        window_rows = [window_row(row, episode, window) for row in shown]
        window_pairs = [window_paired(rows[a], rows[b], episode, window) for a, b in args.paired]
        print(window_markdown(window_rows, window_pairs, window))
        out["window"] = {"from": window[0], "to": window[1], "rows": window_rows, "paired": window_pairs}
    if args.json:
        Path(args.json).write_text(json.dumps(figure(rows), indent=1) + "\n")
        print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
