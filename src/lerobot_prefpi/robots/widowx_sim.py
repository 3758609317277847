"""``WidowXSimRobot``: a LeRobot ``Robot`` whose "hardware" is the WidowX 250 MuJoCo sim.

It speaks exactly the WidowX 250 hardware robot's feature names and units
(``<joint>.pos``: 6 arm joints [rad] + ``gripper.pos`` opening [0, 1], cameras (H, W, 3) uint8),
so everything above the ``Robot`` API (``RobotTarget``, LeRobot's record/replay tools) can be run
end to end without hardware. ``send_action`` advances the sim by one 10 Hz control step; the
operator's scene reset is ``reset_scene(seed)``; the privileged sim state of the last step (the
env's ``info``: cube pose, grasp, success) is ``sim_info``.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig


class WidowXSimRobot(Robot):
    config_class = WidowXSimRobotConfig
    name = "prefpi_widowx_sim"

    def __init__(self, config: WidowXSimRobotConfig):
        super().__init__(config)
        self.config = config
        self.task = C.TASK
        self.fps = C.CONTROL_FPS
        self.env = None
        self._obs: dict[str, Any] = {}
        self.sim_info: dict[str, Any] = {}
        self._next_seed = config.seed

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        feats: dict[str, type | tuple] = {f"{j}.pos": float for j in C.JOINT_NAMES}
        feats.update({cam: (self.config.image_height, self.config.image_width, 3) for cam in self.config.camera_names})
        return feats

    @cached_property
    def action_features(self) -> dict[str, type]:
        return {f"{j}.pos": float for j in C.JOINT_NAMES}

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        from lerobot_prefpi.envs.widowx.env import WidowXCubePickPlaceEnv

        self.env = WidowXCubePickPlaceEnv(
            obs_type="pixels_agent_pos" if self.config.camera_names else "state",
            observation_height=self.config.image_height, observation_width=self.config.image_width,
            render_mode=None, terminate_on_success=False,
        )
        self.reset_scene(self._next_seed)

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:  # nothing to calibrate in simulation
        pass

    def configure(self) -> None:
        pass

    def reset_scene(self, seed: int | None = None) -> None:
        """The operator's job on hardware: put the cube and plate out (seeded) and the arm home."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        self._obs, self.sim_info = self.env.reset(seed=seed)

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        q = self._obs["agent_pos"]
        obs: dict[str, Any] = {f"{j}.pos": float(q[i]) for i, j in enumerate(C.JOINT_NAMES)}
        for cam in self.config.camera_names:
            obs[cam] = self._obs["pixels"][cam]
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Goal positions {``<joint>.pos``: rad (gripper: 0-1)} -> one sim control step.
        Returns the goals actually applied (clipped to the joint limits)."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise ValueError(f"action lacks {missing}; expected keys {list(self.action_features)}")
        a = np.array([float(action[k]) for k in self.action_features])
        space = self.env.action_space
        a = np.clip(a, space.low, space.high)
        if self.sim_info.get("failure_reason") or getattr(self.env, "_done", False):
            return dict(zip(self.action_features, a.tolist(), strict=True))  # frozen until the next reset
        self._obs, _, _, _, self.sim_info = self.env.step(a.astype(np.float32))
        return dict(zip(self.action_features, a.tolist(), strict=True))

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self.env.close()
        self.env = None
