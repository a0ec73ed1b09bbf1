"""A meta-test trial as a video: frames, captions, the trial evaluate_meta runs, and the file formats."""

import os

import gymnasium as gym
import numpy as np
import pytest
from tiny import PEARL_TINY, TINY

from sb3_elue import ELUE, PEARL, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.common.video import caption, record_trial_video

Image = pytest.importorskip("PIL.Image", reason="captions and GIFs are drawn with Pillow")

SIZE = dict(width=96, height=80)  # small frames keep the clips fast to draw and encode
POINT_GOAL_STEPS = 20
POINT_ROTATION_STEPS = 25


def read_mp4(path: str) -> list[np.ndarray]:
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="mp4s are written with imageio-ffmpeg")
    reader = imageio_ffmpeg.read_frames(path)
    width, height = next(reader)["size"]
    return [np.frombuffer(frame, dtype=np.uint8).reshape(height, width, 3) for frame in reader]


@pytest.fixture(scope="module")
def elue() -> ELUE:
    return ELUE("BeliefPolicy", make_meta_vec_env("sb3_elue/PointGoal-v0", split="test", seed=0), seed=0, **TINY)


def test_elue_trial_as_mp4(elue, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="mp4s are written with imageio-ffmpeg")
    path = str(tmp_path / "trial.mp4")
    trial = record_trial_video(elue, "sb3_elue/PointGoal-v0", path, task=2, n_episodes=2, seed=3, env_kwargs=SIZE)
    frames = read_mp4(path)
    assert len(frames) == 2 * (1 + POINT_GOAL_STEPS)  # a frame after each reset and each step
    assert imageio_ffmpeg.count_frames_and_secs(path)[0] == len(frames)
    assert frames[0].shape == (80, 96, 3) and frames[0].std() > 10
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 0.5  # the caption (and the point) move on
    # The trial evaluate_meta scores for task 2, with the belief carried across the two episodes
    reference = evaluate_meta(elue, make_meta_vec_env("sb3_elue/PointGoal-v0", split="test"), 3, 2, seed=3)
    np.testing.assert_allclose(trial.returns[0], reference.returns[2])
    assert trial.task_ids == [2] and trial.returns.shape == (1, 2)
    assert not [name for name in os.listdir(tmp_path) if "partial" in name]


def test_pearl_trial_as_gif_from_a_made_env(tmp_path):
    env = gym.make("sb3_elue/PointRotation-v0", split="test", render_mode="rgb_array", **SIZE)
    model = PEARL("PEARLPolicy", make_meta_vec_env("sb3_elue/PointRotation-v0", seed=0), seed=0, **PEARL_TINY)
    path = str(tmp_path / "trial.gif")
    trial = record_trial_video(model, env, path, task=1, n_episodes=2, seed=0, fps=25)
    gif = Image.open(path)
    assert gif.n_frames == 2 * (1 + POINT_ROTATION_STEPS) and gif.info["duration"] == 40
    first = np.asarray(gif.convert("RGB"))
    gif.seek(gif.n_frames - 1)
    last = np.asarray(gif.convert("RGB"))
    assert first.std() > 10 and not np.array_equal(first, last)
    np.testing.assert_allclose(trial.returns[0], evaluate_meta(model, env, 2, 2, seed=0).returns[1])


def test_caption_draws_in_the_top_left_corner():
    frame = np.full((120, 160, 3), 255, dtype=np.uint8)
    captioned = caption(frame, ["episode 1/2", "return -3.00"])
    changed = np.argwhere((captioned != frame).any(axis=2))
    assert len(changed) > 100 and changed[:, 0].max() < 60 and changed[:, 1].max() < 120
    assert (frame == 255).all()  # a new frame, the env's is left alone


def test_env_without_frames_rejected(elue, tmp_path):
    env = make_meta_vec_env("sb3_elue/PointGoal-v0", split="test")
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        record_trial_video(elue, env, str(tmp_path / "trial.mp4"))
    with pytest.raises(ValueError, match=r"\.mp4 or \.gif"):
        record_trial_video(elue, "sb3_elue/PointGoal-v0", str(tmp_path / "trial.avi"))
    with pytest.raises(ValueError, match=r"task must be in \[0, 24\)"):
        record_trial_video(elue, "sb3_elue/PointGoal-v0", str(tmp_path / "trial.mp4"), task=24)


@pytest.mark.parametrize("extension", [".mp4", ".gif"])
def test_failed_recording_leaves_no_file(tmp_path, extension):
    if extension == ".mp4":
        pytest.importorskip("imageio_ffmpeg", reason="mp4s are written with imageio-ffmpeg")

    class Failing:
        def predict(self, *args, **kwargs):
            raise RuntimeError("the policy failed")

    with pytest.raises(RuntimeError, match="the policy failed"):
        record_trial_video(Failing(), "sb3_elue/PointGoal-v0", str(tmp_path / f"trial{extension}"), env_kwargs=SIZE)
    assert os.listdir(tmp_path) == []
