"""benchmarks/task_visibility.py: which families show the task in the first state."""

import pytest
from scripts import load_benchmark


@pytest.mark.parametrize(
    ("env_id", "shown"),
    [("sb3_elue/ML1-window-open-v3", True), ("sb3_elue/ML1-reach-v3", False), ("sb3_elue/PointGoal-v0", False)],
)
def test_window_open_shows_its_goal_where_reach_and_point_goal_hide_it(env_id: str, shown: bool) -> None:
    benchmark = load_benchmark("task_visibility")
    states, tasks = benchmark.first_states_and_tasks(env_id, None, "train")
    shares = benchmark.unexplained_share(states, tasks)
    assert shares, "the goal varies across tasks in each of these families"
    if shown:  # the goal is the window's position plus a fixed offset
        assert max(shares.values()) < 1e-6
    else:
        assert min(shares.values()) > 0.8


def test_too_few_tasks_for_the_varying_state_is_refused() -> None:
    benchmark = load_benchmark("task_visibility")
    states, tasks = benchmark.first_states_and_tasks("sb3_elue/ML1-reach-v3", 4, "train")
    with pytest.raises(ValueError, match="larger --num-tasks"):
        benchmark.unexplained_share(states, tasks)
