"""The one interface the steering driver rolls out against, and its implementations.

``RolloutTarget`` is what ``steering/rollout.py`` needs from "the world": a task string, a rate,
gymnasium spaces, reset/step in LeRobot's raw gym observation convention (``pixels`` dict,
``agent_pos``, ``environment_state``), and, per finished episode, scorer metrics and success.

Implementations:
    GymTarget        any gymnasium env or gym id, with an optional observation mapping (e.g. the
                     goal-dict observations of Gymnasium-Robotics Fetch) and metric/success functions.
    WidowXSimTarget  GymTarget on ``lerobot_prefpi/WidowXCubePickPlace-v0`` with the WidowX metrics.
    RobotTarget      a LeRobot ``Robot`` (connect / get_observation / send_action / disconnect) with
                     the operator hooks a real run needs: a reset between episodes (default: prompt on
                     the terminal and wait for ENTER) and success marking when there is no detector
                     (default: ask y/n on the terminal). Both hooks are injectable.
    make_target(...) builds one of them from an env id / LeRobot env config / robot.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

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


# --- observation mapping -----------------------------------------------------------------------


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


# --- gymnasium envs ----------------------------------------------------------------------------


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

    Each step's info gets ``reward`` (the step's reward) and ``time`` [s] (steps / fps) added when
    the env does not provide them, so metric functions can use them.
    """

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
    ):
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


class WidowXSimTarget(GymTarget):
    """The WidowX 250 sim (``lerobot_prefpi/WidowXCubePickPlace-v0``) with the WidowX scorer metrics
    (``lerobot_prefpi.envs.widowx.metrics.episode_metrics``) and its success detector.

    ``env_kwargs`` go to ``gym.make`` (obs_type, observation_height/width, control_mode,
    max_episode_steps, ...); or pass a ready ``env``.
    """

    def __init__(self, env: gym.Env | None = None, **env_kwargs):
        import lerobot_prefpi.envs  # noqa: F401  (registers the gym id)
        from lerobot_prefpi.envs import WIDOWX_GYM_ID
        from lerobot_prefpi.envs.widowx.metrics import episode_metrics

        super().__init__(env if env is not None else WIDOWX_GYM_ID, metrics_fn=episode_metrics,
                         success_fn=any_is_success, gym_kwargs=None if env is not None else env_kwargs)


# --- LeRobot robots ----------------------------------------------------------------------------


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
        sent = self.robot.send_action({k: float(v) for k, v in zip(self.action_keys, action, strict=True)})
        if self.realtime:
            delay = self._next_tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self._next_tick = max(self._next_tick + 1.0 / self.fps, time.perf_counter())
        self._steps += 1
        obs = self._obs()
        info = self._info()
        info["action_sent"] = np.array([sent.get(k, np.nan) for k in self.action_keys], np.float32)
        truncated = self.max_steps is not None and self._steps >= self.max_steps
        return obs, 0.0, False, truncated, info

    def episode_metrics(self, infos: list[Info]) -> dict[str, float]:
        if self.metrics_fn is not None:
            return {k: float(v) for k, v in self.metrics_fn(infos).items()}
        return {"episode_time": float(infos[-1].get("time", 0.0)), "episode_length": float(len(infos) - 1)}

    def episode_success(self, infos: list[Info]) -> bool | None:
        return None if self.success_fn is None else self.success_fn(infos)

    def close(self) -> None:
        if self.disconnect_on_close and self.robot.is_connected:
            self.robot.disconnect()


# --- factory -----------------------------------------------------------------------------------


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
    from lerobot_prefpi.envs import WIDOWX_GYM_ID

    try:
        from lerobot.envs.configs import EnvConfig
    except ImportError:  # pragma: no cover
        EnvConfig = ()  # noqa: N806
    if isinstance(env, EnvConfig):
        gym_kwargs = dict(env.gym_kwargs)
        if env.gym_id == WIDOWX_GYM_ID:
            return WidowXSimTarget(**gym_kwargs)
        import importlib

        if env.gym_id not in gym.registry:
            importlib.import_module(env.package_name)
        return GymTarget(env.gym_id, fps=kwargs.pop("fps", env.fps), gym_kwargs=gym_kwargs, **kwargs)
    is_widowx = (isinstance(env, str) and env == WIDOWX_GYM_ID) or (
        isinstance(env, gym.Env) and env.spec is not None and env.spec.id == WIDOWX_GYM_ID)
    if is_widowx and set(kwargs) <= {"gym_kwargs"}:
        if isinstance(env, gym.Env):
            return WidowXSimTarget(env=env)
        return WidowXSimTarget(**(kwargs.get("gym_kwargs") or {}))
    return GymTarget(env, **kwargs)  # also the WidowX env with custom task/fps/metrics/success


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
    missing = [k for k in ("task", "fps") if k not in kwargs]
    if missing:
        raise ValueError(f"make_target(robot=...) needs {missing} (the language task and the control rate [Hz])")
    return RobotTarget(robot, **kwargs)
