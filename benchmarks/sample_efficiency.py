"""Sample efficiency of ELUE, its ablations and the baselines: meta-test returns on held-out tasks against env steps.

    python benchmarks/sample_efficiency.py --env sb3_elue/PointGoal-v0 --algos elue pearl rl2 noemb oracle \\
        --steps 30000 --seeds 3 --jobs 2 --eval-every 3000 --eval-tasks 10 --out runs/sample_efficiency

Each (algorithm, seed) trains in its own process. Every ``--eval-every`` env steps, and before training, each is
scored by the same protocol on the first ``--eval-tasks`` test tasks, in order: one trial of 3 episodes per task,
return and success of each episode (``evaluate_meta`` for ELUE / NoEmb / PEARL, ``evaluate_trials`` for RL2 and the
Oracle), on an eval env of its own. ``nobelupdate`` is the ``elue`` run evaluated with the belief held at the prior:
one training run serves both. Writes ``results.json`` (every curve point), ``sample_efficiency.png`` (mean and std
over seeds, first and third episode) and ``results.md`` (the table printed at the end) to ``--out``.

Runs longer than a session: ``--checkpoints`` saves each run's model (and replay buffer) in ``--out/checkpoints``
after every evaluation; ``--resume`` continues each run from its latest checkpoint there (a run without one starts
afresh), also to a larger ``--steps`` than it was launched with:

    python benchmarks/sample_efficiency.py --env sb3_elue/ML1-reach-v3 --algos elue noemb --steps 100000 \
        --eval-every 25000 --eval-tasks 20 --checkpoints --out runs/ml1_100k
    python benchmarks/sample_efficiency.py ... --steps 200000 --resume --out runs/ml1_100k  # later: on to 200k

The methods, their hyperparameters and the held-out protocol: ``meta_algorithms.py``. Every algorithm trains on the
same tasks (``env_kwargs`` of the elue.yml entry, with ``--env-kwargs`` over them; those also reach the held-out envs),
whatever ``--config``: ``defaults`` sets the hyperparameters, not the tasks (PointGoal and PointRotation train on
the entry's 200 train tasks and meta-test on that draw's held-out split). ``results.json`` and ``results.md`` record
the arguments the envs got.
"""

import argparse
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from meta_algorithms import (
    ALGOS,
    EPISODES_PER_TASK,
    EVAL_SEED,
    POINT_GOAL,
    TEST_SEED_OFFSET,
    held_out_task_kwargs,
    meta_test_env,
    task_kwargs,
)
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.plots import new_figure, save_figure


@dataclass(frozen=True)
class RunSpec:
    """What one worker trains and where it writes: the same for every seed but ``seed``."""

    env_id: str
    run: str
    algos: list[str]
    seed: int
    steps: int
    eval_every: int
    eval_tasks: int
    config: str = "zoo"
    overrides: dict[str, Any] | None = None
    out: str | None = None  # folder of the per-run JSON, rewritten after every evaluation
    checkpoints: bool = False  # save the model (and replay buffer) in out/checkpoints after every evaluation
    resume: bool = False  # continue from the latest checkpoint in out/checkpoints, if there is one
    env_kwargs: dict[str, Any] | None = None  # --env-kwargs: the train and test envs' arguments over the zoo entry's

    @property
    def partial_path(self) -> str | None:
        return None if self.out is None else os.path.join(self.out, "runs", f"{self.run}_seed{self.seed}.json")

    def checkpoint_paths(self, steps: int) -> tuple[Path, Path]:
        """The model zip and replay-buffer pickle of this run at milestone ``steps``."""
        if self.out is None:
            raise ValueError("checkpoints need an --out folder")
        stem = Path(self.out, "checkpoints", f"{self.run}_seed{self.seed}_{steps}_steps")
        return stem.with_suffix(".zip"), Path(f"{stem}_replay_buffer.pkl")

    def saved_milestones(self) -> list[int]:
        """Milestones with a complete checkpoint (the model zip; its buffer too where the algorithm has one)."""
        if self.out is None:
            return []
        prefix = f"{self.run}_seed{self.seed}_"
        found = Path(self.out, "checkpoints").glob(f"{prefix}*_steps.zip")
        return sorted(int(path.name[len(prefix) : -len("_steps.zip")]) for path in found)

    def saved_run(self) -> tuple[str, dict[str, Any]]:
        """The path and content of the run's JSON, which a resume goes on from; refused if launched otherwise."""
        path = self.partial_path
        if path is None or not os.path.exists(path):
            raise FileNotFoundError(f"{path}: a checkpoint without its run's JSON; delete the checkpoint to start afresh.")
        saved = json.loads(Path(path).read_text())
        for key in ("env_id", "config", "overrides", "eval_every", "eval_tasks", "env_kwargs"):
            if saved["spec"].get(key) != getattr(self, key):
                raise ValueError(
                    f"{path} was run with {key}={saved['spec'][key]!r}, this benchmark has {getattr(self, key)!r}: "
                    "resume a run with the arguments it was launched with (only --steps may grow)."
                )
        return path, saved


