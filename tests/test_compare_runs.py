"""benchmarks/compare_runs.py: the seed-by-seed tables of docs/benchmarks.md from sample_efficiency.py's JSONs."""

import json
import math
from pathlib import Path

import pytest
from scripts import BENCHMARKS, load_benchmark

compare_runs = load_benchmark("compare_runs")
FIGURES = BENCHMARKS.parent / "docs" / "figures"


def run_json(algo: str, seed: int, first_returns: list[float], steps: int = 1000, tasks: int = 2, **spec) -> dict:
    """A per-run JSON as sample_efficiency.py writes it, one evaluation at ``steps``; ELUE's runs also score NoBelUpdate."""

    def point(first: float) -> dict:
        return {
            "steps": steps,
            "task_ids": list(range(tasks)),
            "returns": [[first, first + 1.0, first + 2.0]] * tasks,
            "successes": [[float(first > 5.0)] * 3] * tasks,
        }

    curves = {algo: [point(first_returns[0])]}
    if algo == "elue":
        curves["nobelupdate"] = [point(first_returns[1])]
    spec = {"env_id": "sb3_elue/PointGoal-v0", "run": algo, "seed": seed, "eval_tasks": tasks, "env_kwargs": None} | spec
    return {"spec": spec, "curves": curves, "train_seconds": 1.0}


def write_run_folder(root: Path, name: str, run: dict) -> Path:
    folder = root / name
    (folder / "runs").mkdir(parents=True)
    (folder / "runs" / f"{run['spec']['run']}_seed{run['spec']['seed']}.json").write_text(json.dumps(run))
    return folder


def test_rows_and_paired_differences_seed_by_seed(tmp_path, capsys):
    folders = {
        ("elue", 0): write_run_folder(tmp_path, "elue_s0", run_json("elue", 0, [10.0, 1.0])),
        ("elue", 1): write_run_folder(tmp_path, "elue_s1", run_json("elue", 1, [6.0, 3.0])),
        ("noemb", 0): write_run_folder(tmp_path, "noemb_s0", run_json("noemb", 0, [4.0])),
        ("noemb", 1): write_run_folder(tmp_path, "noemb_s1", run_json("noemb", 1, [8.0])),
    }
    out = compare_runs.main(
        [f"{algo}={folder}" for (algo, _), folder in folders.items()]
        + ["--paired", "elue", "noemb", "--json", str(tmp_path / "figure.json")]
    )
    rows = {row["label"]: row for row in out["rows"]}
    assert set(rows) == {"elue", "elue/nobelupdate", "noemb"}  # NoBelUpdate is the ELUE runs' second curve
    elue = rows["elue"]["evaluations"][0]
    assert (elue["mean"], elue["std"], elue["success"], elue["seeds"]) == (8.0, 2.0, 1.0, 2)
    assert rows["elue/nobelupdate"]["per_seed_at_last"] == {0: 1.0, 1: 3.0}
    (pair,) = out["paired"][0]["evaluations"]
    assert pair["per_seed"] == {0: 6.0, 1: -2.0}
    assert pair["mean"] == 2.0 and pair["ahead"] == 1
    assert pair["se"] == pytest.approx(math.sqrt(32.0) / math.sqrt(2.0))
    assert "| elue - noemb | +2.00 +/- 4.00 (+0.50), 1 of 2 |" in capsys.readouterr().out

    # the figure it wrote reads back to the same tables (the trained rows; NoBelUpdate comes with the ELUE runs)
    again = compare_runs.main([str(tmp_path / "figure.json"), "--paired", "elue", "noemb"])
    assert again == out

    third = compare_runs.main([f"elue={folders['elue', 0]},{folders['elue', 1]}", "--episode", "3"])
    assert third["rows"][0]["evaluations"][0]["mean"] == 10.0  # (12 + 8) / 2: the third episode's returns


def test_runs_on_other_held_out_tasks_are_refused(tmp_path):
    elue = write_run_folder(tmp_path, "elue_s0", run_json("elue", 0, [1.0, 1.0]))
    for name, run in [
        ("more_tasks", run_json("noemb", 0, [1.0], tasks=3)),
        ("other_family", run_json("noemb", 0, [1.0], env_id="sb3_elue/PointRotation-v0")),
        ("other_draw", run_json("noemb", 0, [1.0], env_kwargs={"num_train_tasks": 40})),
    ]:
        with pytest.raises(ValueError, match="same held-out tasks"):
            compare_runs.main([str(elue), str(write_run_folder(tmp_path, name, run))])
    moved = run_json("noemb", 0, [1.0])
    moved["curves"]["noemb"][0]["task_ids"] = [5, 6]
    with pytest.raises(ValueError, match="other task ids"):
        compare_runs.main([str(elue), str(write_run_folder(tmp_path, "moved", moved))])


