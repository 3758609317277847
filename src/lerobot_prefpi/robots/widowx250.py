"""``WidowX250``: the real WidowX 250 6DOF arm as a LeRobot ``Robot`` on LeRobot's DynamixelMotorsBus.

Units and names are the sim's: ``<joint>.pos`` for the 6 arm joints in radians and ``gripper.pos``
as opening in [0, 1]. Conversion (Interbotix convention, homing offset 0): ``rad = (ticks - 2048)
* 2 pi / 4096``. The bus is read and written raw (``normalize=False``) because LeRobot's DEGREES
mode puts 0 at the middle of the calibrated range, which is not the joint zero for asymmetric
limits; the calibration still lives in LeRobot's ``MotorCalibration`` (position limits = the sim's
joint limits in ticks; the gripper's range is recorded from the operator).

Shadow servos (3 = shoulder_shadow, 4 -> 5 = elbow_shadow) are mounted mirrored: ``configure()``
sets their Drive_Mode to reverse and their Secondary_ID to the master's ID, so one Goal_Position
written to the master moves both (what Interbotix's driver does). We therefore write goals to the
7 primary servos only. See docs/robots.md for what was verified without hardware (everything up to
the serial bus, against a simulated Dynamixel bus) and what was not.
"""

from __future__ import annotations

import logging
import math
from functools import cached_property
from typing import Any

import numpy as np
from lerobot.cameras import make_cameras_from_configs
from lerobot.motors import Motor, MotorCalibration, MotorNormMode
from lerobot.motors.dynamixel import DynamixelMotorsBus, OperatingMode
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_prefpi import widowx_spec as spec
from lerobot_prefpi.robots.config_widowx250 import WidowX250Config

logger = logging.getLogger(__name__)

TICKS_PER_REV = 4096
CENTER_TICKS = 2048  # 0 rad
# name -> (servo id, Dynamixel model); Interbotix wx250s: 7 x XM430-W350, 2 x XL430-W250.
MOTORS: dict[str, tuple[int, str]] = {
    "waist": (1, "xm430-w350"),
    "shoulder": (2, "xm430-w350"),
    "shoulder_shadow": (3, "xm430-w350"),
    "elbow": (4, "xm430-w350"),
    "elbow_shadow": (5, "xm430-w350"),
    "forearm_roll": (6, "xm430-w350"),
    "wrist_angle": (7, "xm430-w350"),
    "wrist_rotate": (8, "xl430-w250"),
    "gripper": (9, "xl430-w250"),
}
SHADOWS: dict[str, str] = {"shoulder_shadow": "shoulder", "elbow_shadow": "elbow"}
PRIMARY: tuple[str, ...] = spec.JOINT_NAMES  # the 7 servos we command and read


def rad_to_ticks(rad: float) -> int:
    """Joint angle [rad] -> Dynamixel position [ticks] (0 rad = 2048)."""
    return int(round(CENTER_TICKS + rad * TICKS_PER_REV / (2 * math.pi)))


def ticks_to_rad(ticks: float) -> float:
    """Dynamixel position [ticks] -> joint angle [rad]."""
    return (float(ticks) - CENTER_TICKS) * 2 * math.pi / TICKS_PER_REV


def arm_calibration() -> dict[str, MotorCalibration]:
    """Factory calibration of the arm servos: homing offset 0, position limits = the sim's joint
    limits (shadows: their master's), shadows in reverse drive mode."""
    cal = {}
    for name, (id_, _) in MOTORS.items():
        if name == "gripper":
            continue
        joint = SHADOWS.get(name, name)
        lo, hi = spec.ARM_JOINT_LIMITS[joint]
        cal[name] = MotorCalibration(id=id_, drive_mode=int(name in SHADOWS), homing_offset=0,
                                     range_min=max(0, rad_to_ticks(lo)),
                                     range_max=min(TICKS_PER_REV - 1, rad_to_ticks(hi)))
    return cal