class CurveCallback(BaseCallback):
    """
    Every ``eval_every`` env steps (all training envs together), score the model for each of the run's algorithms on
    its own eval env; evaluation only calls ``predict`` with its own state, so training's env and belief are untouched.
    After each evaluation the curves so far are written to the run's JSON, so a run cut short still leaves numbers.
    Training stops at the run's budget, also mid-rollout for on-policy algorithms (whose last partial rollout is then
    not trained on), and every curve ends at the same step count.

    :param spec: the run
    :param seed: seed of the eval envs
    """

    def __init__(self, spec: RunSpec, seed: int):
        super().__init__()
        self.spec = spec
        self.steps = spec.steps
        self.eval_envs = {name: ALGOS[name].make_eval_env(spec.env_id, seed, spec.env_kwargs) for name in spec.algos}
        self.eval_every = spec.eval_every
        self.eval_tasks = spec.eval_tasks
        self.curves: dict[str, list[dict[str, Any]]] = {name: [] for name in spec.algos}
        self.eval_seconds = 0.0
        self.earlier_train_seconds = 0.0  # of the segments before a resume
        self._segment_start = time.perf_counter()
        self._segment_eval_start = 0.0
        self._next = spec.eval_every

    @property
    def train_seconds(self) -> float:
        """Seconds spent training (evaluations excluded), over every segment of a resumed run."""
        segment = time.perf_counter() - self._segment_start - (self.eval_seconds - self._segment_eval_start)
        return self.earlier_train_seconds + segment

    def start_segment(self) -> None:
        self._segment_start, self._segment_eval_start = time.perf_counter(), self.eval_seconds

    def restore(self, milestone: int) -> None:
        """The curves and times of the run's JSON, up to ``milestone`` (its latest checkpoint), to go on from there."""
        path, saved = self.spec.saved_run()
        self.curves = {
            name: [point for point in saved["curves"].get(name, []) if point["steps"] <= milestone] for name in self.spec.algos
        }
        if any(not curve or curve[-1]["steps"] != milestone for curve in self.curves.values()):
            raise ValueError(f"{path} has no evaluation of every algorithm at the checkpoint's {milestone} steps.")
        self.eval_seconds = saved.get("eval_seconds", 0.0)
        self.earlier_train_seconds = saved.get("train_seconds", 0.0)
        self._next = milestone + self.eval_every

    def record(self, model: Any, steps: int) -> None:
        """Evaluate ``model`` now and store the point under ``steps`` (the milestone, the same for every seed)."""
        start = time.perf_counter()
        for name, env in self.eval_envs.items():
            evaluation = ALGOS[name].evaluate(model, env, self.eval_tasks)
            self.curves[name].append({"steps": steps, "num_timesteps": model.num_timesteps, **evaluation.as_dict()})
        self.eval_seconds += time.perf_counter() - start
        if self.spec.checkpoints and steps > 0:
            save_checkpoint(model, self.spec, steps)
        self._write()

    def _write(self) -> None:
        path = self.spec.partial_path
        if path is None:
            return
        os.makedirs(os.path.dirname(path), exist_ok=True)
        run = {"spec": asdict(self.spec), "curves": self.curves}
        run.update(train_seconds=self.train_seconds, eval_seconds=self.eval_seconds)
        with open(path, "w") as file:
            json.dump(run, file)

    def _on_step(self) -> bool:
        while self.num_timesteps >= self._next and self._next <= self.steps:
            self.record(self.model, self._next)
            self._next += self.eval_every
        return self.num_timesteps < self.steps


def save_checkpoint(model: BaseAlgorithm, spec: RunSpec, steps: int) -> None:
    """
    The model (and its replay buffer) at milestone ``steps``, then the run's older checkpoints deleted: a crash
    mid-save leaves the previous complete one. SB3's SAC calls callbacks before storing the step's transition, so its
    buffer holds one transition fewer than ``num_timesteps`` (ELUE and PEARL store first).
    """
    model_path, buffer_path = spec.checkpoint_paths(steps)
    model_path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(model, OffPolicyAlgorithm):
        model.save_replay_buffer(buffer_path)
    model.save(model_path)  # last: a milestone counts as saved once its zip exists
    for older in spec.saved_milestones():
        if older < steps:
            for path in spec.checkpoint_paths(older):
                path.unlink(missing_ok=True)


