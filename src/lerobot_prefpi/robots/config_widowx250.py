"""LeRobot robot config ``prefpi_widowx250``: a Trossen/Interbotix WidowX 250 6DOF (wx250s) arm.

Nine Dynamixel X servos on one bus at 1 Mbps (Interbotix's layout): waist 1, shoulder 2 with its
mirrored twin 3 (shoulder_shadow), elbow 4 with twin 5 (elbow_shadow), forearm_roll 6,
wrist_angle 7, wrist_rotate 8, gripper 9. Joint names and units match the sim's action space
(``<joint>.pos``: arm joints in radians, gripper opening in [0, 1]).

    lerobot-calibrate --robot.type=prefpi_widowx250 --robot.port=/dev/ttyDXL --robot.id=my_wx250
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

from lerobot_prefpi import widowx_spec as spec

WIDOWX250_BAUDRATE = 1_000_000


@RobotConfig.register_subclass("prefpi_widowx250")
@dataclass
class WidowX250Config(RobotConfig):
    # Serial port of the U2D2 adapter, e.g. /dev/ttyDXL (Interbotix udev rule) or /dev/ttyUSB0.
    port: str
    baudrate: int = WIDOWX250_BAUDRATE
    disable_torque_on_disconnect: bool = True
    # Safety cap [rad] on |goal - present| per arm joint and step; None disables it.
    max_relative_target: float | None = 0.35
    # PWM limit of the gripper servo (XL430 raw units, max 885): bounds the squeezing force.
    gripper_pwm_limit: int = 350
    # Gripper goal as open/close (>= 0.5 -> fully open, < 0.5 -> closed), as the sim env does by
    # default. Off by default here: teleoperated recording wants the leader's continuous gripper.
    binary_gripper: bool = False
    # Let the shadow servos follow their masters via Dynamixel's Secondary_ID (as Interbotix does).
    use_secondary_id_for_shadows: bool = True
    # LeRobot camera configs by name; a policy trained in the sim reads the sim's names (widowx_spec.CAMERAS:
    # agentview, wrist) at the size it was trained on (the sim's --env.observation_height / _width)
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    task: str = spec.TASK  # the language task the policy is prompted with (the sim's)
    max_steps: int = spec.EPISODE_STEPS  # control steps per episode (the steering driver's rollouts end there)

    def __post_init__(self):
        super().__post_init__()
        if self.baudrate != WIDOWX250_BAUDRATE:
            raise ValueError(
                f"baudrate: the WidowX 250 servos are set to {WIDOWX250_BAUDRATE} bps, got {self.baudrate}"
            )
        if self.max_relative_target is not None and self.max_relative_target <= 0:
            raise ValueError(f"max_relative_target must be > 0 rad or None, got {self.max_relative_target}")
        if not isinstance(self.task, str) or not self.task.strip():
            raise ValueError(f"task must be a non-empty language task, got {self.task!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0 < self.gripper_pwm_limit <= 885:
            raise ValueError(f"gripper_pwm_limit must be in (0, 885], got {self.gripper_pwm_limit}")
