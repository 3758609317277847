"""The WidowX 250 sim as a rollout target: the gym env with the WidowX scorer metrics and detector."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_prefpi.envs.widowx.metrics import METRIC_LABELS
from lerobot_prefpi.steering.targets.gym import GymTarget, any_is_success
from lerobot_prefpi.steering.targets.protocol import MetricsFn, PathPlot, SuccessFn

# What the WidowX sim (and the sim behind the Robot API) reports per step, kept for plots.
WIDOWX_TRAJECTORY_KEYS = ("cube_pos", "ee_pos", "cube_height", "grasped", "time")
WIDOWX_PATH_PLOT = PathPlot(key="cube_pos", title="cube paths", ylabel="cube z [m]")
WIDOWX_DEFAULT_METRIC = "max_height_grasped"


class WidowXSimTarget(GymTarget):
    """The WidowX 250 sim (``lerobot_prefpi/WidowXCubePickPlace-v0``) with the WidowX scorer metrics
    (``lerobot_prefpi.envs.widowx.metrics.episode_metrics``) and its success detector.

    ``env_kwargs`` (and ``gym_kwargs``) go to ``gym.make`` (obs_type, observation_height/width,
    control_mode, max_episode_steps, ...); or pass a ready ``env``. ``task``, ``fps`` and the metric
    / success functions may be replaced as on any :class:`GymTarget`.
    """

    default_metric = WIDOWX_DEFAULT_METRIC
    trajectory_keys = WIDOWX_TRAJECTORY_KEYS
    path_plot = WIDOWX_PATH_PLOT
    metric_labels = METRIC_LABELS

    def __init__(self, env: gym.Env | None = None, *, gym_kwargs: dict[str, Any] | None = None,
                 metrics_fn: MetricsFn | None = None, success_fn: SuccessFn | None = None, **kwargs):
        import lerobot_prefpi.envs  # noqa: F401  (registers the gym id)
        from lerobot_prefpi.envs import WIDOWX_GYM_ID
        from lerobot_prefpi.envs.widowx.metrics import episode_metrics

        target_kw = {k: kwargs.pop(k) for k in ("task", "fps", "obs_mapping") if k in kwargs}
        super().__init__(env if env is not None else WIDOWX_GYM_ID, metrics_fn=metrics_fn or episode_metrics,
                         success_fn=success_fn or any_is_success,
                         gym_kwargs=None if env is not None else {**(gym_kwargs or {}), **kwargs}, **target_kw)

    def render_views(self) -> dict[str, np.ndarray]:
        """Each view people watch (the env's ``render_views``): view -> (H, W, 3) uint8."""
        return self.env.unwrapped.render_view_frames() or {}