def load_checkpoint(model: BaseAlgorithm, spec: RunSpec, steps: int) -> BaseAlgorithm:
    """The run's model at milestone ``steps``, on the freshly built ``model``'s env, with its replay buffer."""
    model_path, buffer_path = spec.checkpoint_paths(steps)
    loaded = type(model).load(model_path, env=model.get_env())
    if isinstance(loaded, OffPolicyAlgorithm):
        loaded.load_replay_buffer(buffer_path)
    return loaded


def run_training(spec: RunSpec) -> dict:
    """One training run (in a worker process) with its curve per algorithm evaluated on it."""
    th.set_num_threads(1)
    model = ALGOS[spec.run].build(spec.env_id, spec.seed, spec.config, spec.env_kwargs, **(spec.overrides or {}))
    callback = CurveCallback(spec, spec.seed + TEST_SEED_OFFSET)
    milestones = spec.saved_milestones() if spec.resume else []
    if milestones:
        model = load_checkpoint(model, spec, milestones[-1])
        callback.restore(milestones[-1])
    else:
        callback.record(model, 0)
    callback.start_segment()
    if model.num_timesteps < spec.steps:
        model.learn(spec.steps - model.num_timesteps, callback=callback, reset_num_timesteps=not milestones)
    if callback.curves[spec.algos[0]][-1]["steps"] < spec.steps:
        callback.record(model, spec.steps)
    train_seconds = callback.train_seconds
    return {
        name: {
            "seed": spec.seed,
            "run": spec.run,
            "train_seconds": train_seconds,
            "eval_seconds": callback.eval_seconds,
            "curve": [point for point in curve if point["steps"] <= spec.steps],
        }
        for name, curve in callback.curves.items()
    }


class RandomAgent:
    """Uniform random actions, for the normalised score's lower reference."""

    def __init__(self, action_space: Any, seed: int):
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        return np.stack([self.action_space.sample()]), state


def random_reference(env_id: str, eval_tasks: int, seed: int, env_kwargs: dict[str, Any] | None = None) -> list[float]:
    """Mean return per episode index of uniform random actions on the held-out tasks."""
    env = meta_test_env(env_id, seed, env_kwargs)
    return evaluate_meta(RandomAgent(env.action_space, seed), env, eval_tasks, EPISODES_PER_TASK, seed=EVAL_SEED).mean.tolist()


def _final(runs: list[dict], key: str, episode: int) -> np.ndarray:
    return np.array([run["curve"][-1][key][episode] for run in runs])


def normalised_score(value: float, random: float, oracle: float) -> float:
    """``(R - R_random) / (R_oracle - R_random)``: 0 for random actions, 1 for the Oracle, whatever the reward's sign."""
    return (value - random) / (oracle - random) if oracle != random else float("nan")


