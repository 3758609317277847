"""One observation contract for what a real WidowX 250 sees: the sim (``--env.obs_type=pixels_agent_pos``), the
simulated robot (``prefpi_widowx_sim``) and the real arm's adapter (``prefpi_widowx250``, on a simulated Dynamixel bus,
its cameras fed with sim frames) give the same LeRobot features, task and rate. A policy trained on sim images acts
on the real adapter's observation; a camera of another size is one line naming the feature and both shapes; and a
tiny image policy (cameras and joints, no object pose) steers two iterations through the driver."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi import widowx_spec as spec
from test_robots_widowx250 import sim_bus  # noqa: F401  (the simulated Dynamixel bus fixture)

SIZE = 32


class SimFrames:
    """A stand-in for a LeRobot camera on the real adapter: it serves one sim camera's frames at its config's size."""

    def __init__(self, env, name: str):
        self.env, self.name, self.is_connected = env, name, False

    def connect(self, warmup: bool = True) -> None:
        self.is_connected = True

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.env.render_camera(self.name)

    def disconnect(self) -> None:
        self.is_connected = False


class FrameSource:
    """The sim env whose cameras feed the real adapter's stand-in cameras."""

    def __init__(self, size: int):
        from lerobot_prefpi.envs.widowx.env import WidowXCubePickPlaceEnv

        self.env = WidowXCubePickPlaceEnv(obs_type="pixels_agent_pos", observation_height=size,
                                          observation_width=size, render_mode=None)
        self.obs, _ = self.env.reset(seed=0)

    def render_camera(self, name: str) -> np.ndarray:
        return self.obs["pixels"][name]


def real_arm(tmp_path, monkeypatch, bus, size=SIZE, height=None):
    """The real adapter on the simulated bus with LeRobot OpenCV camera configs of the sim's names; the cameras'
    frames come from the sim (no camera hardware here). Calibration's prompts are answered by an operator who
    closes, then opens the gripper."""
    from lerobot.cameras.opencv import OpenCVCameraConfig

    from lerobot_prefpi.robots.config_widowx250 import WidowX250Config
    from lerobot_prefpi.robots.widowx250 import MOTORS, WidowX250

    def operator(msg=""):
        bus.servos[MOTORS["gripper"][0]].put(132, 4, 1400 if "CLOSED" in msg else 2600)
        return ""

    monkeypatch.setattr("builtins.input", operator)
    cameras = {name: OpenCVCameraConfig(index_or_path=i, width=size, height=height or size, fps=spec.CONTROL_FPS)
               for i, name in enumerate(spec.CAMERAS)}
    robot = WidowX250(WidowX250Config(port="/dev/ttyDXL", id="contract", calibration_dir=tmp_path, cameras=cameras,
                                      max_relative_target=None))
    source = FrameSource(size)
    robot.cameras = {name: SimFrames(source, name) for name in spec.CAMERAS}
    return robot


def layout(target) -> dict[str, tuple[tuple[int, ...], str]]:
    """The LeRobot features a target's observations become (the driver's flattening): name -> (shape, dtype)."""
    from lerobot_prefpi.steering.rollout import flatten_observation

    sample = flatten_observation(target.observation_space.sample())
    return {k: (tuple(np.asarray(v).shape), str(np.asarray(v).dtype)) for k, v in sorted(sample.items())}


def test_the_sim_the_sim_robot_and_the_real_adapter_share_one_observation_contract(sim_bus, tmp_path,  # noqa: F811
                                                                                     monkeypatch):
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.robots.config_widowx_sim import WidowXSimRobotConfig
    from lerobot_prefpi.steering.rollout import flatten_observation
    from lerobot_prefpi.steering.targets import make_target

    env_cfg = WidowXEnvConfig(obs_type="pixels_agent_pos", observation_height=SIZE, observation_width=SIZE)
    sim = make_target(env_cfg)
    sim_robot = make_target(robot=WidowXSimRobotConfig(camera_names=list(spec.CAMERAS), image_height=SIZE,
                                                       image_width=SIZE))
    real = make_target(robot=real_arm(tmp_path, monkeypatch, sim_bus))
    try:
        want = {"observation.images.agentview": ((SIZE, SIZE, 3), "uint8"),
                "observation.images.wrist": ((SIZE, SIZE, 3), "uint8"),
                "observation.state": ((len(spec.JOINT_NAMES),), "float32")}
        assert layout(sim) == layout(sim_robot) == layout(real) == want
        # the task string, the control rate and the episode length: the sim's
        assert sim.task == sim_robot.task == real.task == spec.TASK
        assert sim.fps == sim_robot.fps == real.fps == spec.CONTROL_FPS
        assert real.max_steps == sim_robot.max_steps == spec.EPISODE_STEPS == env_cfg.episode_length
        # what LeRobot's env config promises a policy (the features a policy trained in the sim reads)
        from lerobot.envs.utils import env_to_policy_features

        policy_features = env_to_policy_features(env_cfg)
        assert policy_features.pop("action").shape == (spec.ACTION_DIM,) and set(policy_features) == set(want)
        for key, (shape, _) in want.items():
            got = tuple(policy_features[key].shape)
            assert got == ((shape[2], shape[0], shape[1]) if key.startswith("observation.images") else shape)
        # observations as they come, not only the spaces: the real arm's first frame has the contract's layout
        obs, _ = real.reset()
        flat = flatten_observation(obs)
        assert {k: (v.shape, str(v.dtype)) for k, v in sorted(flat.items())} == want
        np.testing.assert_allclose(flat["observation.state"][:6], 0.0, atol=2e-3)  # the simulated servos at 0 rad
    finally:
        for t in (sim, sim_robot, real):
            t.close()


