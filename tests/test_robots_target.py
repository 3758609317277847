"""RolloutTarget implementations: gym envs (plain and goal-dict), the WidowX sim, LeRobot Robots."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx.expert import ExpertConfig, ScriptedExpert
from lerobot_prefpi.envs.widowx.metrics import METRIC_KEYS, episode_metrics
from lerobot_prefpi.steering.targets import (
    GymTarget,
    ObsMapping,
    RobotTarget,
    RolloutTarget,
    WidowXSimTarget,
    make_target,
)
from widowx_helpers import GYM_ID


class GoalReach(gym.Env):
    """A Fetch-like goal-dict env: move a 2-D point to a goal (reward -distance, is_success)."""

    metadata = {"render_fps": 25}

    def __init__(self):
        box = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.observation_space = spaces.Dict({"observation": box, "desired_goal": box, "achieved_goal": box})
        self.action_space = spaces.Box(-0.1, 0.1, (2,), np.float32)

    def _obs(self):
        return {"observation": self.p.copy(), "desired_goal": self.g.copy(), "achieved_goal": self.p.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.g = np.zeros(2), self.np_random.uniform(-0.5, 0.5, 2)
        return self._obs(), {}

    def step(self, action):
        self.p = np.clip(self.p + action, -1, 1)
        d = float(np.linalg.norm(self.p - self.g))
        return self._obs(), -d, False, False, {"is_success": float(d < 0.05)}


def _roll(target, policy, seed=0, max_steps=200):
    obs, info = target.reset(seed=seed)
    infos = [info]
    for _ in range(max_steps):
        obs, _, term, trunc, info = target.step(policy(obs))
        infos.append(info)
        if term or trunc:
            break
    return obs, infos


def test_gym_target_maps_goal_dict_observations():
    target = GymTarget(GoalReach(), task="reach the goal",
                       obs_mapping=ObsMapping(agent_pos=["observation"], environment_state=["desired_goal"]))
    assert isinstance(target, RolloutTarget) and target.fps == 25 and dict(target.metric_labels) == {}
    assert set(target.observation_space.spaces) == {"agent_pos", "environment_state"}

    def go_to_goal(obs):
        return np.clip(obs["environment_state"] - obs["agent_pos"], -0.1, 0.1)

    obs, infos = _roll(target, go_to_goal, max_steps=12)
    assert obs["agent_pos"].dtype == np.float32 and target.observation_space.contains(obs)
    assert target.episode_success(infos) is True
    m = target.episode_metrics(infos)
    assert m["success"] == 1.0 and m["episode_length"] == 12.0
    assert m["return"] == pytest.approx(sum(i["reward"] for i in infos[1:])) and m["return"] < 0
    assert infos[-1]["time"] == pytest.approx(12 / 25)
    target.close()


def test_gym_target_errors_and_custom_functions():
    with pytest.raises(KeyError, match="desired_goal.*observation"):
        GymTarget(GoalReach(), obs_mapping=ObsMapping(agent_pos=["goal"]))
    with pytest.raises(ValueError, match="at least one"):
        ObsMapping()
    env = GoalReach()
    env.metadata = {}
    with pytest.raises(ValueError, match="fps"):
        GymTarget(env)
    t = GymTarget(GoalReach(), fps=5, metrics_fn=lambda infos: {"n": len(infos)}, success_fn=lambda infos: None)
    _, infos = _roll(t, lambda o: np.zeros(2, np.float32), max_steps=3)
    assert t.episode_metrics(infos) == {"n": 4.0} and t.episode_success(infos) is None
    assert t.task == "GoalReach"


def test_widowx_sim_target_reports_widowx_metrics():
    target = make_target(GYM_ID, gym_kwargs={"obs_type": "state"})
    assert isinstance(target, WidowXSimTarget) and target.task == C.TASK and target.fps == C.CONTROL_FPS
    expert = ScriptedExpert(ExpertConfig(transport_height=0.12))
    obs, info = target.reset(seed=3)
    expert.reset(target.env, seed=3)
    infos = [info]
    for _ in range(150):
        obs, _, term, trunc, info = target.step(expert.act())
        infos.append(info)
        if term or trunc:
            break
    m = target.episode_metrics(infos)
    assert target.episode_success(infos) is True
    assert m == episode_metrics(infos) and m["max_height_grasped"] == pytest.approx(0.12, abs=0.015)
    target.close()


def test_make_target_from_lerobot_env_config():
    from lerobot.envs.factory import make_env_config

    target = make_target(make_env_config("prefpi_widowx", obs_type="pixels_agent_pos", observation_height=32,
                                         observation_width=32))
    assert isinstance(target, WidowXSimTarget)
    obs, _ = target.reset(seed=0)
    assert obs["pixels"]["wrist"].shape == (32, 32, 3)
    target.close()
    with pytest.raises(ValueError, match="exactly one"):
        make_target()


def test_widowx_id_with_a_task_keeps_the_widowx_metrics():
    target = make_target(GYM_ID, task="carry it high", gym_kwargs={"obs_type": "state"})
    try:
        assert isinstance(target, WidowXSimTarget) and target.task == "carry it high"
        _, info = target.reset(seed=0)
        _, _, _, _, step = target.step(np.zeros(7, np.float32))
        assert "max_height_grasped" in target.episode_metrics([info, step])
        # plots name the metric with its unit
        assert target.metric_labels[target.default_metric].endswith("[m]")
        assert set(target.metric_labels) == set(METRIC_KEYS)
    finally:
        target.close()


def test_robot_bridge_drives_the_sim_end_to_end(tmp_path):
    """RobotTarget -> LeRobot Robot API (WidowXSimRobot) -> MuJoCo: the expert's episode succeeds and
    the metrics equal those of the direct env rollout of the same seed."""
    from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig

    target = make_target(robot=WidowXSimRobotConfig(calibration_dir=tmp_path, camera_names=["wrist"],
                                                    image_height=32, image_width=40))
    assert isinstance(target, RobotTarget) and isinstance(target, RolloutTarget)
    assert target.metric_labels["completion_time"] == "completion time [s]"
    assert target.observation_space["pixels"]["wrist"].shape == (32, 40, 3)
    cfg = ExpertConfig(transport_height=0.08)
    expert = ScriptedExpert(cfg)
    obs, info = target.reset(seed=6)
    expert.reset(target.robot.env, seed=6)
    infos = [info]
    for _ in range(120):
        obs, _, term, trunc, info = target.step(expert.act())
        infos.append(info)
        if info["is_success"] or trunc:
            break
    assert obs["pixels"]["wrist"].shape == (32, 40, 3) and obs["agent_pos"].shape == (7,)
    assert target.episode_success(infos) is True
    m = target.episode_metrics(infos)
    # the same seed and actions straight through the gym env
    direct = WidowXSimTarget(obs_type="state")
    _, dinfo = direct.reset(seed=6)
    expert.reset(direct.env, seed=6)
    dinfos = [dinfo]
    for _ in range(len(infos) - 1):
        _, _, term, _, dinfo = direct.step(expert.act())
        dinfos.append(dinfo)
        if term:
            break
    assert m == pytest.approx(direct.episode_metrics(dinfos))
    target.close()
    assert not target.robot.is_connected
    direct.close()


def test_robot_target_operator_prompts_default_to_the_terminal(tmp_path, monkeypatch):
    from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig
    from lerobot_prefpi.robots.widowx_sim import WidowXSimRobot

    answers = iter(["", "maybe", "y", "", "n"])
    prompts = []
    monkeypatch.setattr("builtins.input", lambda msg="": prompts.append(msg) or next(answers))
    robot = WidowXSimRobot(WidowXSimRobotConfig(calibration_dir=tmp_path, camera_names=[], seed=1))
    target = RobotTarget(robot, task=C.TASK, fps=10, max_steps=2, realtime=True)
    obs, info = target.reset()
    assert "Reset the scene" in prompts[0] and robot.is_connected
    hold = obs["agent_pos"]
    infos = [info]
    t0 = time.perf_counter()
    for _ in range(2):
        obs, _, _, trunc, info = target.step(hold)
        infos.append(info)
    assert trunc and time.perf_counter() - t0 >= 0.18, "realtime pacing at 10 Hz"
    assert target.episode_success(infos) is True  # "maybe" re-asked, then "y"
    target.reset()
    assert target.episode_success(infos) is False
    assert sum("success" in p for p in prompts) == 3
    with pytest.raises(ValueError, match="non-finite"):
        target.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="shape"):
        target.step(np.zeros(3))
    target.close()
