"""``RolloutTarget``: the one interface the steering driver rolls out against.

What ``steering/rollout.py`` needs from "the world": a task string, a rate, gymnasium spaces,
reset/step in LeRobot's raw gym observation convention (``pixels`` dict, ``agent_pos``,
``environment_state``), and, per finished episode, scorer metrics and success.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

Obs = dict[str, Any]
Info = dict[str, Any]
MetricsFn = Callable[[Sequence[Info]], dict[str, float]]
SuccessFn = Callable[[Sequence[Info]], "bool | None"]


@dataclass(frozen=True)
class PathPlot:
    """How the driver's ``trajectories.png`` draws a rollout: the per-step info ``key`` holding a
    position (3,) [m], as horizontal distance from its start against height."""

    key: str  # a trajectory key, e.g. "cube_pos"
    title: str  # e.g. "cube paths"
    ylabel: str  # e.g. "cube z [m]"


@runtime_checkable
class RolloutTarget(Protocol):
    """Something the steering driver can roll a policy out on (sim or hardware).

    Besides the gym-like calls, a target says what the generic driver cannot know:
    ``default_metric`` (what a sweep reports when none is named), ``trajectory_keys`` (the per-step
    info quantities kept with each rollout for plots), ``path_plot`` (how to draw them; None = no
    trajectory plot) and ``metric_labels`` (metric name -> label with its unit, for plots; a metric
    without one is shown by its name).
    """

    task: str  # the language task string recorded in datasets
    fps: int  # control rate [Hz]
    observation_space: gym.Space  # raw gym-convention obs dict (pixels / agent_pos / environment_state)
    action_space: gym.Space
    default_metric: str
    trajectory_keys: tuple[str, ...]
    path_plot: PathPlot | None
    metric_labels: Mapping[str, str]

    def reset(self, seed: int | None = None) -> tuple[Obs, Info]:
        """Start an episode: raw obs, info. On hardware this waits for the operator to reset the scene."""
        ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, Info]:
        """Apply one action; (obs, reward, terminated, truncated, info) as in gymnasium."""
        ...

    def episode_metrics(self, infos: list[Info]) -> dict[str, float]:
        """Scorer quantities of a finished episode (``infos[0]`` is the reset info)."""
        ...

    def episode_success(self, infos: list[Info]) -> bool | None:
        """Whether the finished episode succeeded; None = no detector -> the operator marks success."""
        ...

    def render_views(self) -> dict[str, np.ndarray]:
        """What people watch of this step (recorded when the preference source wants video):
        view name -> (H, W, 3) uint8; {} when the target renders nothing."""
        ...

    def close(self) -> None: ...
