"""LeRobot ``Robot`` classes and their configs for the WidowX 250.

Importing this package is cheap (the configs only): it registers the LeRobot robot configs
``prefpi_widowx250`` (:class:`WidowX250Config`, the real arm on a Dynamixel bus) and
``prefpi_widowx_sim`` (:class:`WidowXSimRobotConfig`, the MuJoCo sim behind the Robot API). The Robot
classes live in ``widowx250`` / ``widowx_sim`` and are found by LeRobot's ``make_robot_from_config``
by naming convention. Rolling a policy out on a robot is the driver's job:
:class:`lerobot_prefpi.steering.targets.RobotTarget`.
"""

from lerobot_prefpi.robots.config_widowx250 import WidowX250Config
from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig

__all__ = ["WidowX250Config", "WidowXSimRobotConfig"]
