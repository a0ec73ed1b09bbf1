"""sb3_elue.plots: the paper's figures from logged CSVs, and RL Zoo runs' curves (what is drawn is the data, averaged
over runs)."""

import csv

import numpy as np
import pytest
from tiny import TINY

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.evaluation import MetaEvaluation
from sb3_elue.plots import (
    main,
    plot_adaptation,
    plot_evaluations,
    plot_meta_test_episodes,
    plot_meta_training,
    plot_monitor,
    plot_trajectories,
    read_csv,
    read_monitor,
)
from sb3_elue.trajectories import TRAJECTORY_COLUMNS, record_trajectories

PNG = b"\x89PNG\r\n\x1a\n"


def write_csv(path, rows: list[dict]) -> str:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    return str(path)


def meta_eval_csv(path, first: list[float], third: list[float]) -> str:
    rows = [
        {"time/total_timesteps": 1000 * (i + 1), "eval/first_episode_return": f, "eval/third_episode_return": t}
        for i, (f, t) in enumerate(zip(first, third, strict=True))
    ]
    # An SB3 progress.csv also holds training rows, with the eval/ cells empty.
    rows.insert(1, {"time/total_timesteps": 1500, "train/q_loss": 0.5})
    return write_csv(path, rows)


def test_read_csv_keeps_numbers_and_blanks_as_nan(tmp_path):
    path = write_csv(tmp_path / "a.csv", [{"x": 1, "mode": "belgrad", "y": 2.5}, {"x": 2, "mode": "belgrad", "y": ""}])
    columns = read_csv(path)
    assert set(columns) == {"x", "y"}, "text columns are left out"
    np.testing.assert_array_equal(columns["x"], [1.0, 2.0])
    assert columns["y"][0] == 2.5 and np.isnan(columns["y"][1])


def test_meta_training_figure_draws_first_and_third_episode_means(tmp_path):
    runs = {
        "ELUE": [
            meta_eval_csv(tmp_path / "e1.csv", [-10, -5, -2], [-8, -4, -1]),
            meta_eval_csv(tmp_path / "e2.csv", [-12, -7, -4], [-6, -2, -1]),
        ],
        "PEARL": [meta_eval_csv(tmp_path / "p1.csv", [-20, -15, -12], [-9, -6, -5])],
    }
    figure = plot_meta_training(runs, tmp_path / "training.png", title="PointGoal")
    assert (tmp_path / "training.png").read_bytes()[:8] == PNG
    first, third = figure.axes
    assert first.get_title() == "first episode" and third.get_title() == "third episode"
    elue, pearl = first.get_lines()
    np.testing.assert_array_equal(elue.get_xdata(), [1000, 2000, 3000])
    np.testing.assert_array_equal(elue.get_ydata(), [-11, -6, -3])
    np.testing.assert_array_equal(pearl.get_ydata(), [-20, -15, -12])
    np.testing.assert_array_equal(third.get_lines()[0].get_ydata(), [-7, -3, -1])
    assert len(first.collections) == 1, "a std band for the label with two runs only"
    assert [t.get_text() for t in first.get_legend().get_texts()] == ["ELUE (2 runs)", "PEARL"]


def adapt_csv(path, mode: str, returns: list[float]) -> str:
    rows = [
        {
            "adapt/timesteps": 20 * (i + 1),
            "adapt/mode": mode,
            "adapt/episode_return": r,
            "adapt/episode_success": float(r > -5),
        }
        for i, r in enumerate(returns)
    ]
    return write_csv(path, rows)


def test_adaptation_figure_labels_modes_and_smooths(tmp_path):
    paths = [
        adapt_csv(tmp_path / "adapt_belgrad.csv", "belgrad", [-9, -7, -3, -1]),
        adapt_csv(tmp_path / "adapt_inference.csv", "inference", [-9, -9, -9, -9]),
    ]
    figure = plot_adaptation(paths, tmp_path / "adapt.png", window=3)
    assert (tmp_path / "adapt.png").read_bytes()[:8] == PNG
    returns, success = figure.axes
    belgrad, inference = returns.get_lines()
    assert [t.get_text() for t in returns.get_legend().get_texts()] == ["belgrad", "inference"]
    np.testing.assert_allclose(belgrad.get_ydata(), [-8, -19 / 3, -11 / 3, -2])  # moving average, shrunk at the ends
    np.testing.assert_array_equal(inference.get_ydata(), [-9] * 4)
    np.testing.assert_allclose(success.get_lines()[0].get_ydata(), [0, 1 / 3, 2 / 3, 1])  # successes 0, 0, 1, 1


def test_missing_column_is_a_clear_error(tmp_path):
    path = write_csv(tmp_path / "x.csv", [{"time/total_timesteps": 1, "eval/mean_return": 2}])
    with pytest.raises(KeyError, match="no column 'eval/first_episode_return'"):
        plot_meta_training([path])


