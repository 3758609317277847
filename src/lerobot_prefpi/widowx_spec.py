"""The WidowX 250 arm's facts, with units: joint names and order, limits, gripper range, home pose,
control rate. Pure Python: the MuJoCo sim (``envs/widowx``) and the real arm (``robots/widowx250``)
both import it, so joint names and units agree everywhere and the arm never depends on the sim.

Angles in radians, lengths in metres, rates in hertz.
"""

from __future__ import annotations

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

CONTROL_FPS = 10  # [Hz] policy / action rate

# The observation contract the sim and the real arm share (a policy trained on one acts on the other): the task
# string, the camera names (LeRobot features observation.images.<name>, (H, W, 3) uint8 at the configured size),
# the joint state in JOINT_NAMES order and units (observation.state), and the episode length.
TASK = "Pick up the red cube and place it on the plate."
CAMERAS: tuple[str, ...] = ("agentview", "wrist")  # the policy's cameras: a front view and the wrist camera
EPISODE_STEPS = 150  # [control steps] per episode: 15 s at 10 Hz