class WidowX250(Robot):
    """WidowX 250 6DOF on its Dynamixel bus; see the module docstring."""

    config_class = WidowX250Config
    name = "prefpi_widowx250"

    def __init__(self, config: WidowX250Config):
        super().__init__(config)
        self.config = config
        motors = {
            name: Motor(id_, model, MotorNormMode.RANGE_0_100 if name == "gripper" else MotorNormMode.DEGREES)
            for name, (id_, model) in MOTORS.items()
        }
        self.bus = DynamixelMotorsBus(port=config.port, motors=motors, calibration=self.calibration)
        self.cameras = make_cameras_from_configs(config.cameras)
        self.task, self.fps = config.task, spec.CONTROL_FPS  # what the steering driver's target needs

    # --- features ------------------------------------------------------------------------------
    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        feats: dict[str, type | tuple] = {f"{j}.pos": float for j in PRIMARY}
        for cam, cfg in self.config.cameras.items():
            feats[cam] = (cfg.height, cfg.width, 3)
        return feats

    @cached_property
    def action_features(self) -> dict[str, type]:
        return {f"{j}.pos": float for j in PRIMARY}

    # --- connection & setup --------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self.bus.is_connected and all(cam.is_connected for cam in self.cameras.values())

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        try:
            self.bus.connect()  # pings all 9 servos and checks their model numbers
        except Exception:
            if self.bus.port_handler.is_open:  # a failed handshake leaves the port open
                self.bus.port_handler.closePort()
            raise
        if self.bus.get_baudrate() != self.config.baudrate:
            self.bus.set_baudrate(self.config.baudrate)
        if not self.is_calibrated and calibrate:
            logger.info("No or mismatching calibration for %s: calibrating", self)
            self.calibrate()
        for cam in self.cameras.values():
            cam.connect()
        self.configure()
        logger.info("%s connected", self)

    @property
    def is_calibrated(self) -> bool:
        return bool(self.calibration) and self.bus.is_calibrated

    def calibrate(self) -> None:
        """Write the arm's factory calibration and record the gripper's range from the operator.

        With a calibration file for this ``id``, ENTER writes it to the servos instead."""
        self.bus.disable_torque()
        if self.calibration:
            answer = input(f"Press ENTER to write the calibration file of id={self.id} to the servos, "
                           "or type 'c' and ENTER to calibrate again: ")
            if answer.strip().lower() != "c":
                self.bus.write_calibration(self.calibration)
                return
        cal = arm_calibration()
        self.bus.write("Homing_Offset", "gripper", 0)
        input("Gripper: move the fingers to fully CLOSED, then press ENTER...")
        closed = int(self.bus.read("Present_Position", "gripper", normalize=False))
        input("Gripper: move the fingers to fully OPEN, then press ENTER...")
        opened = int(self.bus.read("Present_Position", "gripper", normalize=False))
        if abs(opened - closed) < 50:
            raise RuntimeError(f"gripper range too small: closed={closed}, open={opened} ticks; calibrate again")
        cal["gripper"] = MotorCalibration(id=MOTORS["gripper"][0], drive_mode=int(opened < closed),
                                          homing_offset=0, range_min=min(closed, opened),
                                          range_max=max(closed, opened))
        self.calibration = cal
        self.bus.write_calibration(cal)
        self._save_calibration()
        logger.info("Calibration saved to %s", self.calibration_fpath)

    def configure(self) -> None:
        with self.bus.torque_disabled():
            self.bus.configure_motors()  # Return_Delay_Time = 0
            for name in MOTORS:
                self.bus.write("Operating_Mode", name, OperatingMode.POSITION.value)
            for shadow, master in SHADOWS.items():
                self.bus.write("Drive_Mode", shadow, 1)  # mirrored mounting
                if self.config.use_secondary_id_for_shadows:
                    self.bus.write("Secondary_ID", shadow, MOTORS[master][0])
            self.bus.write("PWM_Limit", "gripper", self.config.gripper_pwm_limit)

    # --- I/O -----------------------------------------------------------------------------------
    def _gripper_range(self) -> tuple[int, int, bool]:
        cal = self.calibration.get("gripper")
        if cal is None:
            raise RuntimeError(f"{self} has no gripper calibration; run `lerobot-calibrate` first")
        return cal.range_min, cal.range_max, bool(cal.drive_mode)  # drive_mode 1: open = range_min

    def _from_ticks(self, ticks: dict[str, float]) -> dict[str, float]:
        out = {f"{j}.pos": ticks_to_rad(ticks[j]) for j in spec.ARM_JOINTS}
        lo, hi, open_is_min = self._gripper_range()
        g = (ticks["gripper"] - lo) / (hi - lo)
        out["gripper.pos"] = float(1.0 - g if open_is_min else g)
        return out

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        ticks = self.bus.sync_read("Present_Position", list(PRIMARY), normalize=False)
        obs: dict[str, Any] = self._from_ticks(ticks)
        for cam_key, cam in self.cameras.items():
            obs[cam_key] = cam.read_latest()
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Goal positions {``<joint>.pos``: rad, ``gripper.pos``: opening 0-1} -> the 7 primary servos.

        Goals are clipped to the joint limits and, with ``max_relative_target``, to within that many
        radians of the present position. Returns the goals actually sent, in the same units."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise ValueError(f"action lacks {missing}; expected keys {list(self.action_features)}")
        goal = {k: float(action[k]) for k in self.action_features}
        bad = [k for k, v in goal.items() if not math.isfinite(v)]
        if bad:
            raise ValueError(f"non-finite goal for {bad}; nothing was sent")
        for j in spec.ARM_JOINTS:
            lo, hi = spec.ARM_JOINT_LIMITS[j]
            goal[f"{j}.pos"] = float(np.clip(goal[f"{j}.pos"], lo, hi))
        goal["gripper.pos"] = float(np.clip(goal["gripper.pos"], 0.0, 1.0))
        if self.config.binary_gripper:
            goal["gripper.pos"] = float(goal["gripper.pos"] >= spec.GRIPPER_BINARY_THRESHOLD)
        if self.config.max_relative_target is not None:
            present = self._from_ticks(self.bus.sync_read("Present_Position", list(PRIMARY), normalize=False))
            cap = self.config.max_relative_target
            for j in spec.ARM_JOINTS:
                k = f"{j}.pos"
                goal[k] = float(np.clip(goal[k], present[k] - cap, present[k] + cap))
        lo, hi, open_is_min = self._gripper_range()
        g = goal["gripper.pos"]
        ticks = {j: rad_to_ticks(goal[f"{j}.pos"]) for j in spec.ARM_JOINTS}
        ticks["gripper"] = int(round(lo + (1.0 - g if open_is_min else g) * (hi - lo)))
        self.bus.sync_write("Goal_Position", ticks, normalize=False)
        return goal

    def shadow_mismatch(self) -> dict[str, float]:
        """|shadow - master| present position [rad] for each mirrored pair (a wiring/config check)."""
        t = self.bus.sync_read("Present_Position", list(MOTORS), normalize=False)
        return {s: abs(ticks_to_rad(t[s]) - ticks_to_rad(t[m])) for s, m in SHADOWS.items()}

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self.bus.disconnect(self.config.disable_torque_on_disconnect)
        for cam in self.cameras.values():
            cam.disconnect()
        logger.info("%s disconnected", self)