def test_meta_test_episodes_figure(tmp_path):
    online = MetaEvaluation(np.array([[-10.0, -4.0, -3.0], [-12.0, -6.0, -5.0]]), np.zeros((2, 3)))
    prior = MetaEvaluation(np.full((2, 3), -15.0), np.zeros((2, 3)))
    figure = plot_meta_test_episodes({"ELUE": online, "NoBelUpdate": prior}, tmp_path / "meta_test.png")
    assert (tmp_path / "meta_test.png").read_bytes()[:8] == PNG
    elue, nobel = figure.axes[0].get_lines()
    np.testing.assert_array_equal(elue.get_xdata(), [1, 2, 3])
    np.testing.assert_array_equal(elue.get_ydata(), [-11, -5, -4])
    np.testing.assert_array_equal(nobel.get_ydata(), [-15, -15, -15])


def test_point_goal_trajectories_are_recorded_and_drawn(tmp_path):
    model = ELUE("BeliefPolicy", make_meta_vec_env("sb3_elue/PointGoal-v0", seed=0), seed=0, **TINY)
    env = make_meta_vec_env("sb3_elue/PointGoal-v0", split="test", seed=1)
    evaluation = record_trajectories(model, env, tmp_path / "traj.csv", n_tasks=2, episodes_per_task=5)
    assert evaluation.returns.shape == (2, 5)
    table = read_csv(tmp_path / "traj.csv")
    assert set(table) == set(TRAJECTORY_COLUMNS) and len(table["step"]) == 2 * 5 * 21  # the reset and 20 steps
    starts = table["step"] == 0
    np.testing.assert_array_equal(table["x"][starts], 0.0)  # every episode starts at the origin
    goals = env.envs[0].unwrapped.tasks
    for task in (0, 1):
        rows = table["task"] == task
        np.testing.assert_allclose(table["goal_x"][rows], goals[task][0])
    assert np.isnan(table["object_x"]).all() and np.isnan(table["z"]).all()
    # The path of each episode is its recorded positions, a step of at most 0.1 per axis.
    assert np.abs(np.diff(table["x"][(table["task"] == 0) & (table["episode"] == 1)])).max() <= 0.1 + 1e-6

    figure = plot_trajectories(tmp_path / "traj.csv", tmp_path / "traj.png", episodes=(1, 3, 5))
    assert (tmp_path / "traj.png").read_bytes()[:8] == PNG
    assert [ax.get_title() for ax in figure.axes] == ["episode 1", "episode 3", "episode 5"]
    path, start, goal = figure.axes[0].get_lines()[:3]  # task 0: its path, its start "x", its goal "*"
    first = (table["task"] == 0) & (table["episode"] == 1)
    np.testing.assert_allclose(path.get_xdata(), table["x"][first])
    assert start.get_marker() == "x" and goal.get_marker() == "*"


def test_meta_world_trajectories_hold_the_end_effector_object_and_goal(tmp_path):
    kwargs = dict(num_tasks=1, max_episode_steps=10)
    model = ELUE("BeliefPolicy", make_meta_vec_env("sb3_elue/ML1-reach-v3", seed=0, **kwargs), seed=0, **TINY)
    env = make_meta_vec_env("sb3_elue/ML1-reach-v3", split="test", seed=1, **kwargs)
    record_trajectories(model, env, tmp_path / "traj.csv", n_tasks=1, episodes_per_task=2)
    table = read_csv(tmp_path / "traj.csv")
    assert len(table["step"]) == 2 * 11
    for column in TRAJECTORY_COLUMNS:
        assert np.isfinite(table[column]).all(), column
    assert np.ptp(table["goal_x"]) == 0.0, "one task: one goal"
    figure = plot_trajectories([tmp_path / "traj.csv"], tmp_path / "traj.png")
    assert [ax.get_title() for ax in figure.axes] == ["episode 1"], "of the first, third and fifth: those present"
    figure = plot_trajectories([tmp_path / "traj.csv"], tmp_path / "traj.png", episodes=(1, 2))
    assert any(line.get_marker() == "o" for line in figure.axes[0].get_lines()), "object positions drawn"


