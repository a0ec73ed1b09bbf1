"""benchmarks/task_visibility.py: which families show the task in the first state."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark():
    spec = importlib.util.spec_from_file_location("task_visibility", ROOT / "benchmarks" / "task_visibility.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("env_id", "shown"),
    [("sb3_elue/ML1-window-open-v3", True), ("sb3_elue/ML1-reach-v3", False), ("sb3_elue/PointGoal-v0", False)],
)
def test_window_open_shows_its_goal_where_reach_and_point_goal_hide_it(env_id: str, shown: bool) -> None:
    benchmark = load_benchmark()
    states, tasks = benchmark.first_states_and_tasks(env_id, None, "train")
    shares = benchmark.unexplained_share(states, tasks)
    assert shares, "the goal varies across tasks in each of these families"
    if shown:  # the goal is the window's position plus a fixed offset
        assert max(shares.values()) < 1e-6
    else:
        assert min(shares.values()) > 0.8


def test_too_few_tasks_for_the_varying_state_is_refused() -> None:
    benchmark = load_benchmark()
    states, tasks = benchmark.first_states_and_tasks("sb3_elue/ML1-reach-v3", 4, "train")
    with pytest.raises(ValueError, match="larger --num-tasks"):
        benchmark.unexplained_share(states, tasks)
