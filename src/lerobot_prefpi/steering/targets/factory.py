"""Building targets: one from an env id / LeRobot env config / robot (:func:`make_target`), and a
:class:`SteerConfig`'s ``n_envs`` sims or one robot (:func:`make_targets`)."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from lerobot_prefpi.steering.targets.gym import GymTarget, ObsMapping, any_is_success
from lerobot_prefpi.steering.targets.protocol import RolloutTarget
from lerobot_prefpi.steering.targets.robot import RobotTarget
from lerobot_prefpi.steering.targets.widowx import (
    WIDOWX_DEFAULT_METRIC,
    WIDOWX_PATH_PLOT,
    WIDOWX_TRAJECTORY_KEYS,
    WidowXSimTarget,
)

if TYPE_CHECKING:
    from lerobot_prefpi.steering.config import GymTargetConfig, SteerConfig

logger = logging.getLogger(__name__)


def make_target(
    env: str | gym.Env | Any | None = None,
    *,
    robot: Any | None = None,
    **kwargs,
) -> RolloutTarget:
    """Build a RolloutTarget.

    - ``env``: a gym id, a ``gym.Env``, or a LeRobot ``EnvConfig``. The WidowX id / ``prefpi_widowx``
      config gives a ``WidowXSimTarget``; others a ``GymTarget`` (``kwargs`` go to it: task, fps,
      obs_mapping, metrics_fn, success_fn, gym_kwargs).
    - ``robot``: a LeRobot ``Robot`` or ``RobotConfig`` -> ``RobotTarget`` (``kwargs``: task, fps, ...).
      A ``WidowXSimRobot`` is wired to its sim: seeded scene reset, success detector and WidowX
      metrics from the privileged sim state, no real-time pacing.
    """
    if (env is None) == (robot is None):
        raise ValueError("make_target needs exactly one of env=... or robot=...")
    if robot is not None:
        return _make_robot_target(robot, **kwargs)
    from lerobot.envs.configs import EnvConfig

    from lerobot_prefpi.envs import WIDOWX_GYM_ID

    if isinstance(env, EnvConfig):
        if env.gym_id not in gym.registry:
            importlib.import_module(env.package_name)
        kwargs = {"fps": env.fps, **kwargs, "gym_kwargs": {**env.gym_kwargs, **kwargs.get("gym_kwargs", {})}}
        env = env.gym_id
    is_widowx = (env == WIDOWX_GYM_ID if isinstance(env, str)
                 else (env.spec is not None and env.spec.id == WIDOWX_GYM_ID))
    if is_widowx:  # keeps the WidowX metrics and detector whatever else is passed (task, fps, ...)
        return WidowXSimTarget(env if isinstance(env, gym.Env) else None, **kwargs)
    return GymTarget(env, **kwargs)


def _make_robot_target(robot: Any, **kwargs) -> RobotTarget:
    from lerobot.robots import RobotConfig, make_robot_from_config

    if isinstance(robot, RobotConfig):
        robot = make_robot_from_config(robot)
    from lerobot_prefpi.robots.widowx_sim import WidowXSimRobot

    if isinstance(robot, WidowXSimRobot):
        from lerobot_prefpi.envs.widowx.metrics import episode_metrics

        kwargs.setdefault("task", robot.task)
        kwargs.setdefault("fps", robot.fps)
        kwargs.setdefault("max_steps", robot.config.max_steps)
        kwargs.setdefault("reset_fn", lambda target: target.robot.reset_scene(target.last_seed))
        kwargs.setdefault("success_fn", any_is_success)
        kwargs.setdefault("metrics_fn", episode_metrics)
        kwargs.setdefault("info_fn", lambda r: r.sim_info)
        kwargs.setdefault("realtime", False)
    for name in ("task", "fps"):  # a robot that states them (the WidowX 250 arm does)
        if getattr(robot, name, None) is not None:
            kwargs.setdefault(name, getattr(robot, name))
    if getattr(getattr(robot, "config", None), "max_steps", None) is not None:
        kwargs.setdefault("max_steps", robot.config.max_steps)
    missing = [k for k in ("task", "fps") if k not in kwargs]
    if missing:
        raise ValueError(f"make_target(robot=...) needs {missing} (the language task and the control rate [Hz]): "
                         f"give them, or a robot with `task` and `fps` attributes")
    target = RobotTarget(robot, **kwargs)
    if isinstance(robot, WidowXSimRobot):  # its infos are the sim's
        from lerobot_prefpi.envs.widowx.metrics import METRIC_LABELS

        target.default_metric, target.trajectory_keys, target.path_plot, target.metric_labels = (
            WIDOWX_DEFAULT_METRIC, WIDOWX_TRAJECTORY_KEYS, WIDOWX_PATH_PLOT, METRIC_LABELS)
    return target


def obs_mapping_from(obs_map: dict[str, str]) -> ObsMapping | None:
    """``{"observation": "agent_pos", "desired_goal": "environment_state", "img": "pixels/front"}``."""
    if not obs_map:
        return None
    agent, env_state, pixels = [], [], {}
    for raw, dst in obs_map.items():
        if dst == "agent_pos":
            agent.append(raw)
        elif dst == "environment_state":
            env_state.append(raw)
        else:
            pixels[dst.split("/", 1)[1] if "/" in dst else raw] = raw
    return ObsMapping(agent_pos=agent or None, environment_state=env_state or None, pixels=pixels or None)


def make_targets(cfg: SteerConfig) -> list[RolloutTarget]:
    """``cfg.n_envs`` env targets (``--env.type`` / ``--gym.id``), or one robot target."""
    if cfg.robot is not None:
        if cfg.n_envs != 1:
            raise ValueError(f"`n_envs` must be 1 with a robot target (one robot), got {cfg.n_envs}.")
        return [make_target(robot=cfg.robot)]
    if cfg.env is not None:
        env = cfg.env
        if cfg.post_success_steps and getattr(env, "terminate_on_success", False):
            logger.info("env.terminate_on_success=false: rollouts record %d frames past their first success "
                        "(--post_success_steps)", cfg.post_success_steps)
            env = dataclasses.replace(env, terminate_on_success=False)
        return [make_target(env) for _ in range(cfg.n_envs)]
    return make_gym_targets(cfg.gym, cfg.n_envs)


def make_gym_targets(g: GymTargetConfig, n: int) -> list[RolloutTarget]:
    """``n`` targets over gymnasium id ``g.id`` with ``g.obs_map`` applied."""
    if g.package == "gymnasium_robotics":  # registers its ids only when asked; see envs/gym_robotics.py
        from lerobot_prefpi.envs.gym_robotics import import_gymnasium_robotics

        import_gymnasium_robotics()
    elif g.package:
        importlib.import_module(g.package)
    return [GymTarget(g.id, task=g.task or None, fps=g.fps, obs_mapping=obs_mapping_from(g.obs_map),
                      success_key=g.success_key,
                      gym_kwargs=g.kwargs) for _ in range(n)]


# Episode cap for a target that states none (a gym env without a TimeLimit, a robot without max_steps).
DEFAULT_MAX_STEPS = 150


def max_episode_steps(target: RolloutTarget, default: int = DEFAULT_MAX_STEPS) -> int:
    """The target's own episode cap (gym spec / robot max_steps), else ``default``."""
    for get in (lambda: target.env.spec.max_episode_steps, lambda: target.max_steps):
        try:
            value = get()
        except AttributeError:
            continue
        if value:
            return int(value)
    return default


@contextlib.contextmanager
def closing_all(targets: list[RolloutTarget]) -> Iterator[list[RolloutTarget]]:
    """``with closing_all(make_targets(cfg)) as targets:`` closes every target (envs, robots) on exit."""
    try:
        yield targets
    finally:
        for t in targets:
            t.close()