def test_plots_command_line(tmp_path, capsys):
    adapt = adapt_csv(tmp_path / "adapt_nobelgrad.csv", "nobelgrad", [-9, -5])
    main(["adapt", adapt, f"mine={adapt}", "--out", str(tmp_path / "a.png"), "--window", "2"])
    run = meta_eval_csv(tmp_path / "m.csv", [-3, -2, -1], [-2, -1, 0])
    main(["training", f"ELUE={run}", "--out", str(tmp_path / "t.png"), "--title", "t"])
    for name in ("a.png", "t.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
    assert capsys.readouterr().out.count("wrote") == 2


def monitor_csv(path, t_start: float, episodes: list[tuple[float, int, float, bool]]) -> str:
    """An SB3 Monitor file as the zoo writes it: a JSON first line, then r, l, t and the YAML's info_keywords."""
    lines = [f'#{{"t_start": {t_start}, "env_id": "sb3_elue/PointGoal-v0"}}', "r,l,t,is_success,task_id"]
    lines += [f"{r},{length},{t},{success},{i}" for i, (r, length, t, success) in enumerate(episodes)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_read_csv_skips_the_monitor_header_and_reads_booleans(tmp_path):
    path = monitor_csv(tmp_path / "0.monitor.csv", 100.0, [(-1.5, 20, 0.5, False), (-0.5, 20, 1.0, True)])
    columns = read_csv(path)
    assert set(columns) == {"r", "l", "t", "is_success", "task_id"}
    np.testing.assert_array_equal(columns["r"], [-1.5, -0.5])
    np.testing.assert_array_equal(columns["is_success"], [0.0, 1.0])


def test_monitor_curve_merges_a_runs_envs_by_end_time(tmp_path):
    """n_envs: 2 writes 0.monitor.csv and 1.monitor.csv; episodes are taken in the order they ended (as SB3's
    load_results), the steps being the lengths summed over both envs."""
    run = tmp_path / "logs" / "elue" / "sb3_elue-PointGoal-v0_1"
    monitor_csv(run / "0.monitor.csv", 100.0, [(-4.0, 20, 1.0, False), (-2.0, 20, 3.0, True)])
    monitor_csv(run / "1.monitor.csv", 101.5, [(-3.0, 10, 0.0, False)])  # ended at 101.5, between the two above
    episodes = read_monitor(run)
    np.testing.assert_array_equal(episodes["r"], [-4.0, -3.0, -2.0])
    np.testing.assert_array_equal(episodes["timesteps"], [20, 30, 50])
    other = tmp_path / "logs" / "elue" / "sb3_elue-PointGoal-v0_2"
    monitor_csv(other / "0.monitor.csv", 0.0, [(-6.0, 20, 1.0, False), (-4.0, 20, 2.0, False), (-2.0, 10, 3.0, True)])

    figure = plot_monitor({"ELUE": [run, other]}, tmp_path / "monitor.png", window=1)
    assert (tmp_path / "monitor.png").read_bytes()[:8] == PNG
    returns, success = figure.axes
    (line,) = returns.get_lines()
    np.testing.assert_array_equal(line.get_xdata(), [20, 30, 50])  # the first run's steps
    np.testing.assert_allclose(line.get_ydata(), [-5.0, -4.0, -2.0])  # the second run interpolated at 30: -5
    assert [t.get_text() for t in returns.get_legend().get_texts()] == ["ELUE (2 runs)"]
    np.testing.assert_allclose(success.get_lines()[0].get_ydata(), [0.0, 0.0, 1.0])
    figure = plot_monitor([run, other])
    assert [line.get_label() for line in figure.axes[0].get_lines()] == [run.name, other.name], "labelled by run"


def evaluations_npz(path, successes: bool = True) -> str:
    data = {"timesteps": np.array([100, 200]), "results": np.array([[-10.0, -8.0], [-4.0, -2.0]])}
    data["ep_lengths"] = np.full((2, 2), 20)
    if successes:
        data["successes"] = np.array([[False, False], [True, False]])
    np.savez(path, **data)
    return str(path)


def test_evaluations_curve_is_the_mean_per_evaluation(tmp_path):
    (tmp_path / "run").mkdir()
    evaluations_npz(tmp_path / "run" / "evaluations.npz")
    figure = plot_evaluations([tmp_path / "run"], tmp_path / "evaluations.png")
    assert (tmp_path / "evaluations.png").read_bytes()[:8] == PNG
    returns, success = (ax.get_lines()[0] for ax in figure.axes)
    np.testing.assert_array_equal(returns.get_xdata(), [100, 200])
    np.testing.assert_array_equal(returns.get_ydata(), [-9.0, -3.0])
    np.testing.assert_array_equal(success.get_ydata(), [0.0, 0.5])
    figure = plot_evaluations([evaluations_npz(tmp_path / "no_success.npz", successes=False)])
    assert len(figure.axes) == 1, "no success panel where the env reports none"


def test_plots_command_line_reads_zoo_runs_and_says_what_is_wrong(tmp_path, capsys):
    run = tmp_path / "sb3_elue-PointGoal-v0_1"
    monitor = monitor_csv(run / "0.monitor.csv", 0.0, [(-4.0, 20, 1.0, False), (-2.0, 20, 2.0, True)])
    evaluations_npz(run / "evaluations.npz")
    main(["monitor", str(run), f"mine={monitor}", "--out", str(tmp_path / "m.png"), "--window", "2"])
    main(["evaluations", str(run), "--out", str(tmp_path / "e.png")])
    assert (tmp_path / "m.png").read_bytes()[:8] == PNG and (tmp_path / "e.png").read_bytes()[:8] == PNG
    for argv, message in (
        (["training", monitor], "SB3 Monitor file"),  # the crash of the issue: now a pointer to the right kind
        (["monitor", str(tmp_path)], "holds no *monitor.csv"),
        (["evaluations", str(tmp_path)], "evaluations.npz does not exist"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--out", str(tmp_path / "x.png")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
