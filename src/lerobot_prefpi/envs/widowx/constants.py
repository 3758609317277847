"""Constants of the WidowX 250 cube pick-and-place task, with units.

Pure Python (no MuJoCo import): shared by the env, the scripted expert, the metrics, the
LeRobot env config and the real-robot adapter, so that joint names and units agree everywhere.

Frames: world z is up, the table top is the plane z = 0, the robot base sits at the origin
and faces +x. Lengths in metres, angles in radians, time in seconds.
"""

from __future__ import annotations

# --- robot model -------------------------------------------------------------------------------
MENAGERIE_NAME = "trossen_wx250s"  # mujoco_menagerie robot name
MENAGERIE_ENTRY = "wx250s"  # the robot-only MJCF (no floor / lights), we build the scene

# The 6 arm joints and the gripper, in action / agent_pos order.
ARM_JOINTS: tuple[str, ...] = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
GRIPPER = "gripper"
JOINT_NAMES: tuple[str, ...] = (*ARM_JOINTS, GRIPPER)
ACTION_DIM = len(JOINT_NAMES)  # 7: 6 arm joint targets [rad] + gripper opening [0, 1]

# Arm joint limits [rad] as in the Menagerie MJCF (a test checks them against the compiled model).
ARM_JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "waist": (-3.14158, 3.14158),
    "shoulder": (-1.88496, 1.98968),
    "elbow": (-2.14675, 1.6057),
    "forearm_roll": (-3.14158, 3.14158),
    "wrist_angle": (-1.74533, 2.14675),
    "wrist_rotate": (-3.14158, 3.14158),
}

# Gripper: action/observation value g in [0, 1] (0 = closed, 1 = fully open) maps linearly to the
# left finger slide [m] (the right finger mirrors it through an equality constraint).
FINGER_CLOSED = 0.015  # [m] left_finger slide when closed (joint lower limit)
FINGER_OPEN = 0.037  # [m] left_finger slide when open (joint upper limit)
# binary_gripper (sim env default, opt-in on the real arm): a command >= this opens fully, below closes.
GRIPPER_BINARY_THRESHOLD = 0.5

# Home pose [rad] (Menagerie keyframe "home") with the gripper open.
HOME_QPOS: tuple[float, ...] = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0)

# --- task ---------------------------------------------------------------------------------------
TASK = "Pick up the red cube and place it on the plate."
CONTROL_FPS = 10  # [Hz] policy / action rate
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

OBS_TYPES: tuple[str, ...] = ("state", "pixels", "pixels_agent_pos", "pixels_agent_pos_state")
CAMERAS: tuple[str, ...] = ("agentview", "wrist")
AGENT_POS_DIM = ACTION_DIM  # 6 arm joint positions [rad] + gripper opening [0, 1]
# environment_state: cube position (3) [m], cube quaternion w,x,y,z (4), plate position (3) [m]
ENV_STATE_DIM = 10
