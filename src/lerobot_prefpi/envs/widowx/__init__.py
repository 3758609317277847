"""WidowX 250 cube pick-and-place in MuJoCo: env, scripted expert, metrics, LeRobot env config.

Importing this package is cheap (no MuJoCo): import ``env`` / ``expert`` modules explicitly, or
build the env with ``gymnasium.make("lerobot_prefpi/WidowXCubePickPlace-v0")``.
"""

from lerobot_prefpi.envs.widowx.constants import TASK  # noqa: F401
from lerobot_prefpi.envs.widowx.metrics import METRIC_KEYS, episode_metrics  # noqa: F401
