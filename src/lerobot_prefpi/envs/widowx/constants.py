"""Constants of the WidowX 250 cube pick-and-place task, with units.

Pure Python (no MuJoCo import): shared by the env, the scripted expert, the metrics and the
LeRobot env config. The arm's own facts come from :mod:`lerobot_prefpi.widowx_spec`, which the real
arm imports too.

Frames: world z is up, the table top is the plane z = 0, the robot base sits at the origin
and faces +x. Lengths in metres, angles in radians, time in seconds.
"""

from __future__ import annotations

# --- robot model -------------------------------------------------------------------------------
MENAGERIE_NAME = "trossen_wx250s"  # mujoco_menagerie robot name
MENAGERIE_ENTRY = "wx250s"  # the robot-only MJCF (no floor / lights), we build the scene

# The arm itself (joints, limits, gripper, home pose, control rate): lerobot_prefpi.widowx_spec.
from lerobot_prefpi.widowx_spec import (  # noqa: E402, F401
    ACTION_DIM,
    ARM_JOINT_LIMITS,
    ARM_JOINTS,
    CAMERAS,
    CONTROL_FPS,
    EPISODE_STEPS,
    FINGER_CLOSED,
    FINGER_OPEN,
    GRIPPER,
    GRIPPER_BINARY_THRESHOLD,
    HOME_QPOS,
    JOINT_NAMES,
    TASK,
)

# --- task (its string, the cameras and the episode length: widowx_spec, the observation contract) ---------------
PHYSICS_TIMESTEP = 0.002  # [s] MuJoCo timestep -> 50 substeps per control step at 10 Hz

CUBE_SIZE = 0.04  # [m] edge length
CUBE_MASS = 0.05  # [kg]
CUBE_FRICTION = 1.0  # sliding friction coefficient (>= 0.3 or the ~2.8 N grip slips)
PLATE_RADIUS = 0.07  # [m]
PLATE_THICKNESS = 0.01  # [m]

# Workspace where cube and plate are sampled (robot frame, metres).
WORKSPACE_X = (0.22, 0.34)
WORKSPACE_Y_ABS = (0.07, 0.17)  # |y|; cube and plate are drawn on opposite sides of the x axis
CUBE_YAW_RANGE = (-0.6, 0.6)  # [rad]

# Success: the cube rests on the plate and is released.
SUCCESS_XY_MARGIN = 0.01  # [m] cube centre within PLATE_RADIUS - margin of the plate centre
SUCCESS_Z_TOL = 0.012  # [m] cube bottom within this of the plate top
SUCCESS_MAX_SPEED = 0.05  # [m/s] cube linear speed
FALLEN_Z = -0.05  # [m] cube centre below this: it left the table -> failure

CONTROL_MODES: tuple[str, ...] = ("joint", "ee_delta")  # 7 absolute joint targets | 5-D [dx, dy, dz, dyaw, g]

# obs_type -> the observation keys it has (LeRobot's gym convention)
OBS_KEYS: dict[str, tuple[str, ...]] = {
    "state": ("agent_pos", "environment_state"),
    "pixels": ("pixels",),
    "pixels_agent_pos": ("pixels", "agent_pos"),
    "pixels_agent_pos_state": ("pixels", "agent_pos", "environment_state"),
}
OBS_TYPES: tuple[str, ...] = tuple(OBS_KEYS)
# Views for people (render(), the ranking page, eval videos): "side" looks across the transport path
# at table height, so carry height reads directly; "agentview" is the elevated front view.
VIEWS: tuple[str, ...] = ("side", "agentview", "wrist")
RENDER_VIEWS: tuple[str, ...] = ("side", "agentview")  # render()'s default
AGENT_POS_DIM = ACTION_DIM  # 6 arm joint positions [rad] + gripper opening [0, 1]
# environment_state: cube position (3) [m], cube quaternion w,x,y,z (4), plate position (3) [m]
ENV_STATE_DIM = 10
