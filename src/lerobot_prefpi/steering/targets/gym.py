"""Any gymnasium env as a rollout target, with an optional observation mapping (e.g. the goal-dict
observations of Gymnasium-Robotics Fetch) and metric / success functions."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_prefpi.steering.targets.protocol import Info, MetricsFn, Obs, PathPlot, SuccessFn


@dataclass
class ObsMapping:
    """Rename a raw env observation into LeRobot's convention.

    Each field names the raw key (for Dict observations) that becomes ``agent_pos``,
    ``environment_state`` or a ``pixels`` camera; several raw keys for one target are concatenated
    (in order). Example for Gymnasium-Robotics Fetch:
    ``ObsMapping(agent_pos=["observation"], environment_state=["desired_goal"])``.
    A non-dict observation (a Box) is taken as ``agent_pos`` when ``agent_pos`` is ``["*"]``.
    """

    agent_pos: list[str] | None = None
    environment_state: list[str] | None = None
    pixels: dict[str, str] | None = None  # camera name -> raw key

    def __post_init__(self):
        if not (self.agent_pos or self.environment_state or self.pixels):
            raise ValueError("ObsMapping needs at least one of agent_pos, environment_state, pixels; got none")

    def __call__(self, obs: Any) -> Obs:
        out: Obs = {}
        if self.agent_pos:
            out["agent_pos"] = self._concat(obs, self.agent_pos, "agent_pos")
        if self.environment_state:
            out["environment_state"] = self._concat(obs, self.environment_state, "environment_state")
        if self.pixels:
            out["pixels"] = {cam: np.asarray(_get(obs, key, f"pixels.{cam}")) for cam, key in self.pixels.items()}
        return out

    @staticmethod
    def _concat(obs: Any, keys: list[str], target: str) -> np.ndarray:
        if keys == ["*"]:
            return np.asarray(obs, dtype=np.float32).reshape(-1)
        return np.concatenate([np.asarray(_get(obs, k, target), np.float32).reshape(-1) for k in keys])

    def space(self, raw: gym.Space) -> spaces.Dict:
        """The mapped observation space for raw space ``raw``."""
        sample = self(raw.sample())
        d: dict[str, spaces.Space] = {}
        for key in ("agent_pos", "environment_state"):
            if key in sample:
                d[key] = spaces.Box(-np.inf, np.inf, sample[key].shape, np.float32)
        if "pixels" in sample:
            d["pixels"] = spaces.Dict({cam: raw[key] for cam, key in (self.pixels or {}).items()})
        return spaces.Dict(d)


def _get(obs: Any, key: str, target: str):
    if not isinstance(obs, Mapping) or key not in obs:
        have = sorted(obs) if isinstance(obs, Mapping) else type(obs).__name__
        raise KeyError(f"observation mapping for {target!r} expects raw key {key!r}; the observation has {have}")
    return obs[key]


def return_metrics(infos: Sequence[Info]) -> dict[str, float]:
    """Default metrics for any env: ``return`` (sum of rewards), ``episode_length`` (steps),
    ``success`` (1/0 when the env reports ``is_success``, else absent)."""
    rewards = [float(i.get("reward", 0.0)) for i in infos[1:]]
    out = {"return": float(np.sum(rewards)), "episode_length": float(len(rewards))}
    if any("is_success" in i for i in infos):
        out["success"] = float(any(bool(i.get("is_success", False)) for i in infos))
    return out


def any_is_success(infos: Sequence[Info]) -> bool | None:
    """True if any step's info says ``is_success``; None when no step reports it (no detector)."""
    flags = [bool(i["is_success"]) for i in infos if "is_success" in i]
    return any(flags) if flags else None


