"""Build the WidowX 250 cube pick-and-place scene with ``mujoco.MjSpec``.

The robot comes from MuJoCo Menagerie (``trossen_wx250s``) through the ``mujoco-menagerie``
package, which downloads it on first use or reads a local copy from ``MENAGERIE_ROOT``. We add a
table (top at z = 0), a 4 cm red cube on a free joint, a plate (a mocap body, moved per seed), the
``agentview`` and ``wrist`` cameras, an ``ee`` site between the finger pads, and gravity
compensation on every robot body. Shadows, reflections and MSAA are switched off: with MuJoCo's
defaults two cameras render at ~4 obs/s on a CPU (Mesa llvmpipe), without them at ~200 obs/s.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from lerobot_prefpi.envs.widowx import constants as C

ROBOT_PREFIX = "wx250s/"
EE_SITE = "ee"
CUBE_BODY = "cube"
PLATE_BODY = "plate"
LEFT_FINGER_BODY = "wx250s/left_finger_link"
RIGHT_FINGER_BODY = "wx250s/right_finger_link"
# Grasp point in the gripper_link frame [m]: midway along the finger pads (finger link at
# x = 0.066, pad spheres 0.042 further), on the gripper's centre line.
EE_SITE_POS = (0.105, 0.0, 0.0)


class MenagerieModelMissing(RuntimeError, FileNotFoundError):
    """The WidowX model can be neither found under ``MENAGERIE_ROOT`` nor downloaded (the CLIs print its
    message as one line: it says what to do)."""


def load_robot_spec() -> mujoco.MjSpec:
    """The Menagerie ``trossen_wx250s`` robot MJCF as an editable spec.

    Raises:
        MenagerieModelMissing: the model can be neither found under ``MENAGERIE_ROOT`` nor downloaded,
            with what to do about it.
    """
    import mujoco_menagerie

    root = os.environ.get("MENAGERIE_ROOT")
    try:
        return mujoco_menagerie.get(C.MENAGERIE_NAME).spec(C.MENAGERIE_ENTRY)
    except (mujoco_menagerie.MenagerieError, OSError, ValueError) as e:
        where = f"MENAGERIE_ROOT={root!r}" if root else "MENAGERIE_ROOT is not set"
        raise MenagerieModelMissing(
            f"Could not load the MuJoCo Menagerie model {C.MENAGERIE_NAME!r} ({where}): {e}. "
            f"Either set MENAGERIE_ROOT to a folder that contains {C.MENAGERIE_NAME}/{C.MENAGERIE_ENTRY}.xml "
            "(e.g. a clone of github.com/google-deepmind/mujoco_menagerie), or have internet access once "
            "so that mujoco_menagerie downloads and caches it."
        ) from e


def _look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """MuJoCo camera ``xyaxes`` for a camera at ``pos`` looking at ``target`` (same frame)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    upv = np.cross(right, fwd)
    return [*right.tolist(), *upv.tolist()]


def build_spec(max_render_size: int = 256) -> mujoco.MjSpec:
    """The whole scene as a spec (not compiled). ``max_render_size`` [px] sizes the offscreen
    buffer (all cameras are rendered side by side into it, see rendering.py)."""
    spec = load_robot_spec()
    spec.option.timestep = C.PHYSICS_TIMESTEP

    # Rendering for CPUs: no shadow map, no multisampling, plain lighting.
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = max(640, len(C.VIEWS) * max_render_size)  # cameras side by side
    spec.visual.global_.offheight = max(480, max_render_size)
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]

    for body in spec.bodies:
        if body.name.startswith(ROBOT_PREFIX):
            body.gravcomp = 1.0  # the real arm's servos hold it; the policy sees no sag
    for light in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_LIGHT):
        light.castshadow = False

    gripper = spec.body(ROBOT_PREFIX + "gripper_link")
    gripper.add_site(name=EE_SITE, pos=list(EE_SITE_POS), size=[0.005, 0, 0], rgba=[0, 1, 0, 0], group=4)
    # Wrist camera: behind and above the grasp point, looking forward/down at the fingers.
    cam_pos = (0.02, 0.0, 0.09)
    gripper.add_camera(
        name="wrist", pos=list(cam_pos), xyaxes=_look_at_xyaxes(cam_pos, (0.16, 0.0, -0.01)), fovy=75.0
    )

    world = spec.worldbody
    world.add_light(name="top", pos=[0.3, 0.0, 1.2], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                    castshadow=False, diffuse=[0.6, 0.6, 0.6])
    world.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.45, 0.5, 0.02], pos=[0.2, 0.0, -0.02],
        rgba=[0.55, 0.45, 0.35, 1.0], friction=[1.0, 0.005, 0.0001],
    )
    agent_pos = (0.62, 0.0, 0.45)
    world.add_camera(
        name="agentview", pos=list(agent_pos), xyaxes=_look_at_xyaxes(agent_pos, (0.2, 0.0, 0.05)), fovy=50.0
    )
    # Side view for people: in front of the robot at table height, looking back across the cube ->
    # plate path (along y), so the carry height is the image's vertical axis.
    side_pos = (0.78, 0.0, 0.13)
    world.add_camera(
        name="side", pos=list(side_pos), xyaxes=_look_at_xyaxes(side_pos, (0.26, 0.0, 0.11)), fovy=50.0
    )

    plate = world.add_body(name=PLATE_BODY, mocap=True, pos=[0.28, -0.12, C.PLATE_THICKNESS / 2])
    plate.add_geom(
        name="plate", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[C.PLATE_RADIUS, C.PLATE_THICKNESS / 2, 0],
        rgba=[0.92, 0.92, 0.95, 1.0], friction=[1.0, 0.005, 0.0001],
    )
    h = C.CUBE_SIZE / 2
    cube = world.add_body(name=CUBE_BODY, pos=[0.28, 0.12, h])
    cube.add_freejoint(name="cube")
    cube.add_geom(
        name="cube", type=mujoco.mjtGeom.mjGEOM_BOX, size=[h, h, h], mass=C.CUBE_MASS,
        rgba=[0.85, 0.1, 0.1, 1.0], friction=[C.CUBE_FRICTION, 0.01, 0.0005], condim=4,
    )
    return spec


def build_model(max_render_size: int = 256) -> mujoco.MjModel:
    """Compile the scene (see ``build_spec``)."""
    return build_spec(max_render_size).compile()
