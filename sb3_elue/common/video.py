"""
A meta-test trial as a video: the episodes of one held-out task in a row, the belief carried across them exactly
as :func:`sb3_elue.common.evaluation.evaluate_meta` carries it (the trial is run by ``evaluate_meta`` itself), each
frame captioned with the episode, the step and the running return.

``.mp4`` is written with imageio-ffmpeg (the encoder moviepy, and so SB3's ``VecVideoRecorder``, uses), frame by frame;
``.gif`` with Pillow. Frames come from the env's ``render()`` with ``render_mode="rgb_array"``, headless (MuJoCo and
Meta-World need ``MUJOCO_GL=egl`` or ``osmesa`` where there is no display).
"""

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_elue.common.evaluation import BeliefMode, MetaEvaluation, evaluate_meta, single_env, trial_seed
from sb3_elue.envs.vec_env import make_registered_env, unwrap_meta_env

VIDEO_FORMATS = (".mp4", ".gif")
DEFAULT_FPS = 30  # for envs that do not give their render_fps
GIF_MIN_FRAME_MS = 20  # viewers show GIF frames shorter than 2/100 s for 1/10 s: faster envs play slower in a GIF


def _import_pillow():
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError as error:
        raise ImportError("Captions and GIFs need Pillow: pip install pillow") from error
    return Image, ImageDraw, ImageFont


def caption(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """
    ``frame`` with ``lines`` of white text on a black box in its top-left corner.

    :param frame: an ``H x W x 3`` uint8 frame
    :param lines: the text, one entry a line
    :return: a new frame
    """
    Image, ImageDraw, ImageFont = _import_pillow()
    image = Image.fromarray(frame)
    size = max(8, min(frame.shape[0] // 24, frame.shape[1] // 20))  # about 20 characters a line fit
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size only
        font = ImageFont.load_default()
    draw = ImageDraw.Draw(image)
    text = "\n".join(lines)
    margin = max(2, size // 4)
    left, top, right, bottom = draw.multiline_textbbox((2 * margin, 2 * margin), text, font=font)
    draw.rectangle((left - margin, top - margin, right + margin, bottom + margin), fill=(0, 0, 0))
    draw.multiline_text((2 * margin, 2 * margin), text, fill=(255, 255, 255), font=font)
    return np.asarray(image)


def _even(frame: np.ndarray) -> np.ndarray:
    """``frame`` padded by edge pixels to even sides: H.264 in yuv420p needs them."""
    pad = ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0))
    return np.pad(frame, pad, mode="edge") if any(p[1] for p in pad) else frame


@contextmanager
def _mp4_writer(path: str, fps: float) -> Iterator[Callable[[np.ndarray], None]]:
    try:
        import imageio_ffmpeg
    except ImportError as error:
        raise ImportError(
            "Writing an .mp4 needs imageio-ffmpeg (it comes with moviepy, which SB3's VecVideoRecorder uses): "
            "pip install imageio-ffmpeg, or give a .gif path."
        ) from error
    encoder = None

    def write(frame: np.ndarray) -> None:
        nonlocal encoder
        frame = _even(frame)
        if encoder is None:  # the frame size is known at the first frame
            size = (frame.shape[1], frame.shape[0])
            encoder = imageio_ffmpeg.write_frames(path, size, fps=fps, macro_block_size=2, ffmpeg_log_level="error")
            encoder.send(None)
        encoder.send(np.ascontiguousarray(frame).tobytes())

    try:
        yield write
    finally:
        if encoder is not None:
            encoder.close()


@contextmanager
def _gif_writer(path: str, fps: float) -> Iterator[Callable[[np.ndarray], None]]:
    Image, _, _ = _import_pillow()
    images: list[Any] = []
    yield lambda frame: images.append(Image.fromarray(frame))
    if images:
        duration = max(GIF_MIN_FRAME_MS, round(1000.0 / fps))
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0)


@contextmanager
def video_writer(path: str, fps: float) -> Iterator[Callable[[np.ndarray], None]]:
    """
    A function that appends an ``H x W x 3`` uint8 frame to the video at ``path`` (``.mp4`` or ``.gif``). The video
    is written to a temporary file and renamed when the block ends without an error, so a failed recording never
    leaves a truncated video behind.

    :param path: the video file
    :param fps: frames per second
    """
    stem, extension = os.path.splitext(path)
    extension = extension.lower()
    if extension not in VIDEO_FORMATS:
        raise ValueError(f"Videos are written as {' or '.join(VIDEO_FORMATS)}, got {path!r}.")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}.")
    partial = f"{stem}.partial{extension}"  # the extension tells ffmpeg the container
    writer = _mp4_writer if extension == ".mp4" else _gif_writer
    try:
        with writer(partial, fps) as write:
            yield write
        os.replace(partial, path)
    finally:
        if os.path.exists(partial):
            os.remove(partial)


