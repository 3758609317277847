"""Rollout targets for a :class:`SteerConfig`: ``n_envs`` sims, or one robot."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Iterator

from lerobot_prefpi.robots.target import GymTarget, ObsMapping, make_target
from lerobot_prefpi.steering.config import GymTargetConfig, SteerConfig

logger = logging.getLogger(__name__)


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


def make_targets(cfg: SteerConfig) -> list:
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


def make_gym_targets(g: GymTargetConfig, n: int) -> list[GymTarget]:
    """``n`` targets over gymnasium id ``g.id`` with ``g.obs_map`` applied."""
    if g.package == "gymnasium_robotics":  # registers its ids only when asked; see envs/gym_robotics.py
        from lerobot_prefpi.envs.gym_robotics import import_gymnasium_robotics

        import_gymnasium_robotics()
    elif g.package:
        import importlib

        importlib.import_module(g.package)
    return [GymTarget(g.id, task=g.task or None, fps=g.fps, obs_mapping=obs_mapping_from(g.obs_map),
                      gym_kwargs=g.kwargs) for _ in range(n)]


def max_episode_steps(target, default: int = 150) -> int:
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
def closing_all(targets: list) -> Iterator[list]:
    """``with closing_all(make_targets(cfg)) as targets:`` closes every target (envs, robots) on exit."""
    try:
        yield targets
    finally:
        for t in targets:
            t.close()
