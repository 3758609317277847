"""A LeRobot ``Robot`` as a rollout target, with the operator hooks a real run needs: a reset
between episodes (default: prompt on the terminal and wait for ENTER) and success marking when
there is no detector (default: ask y/n on the terminal). Both hooks are injectable."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any

import numpy as np
from gymnasium import spaces
from lerobot.utils.robot_utils import precise_sleep

from lerobot_prefpi.steering.targets.protocol import Info, MetricsFn, Obs, PathPlot, SuccessFn


def wait_for_operator_reset(target: RobotTarget) -> None:
    """Default reset hook: ask the operator on the terminal to reset the scene."""
    input(f"[{target.task}] Reset the scene for the next episode, then press ENTER... ")


def ask_operator_success(infos: Sequence[Info]) -> bool:
    """Default success marker: ask y/n on the terminal (repeats until it gets an answer)."""
    while True:
        answer = input("Was the episode a success? [y/n] ").strip().lower()
        if answer in ("y", "yes", "1"):
            return True
        if answer in ("n", "no", "0"):
            return False


class RobotTarget:
    """A ``RolloutTarget`` over a LeRobot ``Robot``.

    Observation: ``agent_pos`` = the ``<motor>.pos`` values of ``robot.observation_features`` in
    ``robot.action_features`` order (float32), ``pixels`` = every (H, W, 3) camera feature.
    Action: an array in ``robot.action_features`` order, sent with ``robot.send_action``.

    Args:
        robot: a LeRobot Robot (connected on first reset if needed).
        task: language task string; fps: control rate [Hz].
        max_steps: steps per episode (then ``truncated``); None = the policy/driver decides.
        reset_fn: operator hook before every episode, ``reset_fn(target)``; default: terminal prompt.
        success_fn: ``infos -> bool | None`` used by ``episode_success``; default: ask the operator
            on the terminal; None: return None (the driver / ranking UI marks success).
        metrics_fn: ``infos -> metrics``; default ``episode_time`` [s] and ``episode_length``.
        info_fn: ``robot -> dict`` merged into each step's info (e.g. privileged sim state).
        realtime: keep the loop at ``fps`` by sleeping after each ``send_action`` (hardware: True).
        disconnect_on_close: call ``robot.disconnect()`` in ``close()``.
    """

    default_metric = "episode_time"
    trajectory_keys: tuple[str, ...] = ()
    path_plot: PathPlot | None = None
    metric_labels: Mapping[str, str] = MappingProxyType({})

    def __init__(
        self,
        robot,
        *,
        task: str,
        fps: int,
        max_steps: int | None = None,
        reset_fn: Callable[[RobotTarget], None] | None = wait_for_operator_reset,
        success_fn: SuccessFn | None = ask_operator_success,
        metrics_fn: MetricsFn | None = None,
        info_fn: Callable[[Any], Info] | None = None,
        realtime: bool = True,
        disconnect_on_close: bool = True,
    ):
        if fps <= 0:
            raise ValueError(f"fps must be > 0 Hz, got {fps}")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
        self.robot, self.task, self.fps, self.max_steps = robot, task, int(fps), max_steps
        self.reset_fn, self.success_fn, self.info_fn = reset_fn, success_fn, info_fn
        self.metrics_fn = metrics_fn
        self.realtime, self.disconnect_on_close = realtime, disconnect_on_close
        self.action_keys = list(robot.action_features)
        obs_ft = robot.observation_features
        missing = [k for k in self.action_keys if k not in obs_ft]
        if missing:
            raise ValueError(f"robot.observation_features lacks the action keys {missing} needed for agent_pos")
        self.camera_keys = [k for k, v in obs_ft.items() if isinstance(v, tuple) and len(v) == 3]
        d: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (len(self.action_keys),), np.float32)
        }
        if self.camera_keys:
            d["pixels"] = spaces.Dict({k: spaces.Box(0, 255, obs_ft[k], np.uint8) for k in self.camera_keys})
        self.observation_space = spaces.Dict(d)
        self.action_space = spaces.Box(-np.inf, np.inf, (len(self.action_keys),), np.float32)
        self._steps = 0
        self._t0 = 0.0
        self._next_tick = 0.0

    def _obs(self) -> Obs:
        raw = self.robot.get_observation()
        obs: Obs = {"agent_pos": np.array([raw[k] for k in self.action_keys], np.float32)}
        if self.camera_keys:
            obs["pixels"] = {k: np.asarray(raw[k], np.uint8) for k in self.camera_keys}
        return obs

    def _info(self) -> Info:
        info: Info = {"time": self._steps / self.fps, "step": self._steps}
        if self.info_fn is not None:
            info.update(self.info_fn(self.robot))
            info["time"] = self._steps / self.fps
        return info

    def reset(self, seed: int | None = None) -> tuple[Obs, Info]:
        """Connect if needed, run the operator reset hook, return the first observation.

        ``seed`` has no meaning on hardware and is ignored here (a sim robot's reset hook may use it
        through ``self.last_seed``)."""
        self.last_seed = seed
        if not self.robot.is_connected:
            self.robot.connect()
        if self.reset_fn is not None:
            self.reset_fn(self)
        self._steps = 0
        self._t0 = time.perf_counter()
        self._next_tick = self._t0 + 1.0 / self.fps
        return self._obs(), self._info()

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, Info]:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (len(self.action_keys),):
            raise ValueError(f"action must have shape ({len(self.action_keys)},) for keys {self.action_keys}, "
                             f"got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action has non-finite values {action.tolist()}; not sent to the robot")
        self.robot.send_action({k: float(v) for k, v in zip(self.action_keys, action, strict=True)})
        if self.realtime:
            precise_sleep(self._next_tick - time.perf_counter())
            self._next_tick = max(self._next_tick + 1.0 / self.fps, time.perf_counter())
        self._steps += 1
        obs = self._obs()
        info = self._info()
        truncated = self.max_steps is not None and self._steps >= self.max_steps
        return obs, 0.0, False, truncated, info

    def episode_metrics(self, infos: list[Info]) -> dict[str, float]:
        if self.metrics_fn is not None:
            return {k: float(v) for k, v in self.metrics_fn(infos).items()}
        return {"episode_time": float(infos[-1].get("time", 0.0)), "episode_length": float(len(infos) - 1)}

    def episode_success(self, infos: list[Info]) -> bool | None:
        return None if self.success_fn is None else self.success_fn(infos)

    def render_views(self) -> dict[str, np.ndarray]:
        """What people watch: the robot's cameras are in the observations already."""
        return {}

    def close(self) -> None:
        if self.disconnect_on_close and self.robot.is_connected:
            self.robot.disconnect()
