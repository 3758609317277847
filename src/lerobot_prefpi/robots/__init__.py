"""Robots and rollout targets of lerobot-prefpi.

Importing this package is cheap (configs and the RolloutTarget interface only): it registers the
LeRobot robot configs ``prefpi_widowx250`` (real arm, Dynamixel bus) and ``prefpi_widowx_sim``
(the MuJoCo sim behind the Robot API). The Robot classes live in ``widowx250`` / ``widowx_sim``
and are found by LeRobot's ``make_robot_from_config`` by naming convention.
"""

from lerobot_prefpi.robots.config_widowx250 import WidowX250Config  # noqa: F401
from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig  # noqa: F401
from lerobot_prefpi.robots.target import (  # noqa: F401
    GymTarget,
    ObsMapping,
    RobotTarget,
    RolloutTarget,
    WidowXSimTarget,
    make_target,
)
