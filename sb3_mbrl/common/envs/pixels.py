"""
Pixel observations for any env that renders ``rgb_array`` frames (classic control, Box2D, MuJoCo): the frame is the
observation, resized to a small square (World Models' 64 x 64, https://arxiv.org/abs/1803.10122).

Gymnasium's ``AddRenderObservation(render_only=True)`` makes the rendered frame the observation;
``ResizeObservation`` would resize it but needs OpenCV, so :class:`PixelObservation` resizes with Pillow (area
averaging, which keeps thin lines such as CartPole's pole visible), can crop the render first (small objects on a
large background, such as CartPole's cart, otherwise cover a few pixels of the 64 x 64 frame) and adds an optional
grayscale channel.
Classic-control rendering needs pygame (``pip install "gymnasium[classic-control]"``); both come with
``pip install "sb3-mbrl[pixels]"``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import AddRenderObservation


class PixelObservation(gym.ObservationWrapper):
    """
    The env's rendered frame as its observation: ``(size, size, 3)`` uint8 (``(size, size, 1)`` with
    ``grayscale=True``). The env must be made with ``render_mode="rgb_array"``.

    A single frame hides velocities (CartPole's pole angle is seen, not its rate): a recurrent agent (World Models'
    MDN-RNN) or a frame stack (``gymnasium.wrappers.FrameStackObservation``) recovers them.

    :param env: the env, made with ``render_mode="rgb_array"``
    :param size: the side of the square observation (or ``(height, width)``)
    :param grayscale: average the colour channels into one
    :param crop: ``(top, bottom, left, right)`` pixel bounds of the rendered frame to keep before resizing (numpy
        slicing: ``frame[top:bottom, left:right]``), e.g. ``(150, 330, 150, 450)`` for the middle of CartPole-v1's
        400 x 600 render, where the cart and pole cover about 180 instead of 36 pixels of a 64 x 64 frame (World
        Models' VAE does not learn CartPole's whole render: benchmarks/README.md). Default: the whole frame.
    """

    def __init__(
        self,
        env: gym.Env,
        size: int | tuple[int, int] = 64,
        grayscale: bool = False,
        crop: tuple[int, int, int, int] | None = None,
    ) -> None:
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"PixelObservation observes the rendered frames, but the env's render_mode is {env.render_mode!r}: "
                'make it with gymnasium.make(env_id, render_mode="rgb_array")'
            )
        try:
            from PIL import Image
        except ImportError as err:  # pragma: no cover - Pillow comes with matplotlib and the pixels extra
            raise ImportError('PixelObservation resizes with Pillow: pip install "sb3-mbrl[pixels]" (or pillow)') from err
        self._image = Image
        super().__init__(AddRenderObservation(env, render_only=True))
        height, width = (size, size) if isinstance(size, int) else size
        if height < 1 or width < 1:
            raise ValueError(f"PixelObservation needs a positive size, got {size!r}")
        self.size, self.grayscale = (int(height), int(width)), bool(grayscale)
        self.crop: tuple[int, int, int, int] | None = None
        if crop is not None:
            bounds = tuple(int(b) for b in crop)
            if len(bounds) != 4 or bounds[0] < 0 or bounds[2] < 0 or bounds[1] <= bounds[0] or bounds[3] <= bounds[2]:
                raise ValueError(
                    f"PixelObservation's crop is (top, bottom, left, right) with 0 <= top < bottom and 0 <= left < right "
                    f"(pixels of the render), got {crop!r}"
                )
            self.crop = bounds  # type: ignore[assignment]
        self.observation_space = spaces.Box(0, 255, (self.size[0], self.size[1], 1 if grayscale else 3), np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        frame = np.asarray(observation, dtype=np.uint8)
        if frame.ndim == 2:
            frame = frame[..., None].repeat(3, axis=-1)
        if self.crop is not None:
            top, bottom, left, right = self.crop
            if bottom > frame.shape[0] or right > frame.shape[1]:
                raise ValueError(
                    f"PixelObservation's crop {self.crop} (top, bottom, left, right) reaches outside the rendered "
                    f"{frame.shape[0]} x {frame.shape[1]} frame: pass bounds within it"
                )
            frame = frame[top:bottom, left:right]
        image = self._image.fromarray(frame[..., :3]).resize((self.size[1], self.size[0]), self._image.Resampling.BOX)
        out = np.asarray(image, dtype=np.uint8)
        if self.grayscale:
            out = out.mean(axis=-1, keepdims=True).round().astype(np.uint8)
        return out


def make_pixel_env(
    env_id: str,
    size: int | tuple[int, int] = 64,
    grayscale: bool = False,
    crop: tuple[int, int, int, int] | None = None,
    **kwargs: Any,
) -> gym.Env:
    """
    ``PixelObservation(gymnasium.make(env_id, render_mode="rgb_array", **kwargs), size, grayscale, crop)``: e.g.
    ``make_pixel_env("CartPole-v1")``, or ``make_vec_env(make_pixel_env, env_kwargs=dict(env_id="CartPole-v1"))``.

    :param env_id: the Gymnasium id
    :param size: the side of the square observation (or ``(height, width)``)
    :param grayscale: one channel instead of three
    :param crop: ``(top, bottom, left, right)`` pixel bounds of the render to keep before resizing (default: all)
    :param kwargs: further arguments of ``gymnasium.make``
    """
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    return PixelObservation(env, size=size, grayscale=grayscale, crop=crop)


#: registered pixel versions of classic-control tasks (64 x 64 RGB frames, :func:`make_pixel_env`), for rl-zoo3 entries
PIXEL_ENV_IDS = {"sb3_mbrl/PendulumPixels-v1": "Pendulum-v1", "sb3_mbrl/CartPolePixels-v1": "CartPole-v1"}


def register_pixel_envs() -> None:
    """Register ``sb3_mbrl/PendulumPixels-v1`` and ``sb3_mbrl/CartPolePixels-v1``: ``make_pixel_env(env_id, 64)`` of
    the classic-control task, its time limit included; idempotent."""
    for env_id, base_id in PIXEL_ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="sb3_mbrl.common.envs.pixels:make_pixel_env", kwargs=dict(env_id=base_id))
