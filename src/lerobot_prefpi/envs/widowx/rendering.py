"""Offscreen rendering of several cameras per observation, tuned for CPUs (Mesa llvmpipe).

- The GL backend is chosen here from ``MUJOCO_GL`` (default ``egl``) when the renderer is built,
  not when MuJoCo happens to be imported, so importing ``mujoco`` first does not break rendering.
- All cameras of one observation are rendered side by side into one offscreen framebuffer and read
  back with a single ``mjr_readPixels``: on llvmpipe the read is a pipeline sync, so one read per
  observation instead of one per camera saves ~1 ms an observation.
- Mesa llvmpipe renders these small images fastest single-threaded (measured ~1.5x at 96-128 px on
  2 cores) and parallel envs then scale across cores, so ``LP_NUM_THREADS`` defaults to 1 here
  (set it before the first renderer is built to override; it has no effect on GPU drivers).
- Shadows, reflections and the skybox are off (with ``shadowsize = 0`` / ``offsamples = 0`` in the
  model, see scene.py): with MuJoCo's defaults two cameras render at ~4 obs/s on a CPU.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

GL_BACKENDS = ("egl", "osmesa", "glfw")


def _gl_context_class():
    os.environ.setdefault("LP_NUM_THREADS", "1")  # read by Mesa when it creates the first context
    backend = os.environ.get("MUJOCO_GL", "egl").lower().strip() or "egl"
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        raise ValueError(f"MUJOCO_GL must be one of {GL_BACKENDS} for offscreen rendering, got {backend!r}")
    return GLContext


class CameraRenderer:
    """Renders the named ``cameras`` at ``height`` x ``width`` [px] in one pass.

    The model's offscreen buffer (``vis.global_.offwidth/offheight``) must hold
    ``len(cameras) * width`` x ``height`` pixels (scene.build_model sizes it).
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, cameras: tuple[str, ...]):
        self.height, self.width, self.cameras = height, width, tuple(cameras)
        need = (len(self.cameras) * width, height)
        have = (model.vis.global_.offwidth, model.vis.global_.offheight)
        if need[0] > have[0] or need[1] > have[1]:
            raise ValueError(f"offscreen buffer {have} px is smaller than the {need} px the cameras need; "
                             "build the model with a larger max_render_size")
        self._cam_ids = []
        for name in self.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"camera {name!r} is not in the model")
            self._cam_ids.append(cid)
        self._model = model
        self._gl = _gl_context_class()(have[0], have[1])
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._scene.flags[flag] = 0
        self._option = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._buf = np.empty((height, len(self.cameras) * width, 3), np.uint8)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{camera: (height, width, 3) uint8} for the current state."""
        self._gl.make_current()
        for k, cid in enumerate(self._cam_ids):
            self._cam.fixedcamid = cid
            mujoco.mjv_updateScene(self._model, data, self._option, self._pert, self._cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(mujoco.MjrRect(k * self.width, 0, self.width, self.height), self._scene, self._ctx)
        mujoco.mjr_readPixels(self._buf, None, mujoco.MjrRect(0, 0, self._buf.shape[1], self.height), self._ctx)
        img = self._buf[::-1]  # OpenGL rows start at the bottom
        return {name: np.ascontiguousarray(img[:, k * self.width:(k + 1) * self.width])
                for k, name in enumerate(self.cameras)}

    def close(self) -> None:
        if self._gl is not None:
            self._ctx.free()
            self._gl.free()
            self._gl = None
