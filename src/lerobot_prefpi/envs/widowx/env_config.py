"""LeRobot env config ``prefpi_widowx`` for the WidowX 250 cube pick-and-place env.

Registered on import (``import lerobot_prefpi`` does it, and LeRobot's CLIs import our plugin
through its discovery), so that for example

    lerobot-eval --policy.path=outputs/train/widowx/checkpoints/last/pretrained_model \\
        --env.type=prefpi_widowx --env.obs_type=pixels_agent_pos --eval.n_episodes=10 --eval.batch_size=2

builds ``gym.make("lerobot_prefpi/WidowXCubePickPlace-v0", **gym_kwargs)`` through ``make_env``.
Policy-side feature names: ``observation.state`` (7), ``observation.environment_state`` (10),
``observation.images.agentview`` / ``observation.images.wrist`` (3, H, W), ``action`` (7; 5 in
ee_delta mode). No MuJoCo import here: the env module is imported by ``gym.make``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_prefpi.envs.widowx import constants as C

GYM_NAMESPACE = "lerobot_prefpi"


@EnvConfig.register_subclass("prefpi_widowx")
@dataclass
class WidowXEnvConfig(EnvConfig):
    # gym id is f"lerobot_prefpi/{task}"
    task: str | None = "WidowXCubePickPlace-v0"
    fps: int = C.CONTROL_FPS
    episode_length: int = C.EPISODE_STEPS  # control steps (15 s at 10 Hz)

    # observations
    obs_type: str = "pixels_agent_pos"  # state | pixels | pixels_agent_pos | pixels_agent_pos_state
    observation_height: int = 96  # [px] both cameras; 96 suits CPU training
    observation_width: int = 96
    render_mode: str = "rgb_array"
    visualization_height: int = 256  # [px] render() / eval videos
    visualization_width: int = 256
    # views for people (render(), eval videos, the ranking page): side (carry height) | agentview | wrist
    render_views: list[str] = field(default_factory=lambda: list(C.RENDER_VIEWS))

    # control and episode
    control_mode: str = "joint"  # joint: 7 absolute joint targets; ee_delta: 5-D [dx, dy, dz, dyaw, g]
    binary_gripper: bool = True  # gripper command >= 0.5 opens fully, < 0.5 closes; false: linear opening
    terminate_on_success: bool = True
    init_joint_noise: float = 0.02  # [rad] std on the home pose at reset
    scene_randomization: float = 1.0  # 1 = full workspace of cube/plate poses, 0 = fixed nominal poses
    mirror_scene: bool = True  # cube/plate swap sides at random; false: cube always on +y
    instruction: str = C.TASK  # language task, exposed as the env's task / task_description

    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            **{f"pixels/{cam}": f"{OBS_IMAGES}.{cam}" for cam in C.CAMERAS},
        }
    )

    def __post_init__(self):
        if self.obs_type not in C.OBS_TYPES:
            raise ValueError(f"env.obs_type must be one of {C.OBS_TYPES}, got {self.obs_type!r}")
        bad = [v for v in self.render_views if v not in C.VIEWS]
        if not self.render_views or bad:
            raise ValueError(f"env.render_views must be a non-empty subset of {list(C.VIEWS)}, got {self.render_views}")
        if self.control_mode not in C.CONTROL_MODES:
            raise ValueError(f"env.control_mode must be one of {C.CONTROL_MODES}, got {self.control_mode!r}")
        if self.fps != C.CONTROL_FPS:
            raise ValueError(f"env.fps must be {C.CONTROL_FPS} (the env steps at 10 Hz), got {self.fps}")
        if self.episode_length < 1:
            raise ValueError(f"env.episode_length must be >= 1 control step, got {self.episode_length}")
        for name in ("observation_height", "observation_width", "visualization_height", "visualization_width"):
            v = getattr(self, name)
            if not 8 <= v <= 2048:
                raise ValueError(f"env.{name} must be in [8, 2048] pixels, got {v}")
        self.features = dict(self.features) or self._default_features()

    def _default_features(self) -> dict[str, PolicyFeature]:
        feats = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7 if self.control_mode == "joint" else 5,))}
        keys = C.OBS_KEYS[self.obs_type]
        if "pixels" in keys:
            for cam in C.CAMERAS:
                feats[f"pixels/{cam}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
                )
        if "agent_pos" in keys:
            feats["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(C.AGENT_POS_DIM,))
        if "environment_state" in keys:
            feats["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(C.ENV_STATE_DIM,))
        return feats

    @property
    def package_name(self) -> str:
        return "lerobot_prefpi.envs"  # imported by make_env if the gym id is not registered yet

    @property
    def gym_id(self) -> str:
        return f"{GYM_NAMESPACE}/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "render_mode": self.render_mode,
            "visualization_height": self.visualization_height,
            "visualization_width": self.visualization_width,
            "render_views": tuple(self.render_views),
            "control_mode": self.control_mode,
            "binary_gripper": self.binary_gripper,
            "terminate_on_success": self.terminate_on_success,
            "init_joint_noise": self.init_joint_noise,
            "scene_randomization": self.scene_randomization,
            "mirror_scene": self.mirror_scene,
            "instruction": self.instruction,
            "max_episode_steps": self.episode_length,
        }
