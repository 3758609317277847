"""Offscreen rendering of the scene's cameras, tuned for CPUs.

``MUJOCO_GL`` must be chosen before MuJoCo creates a GL context; we default it to ``egl`` (Mesa
llvmpipe works headless) unless the user set it. Shadows, reflections and the skybox are turned off
in the scene flags on top of the model's ``shadowsize = 0`` / ``offsamples = 0`` (see scene.py).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402


class CameraRenderer:
    """Renders named cameras at one size.

    Args:
        model: compiled scene; its offscreen buffer must be at least ``width`` x ``height``.
        height, width: image size [px].
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        self.height, self.width = height, width
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self._renderer.scene.flags
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            flags[flag] = 0
        self._option = mujoco.MjvOption()

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """One RGB frame (height, width, 3) uint8 from ``camera``."""
        self._renderer.update_scene(data, camera=camera, scene_option=self._option)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