class _TrialRecorder(gym.Wrapper):
    """
    Hands every frame (after each reset and step) to ``write``, captioned. ``evaluate_meta`` scores tasks 0 to
    n - 1 of a split; this wrapper makes task index 0 of its trial the split's task ``task``, so that one call of
    ``evaluate_meta(n_tasks=1)`` runs the trial of that task.
    """

    def __init__(self, env: gym.Env, task: int, n_episodes: int, write: Callable[[np.ndarray], None], captions: bool):
        super().__init__(env)
        self._task, self._n_episodes, self._write, self._captions = task, n_episodes, write, captions
        self._task_id = unwrap_meta_env(env).task_ids[task]
        self._episode, self._step, self._return = 0, 0, 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options is not None and "task" in options:
            options = {**options, "task": self._task}
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode, self._step, self._return = int(info["episode_in_task"]), 0, 0.0
        self._record()
        return obs, info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        self._return += float(reward)
        self._record()
        return obs, reward, terminated, truncated, info

    def _record(self) -> None:
        frame = self.env.render()
        if not (isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8):
            raise TypeError(
                f"env.render() returned {type(frame).__name__} {getattr(frame, 'shape', '')}, not an H x W x 3 uint8 "
                "frame: make the env with render_mode='rgb_array'."
            )
        if self._captions:
            frame = caption(
                frame,
                [
                    f"task {self._task_id}, episode {self._episode + 1}/{self._n_episodes}",
                    f"step {self._step}, return {self._return:.2f}",
                ],
            )
        self._write(frame)


def _recording_env(env: str | gym.Env | VecEnv, env_kwargs: dict[str, Any] | None) -> tuple[gym.Env, bool]:
    """The gym env to record and whether it was made here (and is closed here)."""
    if not isinstance(env, str):
        if env_kwargs:
            raise ValueError("env_kwargs apply when the env is given as an id; this env is already made.")
        gym_env = single_env(env)
        if gym_env.render_mode != "rgb_array":
            raise ValueError(
                f"Recording needs an env made with render_mode='rgb_array', this one has {gym_env.render_mode!r}: "
                "make it with gym.make(id, render_mode='rgb_array', ...), or pass the id and env_kwargs."
            )
        return gym_env, False
    kwargs = {"split": "test", **(env_kwargs or {})}
    if kwargs.setdefault("render_mode", "rgb_array") != "rgb_array":
        raise ValueError(f"Recording renders with render_mode='rgb_array'; env_kwargs ask for {kwargs['render_mode']!r}.")
    return make_registered_env(env, kwargs), True


def record_trial_video(
    model: Any,
    env: str | gym.Env | VecEnv,
    path: str,
    task: int = 0,
    n_episodes: int = 3,
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    deterministic: bool = True,
    belief: BeliefMode = "online",
    fps: float | None = None,
    captions: bool = True,
) -> MetaEvaluation:
    """
    Record one meta-test trial, ``n_episodes`` episodes in a row on task ``task`` with the belief carried across
    them, as a video: one frame after each reset and each step (``n_episodes * (1 + episode length)`` frames), each
    captioned with the task id, the episode, the step and the running return. The trial is the one
    ``evaluate_meta(model, env, episodes_per_task=n_episodes, seed=seed, deterministic=..., belief=...)`` runs on
    that task, with the same start states and the same returns.

    :param model: an ELUE or PEARL model (anything with ``predict(obs, state, episode_start, deterministic)``)
    :param env: a registered id (made here, on the test split unless ``env_kwargs`` give a split, with
        ``render_mode="rgb_array"``), or an env made with ``render_mode="rgb_array"`` (a MetaTaskEnv, possibly
        wrapped, or a DummyVecEnv of one)
    :param path: the video file, ``.mp4`` or ``.gif``
    :param task: index of the task in the env's split
    :param n_episodes: episodes in the trial
    :param seed: the trial starts with ``reset(seed=seed + task)``, as in ``evaluate_meta`` (None: the env's stream)
    :param env_kwargs: keyword arguments of the env's factory, when ``env`` is an id (e.g. ``width``, ``height``,
        ``num_tasks``, Meta-World's ``camera_name``)
    :param deterministic: deterministic actions
    :param belief: "online" (updated from observations) or "prior" (NoBelUpdate)
    :param fps: frames per second (default: the env's ``render_fps``)
    :param captions: draw the caption on the frames
    :return: the trial's returns and successes, shaped [1, n_episodes], with the task's global id
    """
    gym_env, made_here = _recording_env(env, env_kwargs)
    try:
        meta = unwrap_meta_env(gym_env)
        if not 0 <= task < len(meta.tasks):
            raise ValueError(f"task must be in [0, {len(meta.tasks)}) for this split, got {task}.")
        if n_episodes < 1:
            raise ValueError(f"n_episodes must be >= 1, got {n_episodes}.")
        fps = fps or gym_env.metadata.get("render_fps") or DEFAULT_FPS
        with video_writer(path, fps) as write:
            recorder = _TrialRecorder(gym_env, task, n_episodes, write, captions)
            trial = evaluate_meta(
                model,
                recorder,
                n_tasks=1,
                episodes_per_task=n_episodes,
                deterministic=deterministic,
                belief=belief,
                seed=trial_seed(seed, task),
            )
        return MetaEvaluation(trial.returns, trial.successes, [meta.task_ids[task]])
    finally:
        if made_here:
            gym_env.close()