def task_arguments(env_id: str, env_kwargs: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """
    The env arguments the runs trained and were scored with: the zoo entry's ``env_kwargs`` (whatever ``--config``,
    e.g. PointGoal's 200 train goals) under ``--env-kwargs``. Recorded because they fix which held-out tasks a
    family that draws its tasks scores on: two results compare only where these agree.
    """
    return {"train": task_kwargs(env_id, env_kwargs), "held_out": held_out_task_kwargs(env_id, env_kwargs)}


def markdown_table(results: dict) -> str:
    """Final first- and third-episode return and success (mean +/- std over seeds), score against the Oracle, time."""
    algos, random = results["algos"], results["random"]
    oracle = algos.get("oracle")
    lines = [
        f"{results['env']}, {results['steps']} env steps, {len(results['seeds'])} seeds, {results['eval_tasks']} held-out "
        "tasks x 3 episodes; score = (R - R_random) / (R_oracle - R_random) on the episode's final returns.",
        f"Train env arguments {results['task_kwargs']['train']}, held-out env arguments "
        f"{results['task_kwargs']['held_out']} (the zoo entry's env_kwargs under --env-kwargs, whatever --config).",
        "",
        "| algo | first-episode return | third-episode return | success ep. 1 / ep. 3 | score ep. 1 / ep. 3 | train s |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, entry in algos.items():
        runs = entry["runs"]
        first, third = _final(runs, "mean", 0), _final(runs, "mean", 2)
        success = f"{_final(runs, 'success_rate', 0).mean():.2f} / {_final(runs, 'success_rate', 2).mean():.2f}"
        score = "n/a"
        if oracle is not None:
            scores = [
                normalised_score(values.mean(), random[e], _final(oracle["runs"], "mean", e).mean())
                for e, values in ((0, first), (2, third))
            ]
            score = f"{scores[0]:.2f} / {scores[1]:.2f}"
        seconds = np.mean([run["train_seconds"] for run in runs])
        shared = f" (the {runs[0]['run']} run)" if runs[0]["run"] != name else ""
        lines.append(
            f"| {entry['label']} | {first.mean():.2f} +/- {first.std():.2f} | {third.mean():.2f} +/- {third.std():.2f} "
            f"| {success} | {score} | {seconds:.0f}{shared} |"
        )
    return "\n".join(lines) + "\n"


def plot(results: dict, path: str | os.PathLike) -> None:
    """First- and third-episode return against env steps, mean and one std over seeds, one line per algorithm."""
    figure, axes = new_figure(2)
    for ax, (episode, title) in zip(axes, ((0, "first episode"), (2, "third episode")), strict=True):
        for entry in results["algos"].values():
            steps = np.array([point["steps"] for point in entry["runs"][0]["curve"]])
            values = np.array([[point["mean"][episode] for point in run["curve"]] for run in entry["runs"]])
            mean, std = values.mean(axis=0), values.std(axis=0)
            (line,) = ax.plot(steps, mean, label=entry["label"])
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.axhline(results["random"][episode], color="grey", linestyle=":", label="random")
        ax.set(title=title, xlabel="meta-training steps", ylabel="meta-test return")
        ax.legend(fontsize="small")
    figure.suptitle(f"{results['env']}: held-out tasks, mean and std over {len(results['seeds'])} seed(s)")
    save_figure(figure, path)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default=POINT_GOAL, help="a registered task family")
    parser.add_argument("--algos", nargs="+", default=["elue", "pearl", "rl2", "noemb", "oracle"], choices=sorted(ALGOS))
    parser.add_argument("--steps", type=int, default=30_000, help="env steps of meta-training per run")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..S-1 per algorithm")
    parser.add_argument("--jobs", type=int, default=2, help="training runs in parallel processes")
    parser.add_argument("--eval-every", type=int, default=None, help="env steps between evaluations (default: steps / 10)")
    parser.add_argument("--eval-tasks", type=int, default=10, help="held-out tasks per evaluation")
    parser.add_argument("--out", default="runs/sample_efficiency", help="folder of the three outputs")
    parser.add_argument(
        "--config",
        choices=("zoo", "defaults"),
        default="zoo",
        help="zoo: each algorithm's zoo_configs entry (PointGoal: the *_POINT_GOAL_HYPERPARAMS); defaults: every "
        "algorithm at its constructor defaults (ELUE(), PEARL(), SAC())",
    )
    parser.add_argument(
        "--elue-kwargs", type=json.loads, default=None, help="JSON dict of ELUE arguments for ELUE and its ablations"
    )
    parser.add_argument(
        "--env-kwargs",
        type=json.loads,
        default=None,
        help="JSON dict of env arguments for every algorithm's train and test envs, over the zoo entry's (e.g. "
        "'{\"num_tasks\": 50}' for all of an ML1 split, '{\"num_train_tasks\": 200}' for PointGoal)",
    )
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="RUN=JSON",
        help="constructor arguments of one training run (e.g. pearl='{\"batch_size\": 256}'); repeatable, applied last",
    )
    parser.add_argument(
        "--summarise",
        metavar="DIR",
        default=None,
        help="train nothing: write the outputs from DIR/runs/*.json (e.g. of a benchmark cut short) into DIR",
    )
    parser.add_argument("--seed-offset", type=int, default=0, help="seeds are offset..offset+S-1")
    parser.add_argument(
        "--checkpoints", action="store_true", help="save each run's model and replay buffer after every evaluation"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue each run from its latest checkpoint in --out/checkpoints (implies --checkpoints)",
    )
    args = parser.parse_args(argv)
    if args.summarise is not None:
        return summarise(args.summarise)
    eval_every = args.eval_every or max(1, args.steps // 10)

    runs: dict[str, list[str]] = {}  # training run -> the algorithms evaluated on it
    for name in dict.fromkeys(args.algos):
        runs.setdefault(ALGOS[name].run, []).append(name)
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    overrides = {run: dict(args.elue_kwargs or {}) if ALGOS[run].takes_overrides else {} for run in runs}
    for item in args.override:
        run, _, value = item.partition("=")
        if run not in runs:
            parser.error(f"--override {item!r}: {run!r} is not one of this benchmark's training runs {sorted(runs)}")
        overrides[run].update(json.loads(value))
    specs = [
        RunSpec(
            args.env,
            run,
            algos,
            seed,
            args.steps,
            eval_every,
            args.eval_tasks,
            args.config,
            overrides[run],
            args.out,
            checkpoints=args.checkpoints or args.resume,
            resume=args.resume,
            env_kwargs=args.env_kwargs,
        )
        for run, algos in runs.items()
        for seed in seeds
    ]
    for spec in specs:
        if spec.resume and spec.saved_milestones():
            spec.saved_run()  # refuse a resume with other arguments before any run is built
    start = time.perf_counter()
    # spawn: fresh workers, no forked torch / OpenMP state
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_training, spec): spec for spec in specs}
        for done, future in enumerate(as_completed(futures), start=1):
            spec = futures[future]
            future.result()  # a failed run stops the benchmark here, with its traceback
            print(f"[{done}/{len(specs)}] {spec.run} seed {spec.seed} done at {time.perf_counter() - start:.0f} s", flush=True)
        outcomes = [future.result() for future in futures]
    results: dict[str, Any] = {
        "env": args.env,
        "steps": args.steps,
        "seeds": seeds,
        "config": args.config,
        "env_kwargs": args.env_kwargs,
        "task_kwargs": task_arguments(args.env, args.env_kwargs),
        "overrides": overrides,
        "eval_every": eval_every,
        "eval_tasks": args.eval_tasks,
        "episodes_per_task": EPISODES_PER_TASK,
        "wall_seconds": time.perf_counter() - start,
        "random": random_reference(args.env, args.eval_tasks, TEST_SEED_OFFSET, args.env_kwargs),
        "algos": {
            name: {"label": ALGOS[name].label, "runs": [outcome[name] for outcome in outcomes if name in outcome]}
            for name in dict.fromkeys(args.algos)
        },
    }
    write_results(results, args.out)
    return results