@pytest.fixture(scope="module")
def image_base(tmp_path_factory) -> Path:
    from helpers import widowx_image_policy

    return widowx_image_policy(tmp_path_factory.mktemp("widowx_images"), size=SIZE)


def test_a_policy_trained_on_sim_images_acts_on_the_real_adapter(image_base, sim_bus, tmp_path,  # noqa: F811
                                                                  monkeypatch):
    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.steering.checkpoints import load_policy
    from lerobot_prefpi.steering.loop import _check_features
    from lerobot_prefpi.steering.rollout import PolicyRunner, stack_observations
    from lerobot_prefpi.steering.targets import make_target

    policy, pre, post = load_policy(image_base, device="cpu", guidance=CFGConfig(scale=0.0))
    assert "observation.environment_state" not in policy.config.input_features  # no object pose
    target = make_target(robot=real_arm(tmp_path, monkeypatch, sim_bus))
    try:
        _check_features(policy, target)
        obs, _ = target.reset()
        runner = PolicyRunner(policy, pre, post, target.task)
        runner.reset()
        action = runner(stack_observations([obs]))
        assert action.shape == (1, spec.ACTION_DIM) and np.isfinite(action).all()
        target.step(action[0])
    finally:
        target.close()
    # a camera of another size than the policy was trained on: one line naming the feature and both shapes
    target = make_target(robot=real_arm(tmp_path / "other", monkeypatch, sim_bus, height=48))
    try:
        with pytest.raises(ValueError, match=r"^input feature 'observation.images.agentview': the policy expects "
                                             r"shape \(3, 32, 32\), the target gives \(3, 48, 32\)\.$"):
            _check_features(policy, target)
    finally:
        target.close()


def test_an_image_policy_steers_two_iterations_with_no_object_pose(image_base, tmp_path):
    """The image path through the driver: rollouts with the cameras, learned guidance weights and the reward model
    on the policy's own features (camera embeddings and joints), two fine-tunes; the datasets carry the camera
    frames, and nothing the policy or its guidance reads is an object pose."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.configs import EnvConfig

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.steering.config import SteerConfig
    from test_steering_e2e import CountingSource, rankings_dir, run

    policy = PreTrainedConfig.from_pretrained(image_base)
    policy.pretrained_path = image_base
    env = EnvConfig.get_choice_class("prefpi_widowx")(obs_type="pixels_agent_pos", episode_length=20,
                                                       observation_height=SIZE, observation_width=SIZE)
    out = tmp_path / "run"
    cfg = SteerConfig(policy=policy, env=env, iterations=2, rollouts=4, n_envs=2, output_dir=out, progress=False)
    cfg.train.steps, cfg.train.batch_size = 2, 4
    cfg.weights.learned, cfg.weights.min_episodes, cfg.weights.regions = True, 2, 2
    cfg.reward_model.fit, cfg.reward_model.steps = True, 10
    cfg.dataset.use_videos = False
    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    history = run(cfg, src)
    assert [h["iteration"] for h in history] == [0, 1] and src.calls == 2
    for k in range(2):
        d = out / f"iter_{k:03d}"
        ds = LeRobotDataset("local/x", root=d / "dataset")
        assert {"observation.images.agentview", "observation.images.wrist"} <= set(ds.meta.features)
        assert ds[0]["observation.images.wrist"].shape == (3, SIZE, SIZE)
        steered = PrefPIPolicy.from_pretrained(d / "pretrained_model")
        assert "observation.environment_state" not in steered.config.input_features
        weights = json.loads((d / "weights.json").read_text())
        assert not weights.get("skipped")  # fit on the camera embeddings and joints the policy reads
        assert steered.config.guidance_weights.feature_dim == steered.guidance_features(
            _history_batch(steered, SIZE)).shape[1] > spec.ACTION_DIM * 2
        assert json.loads((d / "reward_model.json").read_text())["iterations"] == list(range(k + 1))


def _history_batch(policy, size: int) -> dict[str, torch.Tensor]:
    """One normalised-looking observation with its history, (1, n_obs_steps, ...) per input feature."""
    n = policy.config.backbone.n_obs_steps
    batch = {"observation.state": torch.zeros(1, n, spec.ACTION_DIM)}
    for cam in spec.CAMERAS:
        batch[f"observation.images.{cam}"] = torch.zeros(1, n, 3, size, size)
    return batch
