"""
Rendering shared by the task families: the render modes they take, the check that ``"human"`` can open a window,
and the numpy drawing the point robot's frames are made of.

``render_mode="rgb_array"`` makes ``env.render()`` return an ``H x W x 3`` uint8 frame (headless: MuJoCo and
Meta-World render offscreen, with ``MUJOCO_GL=egl`` or ``osmesa`` where there is no display). ``"human"`` opens a
window (rl_zoo3's ``enjoy`` asks for it unless given ``--no-render``); where no display is found it fails at
construction with an error that says what to do instead, not at the first frame deep in a GL library.
"""

import importlib.util
import itertools
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np

RENDER_MODES = ("rgb_array", "human")
DEFAULT_SIZE = 480  # pixels, gymnasium's MuJoCo default
# MuJoCo's OpenGL backends that render offscreen only: its window viewer (GLFW) fails under them (gladLoadGL error).
OFFSCREEN_GL_BACKENDS = ("egl", "osmesa")


class NoDisplayError(RuntimeError):
    """``render_mode="human"`` asked for where no window can be opened."""


def display_available() -> bool:
    """Whether a window can be opened: on Linux, an X11 or Wayland display is set; other systems always have one."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_render_mode(render_mode: str | None, family: str, mujoco: bool = False) -> str | None:
    """
    ``render_mode`` if this machine can serve it, else an error that says how to fix it.

    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param family: the task family, for the message
    :param mujoco: the family renders with MuJoCo (its window needs an on-screen OpenGL backend)
    :return: ``render_mode``
    """
    if render_mode is None:
        return None
    if render_mode not in RENDER_MODES:
        raise ValueError(f"{family} renders with render_mode in {RENDER_MODES} (or None), got {render_mode!r}.")
    if render_mode != "human":
        if mujoco and "MUJOCO_GL" not in os.environ and not display_available():
            # MuJoCo's default backend (glfw) needs a display and aborts the process without one; EGL renders
            # offscreen on any machine with a GPU driver or Mesa. An explicit MUJOCO_GL is left as the user set it.
            os.environ["MUJOCO_GL"] = "egl"
        return render_mode
    instead = (
        "use render_mode='rgb_array' (env.render() returns frames; sb3_elue.common.video.record_trial_video writes a "
        "meta-test trial as a video), or run rl_zoo3's enjoy with --no-render"
    )
    if not display_available():
        raise NoDisplayError(
            f"{family}: render_mode='human' opens a window, but no display was found (DISPLAY and WAYLAND_DISPLAY "
            f"are unset). On a headless machine {instead}."
        )
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if mujoco and backend in OFFSCREEN_GL_BACKENDS:
        raise NoDisplayError(
            f"{family}: render_mode='human' opens MuJoCo's window, but MUJOCO_GL={backend} renders offscreen only. "
            f"Unset MUJOCO_GL (or set MUJOCO_GL=glfw) for a window, or {instead}."
        )
    return render_mode


def check_size(width: int, height: int) -> None:
    """Frames are at least one pixel each way."""
    if width < 1 or height < 1:
        raise ValueError(f"Frames need width and height >= 1, got width={width}, height={height}.")


def render_settings(render_mode: str | None, width: int, height: int, family: str) -> dict[str, Any]:
    """
    The rendering arguments of a MuJoCo env (gymnasium's or Meta-World's), checked before anything slow is built.

    :param render_mode: None, ``"rgb_array"`` or ``"human"``
    :param width: frame width, pixels
    :param height: frame height, pixels
    :param family: the task family, for error messages
    """
    check_render_mode(render_mode, family, mujoco=True)
    check_size(width, height)
    return dict(render_mode=render_mode, width=width, height=height)


def human_rendering(env: gym.Env) -> gym.Env:
    """
    ``env`` (made with ``render_mode="rgb_array"``) shown in a window by gymnasium's ``HumanRendering``, for the
    families that draw their own frames. It needs pygame; asked for here so that a missing one fails at
    construction.
    """
    if importlib.util.find_spec("pygame") is None:
        raise gym.error.DependencyNotInstalled(
            "render_mode='human' of the point-robot families shows frames with pygame, which is not installed: "
            "pip install pygame (or render with render_mode='rgb_array')."
        )
    return gym.wrappers.HumanRendering(env)


class Canvas:
    """
    An RGB frame onto which world coordinates are drawn: ``extent`` is the half-width of the square of the plane
    that is shown, centred on the origin, y up.

    :param width: frame width, pixels
    :param height: frame height, pixels
    :param extent: the frame shows [-extent, extent] on its shorter axis
    :param background: RGB background colour
    """

    def __init__(self, width: int, height: int, extent: float, background: tuple[int, int, int] = (255, 255, 255)):
        check_size(width, height)
        self.pixels = np.empty((height, width, 3), dtype=np.uint8)
        self.pixels[:] = background
        self._scale = min(width, height) / (2.0 * extent)  # pixels per world unit
        self._centre = np.array([width / 2.0, height / 2.0])
        # Pixel centres, once per frame: every disc is a distance test on this grid.
        self._rows, self._cols = np.mgrid[0:height, 0:width] + 0.5

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(column, row) of world points ``xy`` (shape (..., 2))."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([self._centre[0] + self._scale * xy[..., 0], self._centre[1] - self._scale * xy[..., 1]], -1)

    def disc(self, centre: np.ndarray, radius: float, colour: tuple[int, int, int], min_pixels: float = 1.5) -> None:
        """A filled disc of world ``radius`` (at least ``min_pixels``) around world point ``centre``."""
        col, row = self.to_pixels(centre)
        r = max(radius * self._scale, min_pixels)
        self.pixels[(self._cols - col) ** 2 + (self._rows - row) ** 2 <= r * r] = colour

    def ring(self, centre: np.ndarray, radius: float, colour: tuple[int, int, int], thickness: float = 1.0) -> None:
        """A circle outline of world ``radius`` around world point ``centre``."""
        col, row = self.to_pixels(centre)
        distance = np.sqrt((self._cols - col) ** 2 + (self._rows - row) ** 2)
        self.pixels[np.abs(distance - radius * self._scale) <= thickness / 2.0 + 0.5] = colour

    def polyline(self, points: np.ndarray, colour: tuple[int, int, int]) -> None:
        """Segments through world ``points`` (shape (n, 2)), one dot per pixel of length."""
        pixels = self.to_pixels(points)
        height, width = self.pixels.shape[:2]
        for start, end in itertools.pairwise(pixels):
            n = int(np.ceil(np.abs(end - start).max())) + 1
            cols, rows = np.linspace(start, end, n).T.astype(int)
            inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
            self.pixels[rows[inside], cols[inside]] = colour
