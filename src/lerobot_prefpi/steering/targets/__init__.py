"""Rollout targets: what the steering driver rolls a policy out on (sim or hardware).

    RolloutTarget    the protocol (protocol.py)
    GymTarget        any gymnasium env or id, with an ObsMapping and metric/success functions (gym.py)
    WidowXSimTarget  the WidowX 250 sim with its metrics and detector (widowx.py)
    RobotTarget      a LeRobot Robot with operator reset / success hooks (robot.py)
    make_target(...) one target from an env id / LeRobot EnvConfig / robot; make_targets(cfg) the
                     driver's n_envs sims or one robot (factory.py)
"""

from lerobot_prefpi.steering.targets.factory import (
    closing_all,
    make_gym_targets,
    make_target,
    make_targets,
    max_episode_steps,
    obs_mapping_from,
)
from lerobot_prefpi.steering.targets.gym import GymTarget, ObsMapping, any_is_success, return_metrics
from lerobot_prefpi.steering.targets.protocol import RolloutTarget
from lerobot_prefpi.steering.targets.robot import RobotTarget, ask_operator_success, wait_for_operator_reset
from lerobot_prefpi.steering.targets.widowx import WidowXSimTarget

__all__ = [
    "GymTarget", "ObsMapping", "RobotTarget", "RolloutTarget", "WidowXSimTarget", "any_is_success",
    "ask_operator_success", "closing_all", "make_gym_targets", "make_target", "make_targets",
    "max_episode_steps", "obs_mapping_from", "return_metrics", "wait_for_operator_reset",
]