def write_results(results: dict[str, Any], out: str) -> None:
    """``results.json``, ``sample_efficiency.png`` and ``results.md`` (also printed) in ``out``."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "results.json"), "w") as file:
        json.dump(results, file, indent=1)
    plot(results, os.path.join(out, "sample_efficiency.png"))
    table = markdown_table(results)
    with open(os.path.join(out, "results.md"), "w") as file:
        file.write(table)
    print(table)
    print(f"wall time {results['wall_seconds']:.0f} s; wrote results.json, sample_efficiency.png, results.md to {out}")


def summarise(out: str) -> dict[str, Any]:
    """
    The three outputs from the per-run JSONs in ``out/runs``, also for a benchmark cut short: each algorithm's curves
    are cut to the evaluations that all its seeds reached, and its table row is the last of them (train seconds are
    not known: nan). Seeds whose run wrote no JSON are missing from it.
    """
    paths = sorted(Path(out, "runs").glob("*.json"))
    if not paths:
        raise FileNotFoundError(f"{out}/runs holds no per-run JSON: nothing to summarise.")
    specs, algos = [], {}
    for path in paths:
        run = json.loads(path.read_text())
        specs.append(run["spec"])
        for name, curve in run["curves"].items():
            entry = {"seed": run["spec"]["seed"], "run": run["spec"]["run"], "train_seconds": float("nan"), "curve": curve}
            algos.setdefault(name, []).append(entry)
    for entries in algos.values():
        reached = min(len(entry["curve"]) for entry in entries)
        for entry in entries:
            entry["curve"] = entry["curve"][:reached]
    first = specs[0]
    results: dict[str, Any] = {
        "env": first["env_id"],
        "steps": min(entries[0]["curve"][-1]["steps"] for entries in algos.values()),
        "seeds": sorted({spec["seed"] for spec in specs}),
        "config": first["config"],
        "env_kwargs": first.get("env_kwargs"),
        "task_kwargs": task_arguments(first["env_id"], first.get("env_kwargs")),
        "overrides": {spec["run"]: spec["overrides"] for spec in specs},
        "eval_every": first["eval_every"],
        "eval_tasks": first["eval_tasks"],
        "episodes_per_task": EPISODES_PER_TASK,
        "wall_seconds": float("nan"),
        "random": random_reference(first["env_id"], first["eval_tasks"], TEST_SEED_OFFSET, first.get("env_kwargs")),
        "algos": {name: {"label": ALGOS[name].label, "runs": entries} for name, entries in algos.items()},
    }
    write_results(results, out)
    return results


if __name__ == "__main__":
    main()