class GymTarget:
    """A ``RolloutTarget`` over a gymnasium env.

    Args:
        env: a ``gym.Env`` or a registered gym id (made with ``gym_kwargs``).
        task: language task; default the env's ``task_description`` / ``task`` attribute, else its id.
        fps: control rate [Hz]; default ``env.metadata["render_fps"]``.
        obs_mapping: ``ObsMapping`` or callable raw_obs -> LeRobot-convention obs; None = unchanged
            (the env already speaks the convention).
        metrics_fn: ``infos -> {name: float}``; default ``return_metrics``.
        success_fn: ``infos -> bool | None``; default ``any_is_success``.
        gym_kwargs: passed to ``gym.make`` when ``env`` is an id.
        success_key: the ``info`` key holding per-step success when the env does not call it
            ``is_success`` (LeRobot's and Gymnasium-Robotics' name); its value is copied there.

    Each step's info gets ``reward`` (the step's reward) and ``time`` [s] (steps / fps) added when
    the env does not provide them, so metric functions can use them.
    """

    default_metric = "return"
    trajectory_keys: tuple[str, ...] = ()
    path_plot: PathPlot | None = None
    metric_labels: Mapping[str, str] = MappingProxyType({})

    def __init__(
        self,
        env: gym.Env | str,
        *,
        task: str | None = None,
        fps: int | None = None,
        obs_mapping: ObsMapping | Callable[[Any], Obs] | None = None,
        metrics_fn: MetricsFn | None = None,
        success_fn: SuccessFn | None = None,
        gym_kwargs: dict[str, Any] | None = None,
        success_key: str = "is_success",
    ):
        self.success_key = success_key
        self.env = gym.make(env, **(gym_kwargs or {})) if isinstance(env, str) else env
        if task is None:
            for attr in ("task_description", "task"):
                try:
                    task = self.env.get_wrapper_attr(attr)
                    break
                except AttributeError:
                    continue
        if not isinstance(task, str) or not task:
            spec = getattr(self.env, "spec", None)
            task = spec.id if spec is not None else type(self.env.unwrapped).__name__
        self.task = task
        fps = fps if fps is not None else self.env.metadata.get("render_fps")
        if not isinstance(fps, (int, float)) or fps <= 0:
            raise ValueError(f"fps: the env's metadata has no positive 'render_fps' ({fps!r}); pass fps=...")
        self.fps = int(fps)
        self.obs_mapping = obs_mapping
        if obs_mapping is None:
            self.observation_space = self.env.observation_space
        elif isinstance(obs_mapping, ObsMapping):
            self.observation_space = obs_mapping.space(self.env.observation_space)
        else:
            self.observation_space = _space_of(obs_mapping(self.env.observation_space.sample()))
        self.action_space = self.env.action_space
        self._metrics_fn = metrics_fn or return_metrics
        self._success_fn = success_fn or any_is_success
        self._steps = 0

    def _map(self, obs: Any) -> Obs:
        return obs if self.obs_mapping is None else self.obs_mapping(obs)

    def reset(self, seed: int | None = None) -> tuple[Obs, Info]:
        obs, info = self.env.reset(seed=seed)
        self._steps = 0
        info = dict(info)
        info.setdefault("time", 0.0)
        return self._map(obs), info

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, Info]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        info = dict(info)
        if self.success_key != "is_success" and self.success_key in info:
            info["is_success"] = bool(info[self.success_key])
        info.setdefault("reward", float(reward))
        info.setdefault("time", self._steps / self.fps)
        return self._map(obs), float(reward), bool(terminated), bool(truncated), info

    def episode_metrics(self, infos: list[Info]) -> dict[str, float]:
        return {k: float(v) for k, v in self._metrics_fn(infos).items()}

    def episode_success(self, infos: list[Info]) -> bool | None:
        return self._success_fn(infos)

    def render(self) -> np.ndarray | None:
        """The env's ``render()`` frame (HxWx3 uint8 for ``render_mode="rgb_array"``), for people."""
        return self.env.render()

    def render_views(self) -> dict[str, np.ndarray]:
        """What people watch of this step: ``{"frames": render()}`` (nothing when the env renders none)."""
        frame = self.render()
        return {} if frame is None else {"frames": np.asarray(frame)}

    def close(self) -> None:
        self.env.close()


def _space_of(obs: Obs) -> spaces.Dict:
    d: dict[str, spaces.Space] = {}
    for k, v in obs.items():
        if isinstance(v, Mapping):
            d[k] = _space_of(v)
        else:
            v = np.asarray(v)
            d[k] = spaces.Box(0, 255, v.shape, np.uint8) if v.dtype == np.uint8 else spaces.Box(
                -np.inf, np.inf, v.shape, np.float32)
    return spaces.Dict(d)
