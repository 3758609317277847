"""lerobot-prefpi: steer a pretrained LeRobot generative policy with rankings of its own rollouts.

Importing this package registers, cheaply (no torch-heavy modeling code):
- the policy config type ``prefpi`` (``lerobot_prefpi.policy.configuration_prefpi``);
- the env config type ``prefpi_widowx`` and the gym id ``lerobot_prefpi/WidowXCubePickPlace-v0``
  (``lerobot_prefpi.envs``);
- the robot config types ``prefpi_widowx250`` (real arm) and ``prefpi_widowx_sim`` (``lerobot_prefpi.robots``).

LeRobot's CLIs import it by themselves through the ``lerobot_policy_prefpi`` discovery module.
"""

from lerobot_prefpi import envs as _envs  # noqa: F401  (`prefpi_widowx` + the gym id; no MuJoCo import)
from lerobot_prefpi import robots as _robots  # noqa: F401  (robot configs `prefpi_widowx250`, `prefpi_widowx_sim`)
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig  # noqa: F401

__version__ = "0.1.0"
