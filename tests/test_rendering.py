"""Rendering of the task families: rgb_array frames headless, and clear errors where a window cannot open."""

import importlib.util
import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from env_ids import NON_METAWORLD_IDS

import sb3_elue  # noqa: F401  (registers the ids)
from sb3_elue.envs import NoDisplayError
from sb3_elue.envs.metaworld import make_ml1, make_ml10
from sb3_elue.envs.mujoco import make_half_cheetah_vel
from sb3_elue.envs.point import make_point_goal


def check_frame(frame: Any, height: int = 48, width: int = 64) -> np.ndarray:
    assert isinstance(frame, np.ndarray) and frame.shape == (height, width, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a scene, not a blank frame
    return frame


def test_mujoco_frames_render_headless_without_mujoco_gl():
    """MuJoCo's default backend (glfw) aborts the process without a display: the families fall back to EGL."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    code = (
        "import gymnasium as gym, os, sb3_elue\n"
        "e = gym.make('sb3_elue/HalfCheetahVel-v0', render_mode='rgb_array', width=64, height=48, num_tasks=2)\n"
        "e.reset(seed=0)\n"
        "print(e.render().shape, os.environ['MUJOCO_GL'])"
    )
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "(48, 64, 3) egl"


@pytest.mark.parametrize("env_id", [*NON_METAWORLD_IDS, "sb3_elue/ML1-reach-v3"])
def test_rgb_array_frames(env_id):
    env = gym.make(env_id, render_mode="rgb_array", width=64, height=48, num_tasks=2, max_episode_steps=5)
    assert env.render_mode == "rgb_array" and env.metadata["render_fps"] > 0  # what video recorders read
    env.reset(seed=0)
    first = check_frame(env.render())
    if env_id.startswith("sb3_elue/ML1"):  # Meta-World's corner cameras render upside down: turned upright
        np.testing.assert_array_equal(first, env.unwrapped.env.sawyer_env.render()[::-1])
    for _ in range(3):
        env.step(env.action_space.high)
    assert not np.array_equal(check_frame(env.render()), first)  # the frame follows the state
    env.close()


def test_ml10_renders_every_env_class():
    """A class's Sawyer env is made when its first task is set, with the same rendering (ML45 works alike, 30 s)."""
    kwargs = dict(num_tasks=2, episodes_per_task=1, max_episode_steps=5, task_sampling="cycle")
    env = make_ml10(render_mode="rgb_array", width=64, height=48, **kwargs)
    frames = []
    for expected_class in ("reach-v3", "push-v3"):
        env.reset()
        assert env.env.env_name == expected_class
        frames.append(check_frame(env.render()))
    assert not np.array_equal(*frames)
    env.close()


@pytest.mark.parametrize("make", [make_point_goal, lambda: make_ml1("reach-v3"), make_half_cheetah_vel])
def test_render_without_render_mode_warns_and_gives_no_frame(make):
    env = make()
    assert env.render_mode is None
    with pytest.warns(UserWarning, match="render_mode='rgb_array'"):
        assert env.render() is None


def test_point_frames_show_the_goal():
    env = make_point_goal(split="test", num_tasks=2, render_mode="rgb_array", width=96, height=96, task_sampling="cycle")
    frames = []
    for task in (0, 1):
        env.reset(options={"task": task})
        frames.append(env.render())
    assert not np.array_equal(frames[0], frames[1])  # the same start, different goals
    env.close()


def test_unknown_render_mode_rejected():
    with pytest.raises(ValueError, match="render_mode in"):
        gym.make("sb3_elue/PointGoal-v0", render_mode="depth_array")


@pytest.fixture
def no_display(monkeypatch):
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is made on Linux only")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


@pytest.mark.parametrize(
    "env_id",
    ["sb3_elue/PointGoal-v0", "sb3_elue/ML1-reach-v3", "sb3_elue/HalfCheetahVel-v0", "sb3_elue/Walker2dRandParams-v0"],
)
def test_human_render_without_display_says_what_to_do(no_display, env_id):
    # Raised before anything is built: at once for Meta-World too.
    with pytest.raises(NoDisplayError, match=r"rgb_array.*--no-render"):
        gym.make(env_id, render_mode="human")


def test_human_render_under_an_offscreen_mujoco_backend_says_what_to_do(monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setenv("MUJOCO_GL", "egl")  # MuJoCo's window would fail in gladLoadGL
    with pytest.raises(NoDisplayError, match="MUJOCO_GL=egl renders offscreen only"):
        gym.make("sb3_elue/HopperRandParams-v0", render_mode="human")


def test_zoo_enjoy_without_no_render_fails_clearly_when_headless(no_display):
    """rl_zoo3's enjoy passes render_mode="human" unless --no-render (create_test_env(should_render=True))."""
    zoo_utils = pytest.importorskip("rl_zoo3.utils")
    with pytest.raises(NoDisplayError, match="--no-render"):
        zoo_utils.create_test_env("sb3_elue/PointGoal-v0", should_render=True, hyperparams={})


def test_point_human_render_needs_pygame(monkeypatch):
    if importlib.util.find_spec("pygame") is not None:
        pytest.skip("pygame is installed: human rendering would open a window")
    monkeypatch.setenv("DISPLAY", ":0")
    with pytest.raises(gym.error.DependencyNotInstalled, match="pip install pygame"):
        make_point_goal(render_mode="human")
