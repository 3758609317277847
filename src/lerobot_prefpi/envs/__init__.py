"""Environments of lerobot-prefpi.

Importing this package (cheap: no MuJoCo, no rendering context) registers
- the gymnasium id ``lerobot_prefpi/WidowXCubePickPlace-v0`` (10 Hz, 150 steps by default);
- the LeRobot env config type ``prefpi_widowx`` (when LeRobot is installed), so that
  ``lerobot-eval --env.type=prefpi_widowx ...`` and ``lerobot-train --env.type=prefpi_widowx`` work.
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_prefpi.envs.widowx.constants import EPISODE_STEPS

WIDOWX_GYM_ID = "lerobot_prefpi/WidowXCubePickPlace-v0"

if WIDOWX_GYM_ID not in gym.registry:
    gym.register(
        id=WIDOWX_GYM_ID,
        entry_point="lerobot_prefpi.envs.widowx.env:WidowXCubePickPlaceEnv",
        max_episode_steps=EPISODE_STEPS,
    )

try:  # the LeRobot EnvConfig subclass (registers "prefpi_widowx")
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig  # noqa: F401
except ModuleNotFoundError as _e:  # pragma: no cover - LeRobot not installed: the gym env still works
    if _e.name != "lerobot" and not str(_e.name).startswith("lerobot."):
        raise
