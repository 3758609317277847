"""``RolloutTarget``: the one interface the steering driver rolls out against.

What ``steering/rollout.py`` needs from "the world": a task string, a rate, gymnasium spaces,
reset/step in LeRobot's raw gym observation convention (``pixels`` dict, ``agent_pos``,
``environment_state``), and, per finished episode, scorer metrics and success.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

Obs = dict[str, Any]
Info = dict[str, Any]
MetricsFn = Callable[[Sequence[Info]], dict[str, float]]
SuccessFn = Callable[[Sequence[Info]], "bool | None"]


@runtime_checkable
class RolloutTarget(Protocol):
    """Something the steering driver can roll a policy out on (sim or hardware)."""

    task: str  # the language task string recorded in datasets
    fps: int  # control rate [Hz]
    observation_space: gym.Space  # raw gym-convention obs dict (pixels / agent_pos / environment_state)
    action_space: gym.Space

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

    def close(self) -> None: ...
