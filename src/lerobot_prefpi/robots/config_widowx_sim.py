"""LeRobot robot config ``prefpi_widowx_sim``: the WidowX 250 MuJoCo sim behind LeRobot's ``Robot`` API."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots.config import RobotConfig

from lerobot_prefpi.envs.widowx import constants as C


@RobotConfig.register_subclass("prefpi_widowx_sim")
@dataclass
class WidowXSimRobotConfig(RobotConfig):
    # rendered sim cameras ("cameras" would clash with RobotConfig's dict of real camera configs)
    camera_names: list[str] = field(default_factory=lambda: list(C.CAMERAS))  # [] = joints only
    image_height: int = 96  # [px]
    image_width: int = 96
    max_steps: int = C.EPISODE_STEPS  # control steps per episode (RobotTarget truncates there)
    seed: int | None = None  # scene seed of the first reset_scene() without an explicit seed

    def __post_init__(self):
        super().__post_init__()
        unknown = [c for c in self.camera_names if c not in C.CAMERAS]
        if unknown:
            raise ValueError(f"camera_names must be a subset of {list(C.CAMERAS)}, got {self.camera_names}")
        for name in ("image_height", "image_width", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