def test_bad_sources_say_what_is_wrong(tmp_path):
    first = write_run_folder(tmp_path, "a", run_json("noemb", 0, [1.0]))
    second = write_run_folder(tmp_path, "b", run_json("noemb", 0, [2.0]))
    with pytest.raises(ValueError, match=r"two runs of seed 0 under 'noemb'.*different labels"):
        compare_runs.main([str(first), str(second)])
    with pytest.raises(FileNotFoundError, match=r"sample_efficiency\.py --out folder"):
        compare_runs.main([str(tmp_path)])
    (tmp_path / "notes.json").write_text(json.dumps({"note": "a table"}))
    with pytest.raises(ValueError, match="neither a per-run JSON"):
        compare_runs.main([str(tmp_path / "notes.json")])
    with pytest.raises(KeyError, match="no group 'sac'"):
        compare_runs.main([f"{FIGURES / 'ml1_dial_turn_defaults.json'}:sac"])
    with pytest.raises(SystemExit):  # argparse: a paired row that no source gives
        compare_runs.main([str(first), "--paired", "noemb", "elue"])


def test_reads_the_figures_of_the_docs():
    """A grouped figure and a results.json of docs/figures, as the docs' commands give them."""
    dial = compare_runs.main([str(FIGURES / "ml1_dial_turn_defaults.json"), "--paired", "elue", "pearl"])
    assert {row["label"] for row in dial["rows"]} == {"elue", "elue/nobelupdate", "noemb", "pearl"}
    assert {e["seeds"] for e in dial["paired"][0]["evaluations"]} == {3}  # PEARL's seeds 0-2 only
    rotation = compare_runs.main([str(FIGURES / "point_rotation_defaults.json")])
    assert {"elue", "noemb", "sac"} <= {row["label"] for row in rotation["rows"]}


def test_window_averages_each_seed_over_its_evaluations(tmp_path, capsys):
    """--window FROM TO: a seed's return averaged over the evaluations inside, then over seeds and paired."""

    def run_at_1k_2k_3k(algo: str, seed: int, first: float, second: float) -> Path:
        run = run_json(algo, seed, [first, 0.0])
        run["curves"][algo].append(run_json(algo, seed, [second, 0.0], steps=2000)["curves"][algo][0])
        run["curves"][algo].append(run_json(algo, seed, [100.0, 0.0], steps=3000)["curves"][algo][0])  # outside
        return write_run_folder(tmp_path, f"{algo}_s{seed}", run)

    sources = [
        f"a={run_at_1k_2k_3k('noemb', 0, 2.0, 4.0)},{run_at_1k_2k_3k('noemb', 1, 6.0, 10.0)}",
        f"b={run_at_1k_2k_3k('sac', 0, 1.0, 1.0)},{run_at_1k_2k_3k('sac', 1, 9.0, 9.0)}",
    ]
    out = compare_runs.main([*sources, "--paired", "a", "b", "--window", "1000", "2000"])
    rows = {row["label"]: row for row in out["window"]["rows"]}
    assert rows["a"]["per_seed"] == {0: 3.0, 1: 8.0} and rows["a"]["evaluations"] == 2
    assert (rows["a"]["mean"], rows["a"]["std"]) == (5.5, 2.5)
    (pair,) = out["window"]["paired"]
    assert pair["per_seed"] == {0: 2.0, 1: -1.0} and pair["ahead"] == 1 and pair["mean"] == 0.5
    assert "| a - b, paired | +0.50 +/- 1.50 (s.e.), 1 of 2 [2] |" in capsys.readouterr().out

    with pytest.raises(ValueError, match="no evaluation from 4,000 to 5,000 steps"):
        compare_runs.main([*sources, "--window", "4000", "5000"])
    with pytest.raises(SystemExit):  # argparse: FROM after TO
        compare_runs.main([*sources, "--window", "2000", "1000"])
