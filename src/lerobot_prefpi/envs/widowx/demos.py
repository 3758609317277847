"""Record scripted-expert demonstrations of the WidowX task as a LeRobot v3 dataset.

``record_demos(DemosConfig(...))`` rolls the scripted expert out in the sim and writes every
successful episode with ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` /
``finalize``. Behaviour diversity follows the paper's priors: each of transport height, speed, lateral
offset and release distance (toss) is spread evenly over ``[center - spread/2, center + spread/2]`` across the episodes
(in a seeded random order). A failed expert episode is discarded and retried with the next seed.
The per-episode behaviour parameters are stored as extra columns ``prefpi/<name>`` of
``meta/episodes/*.parquet``, and the episode's metrics as the preference scorers read a rollout's (judged at
its first success) as ``prefpi/metric/<name>`` (e.g. ``prefpi/metric/max_height_grasped``).

Dataset features: ``observation.state`` (7) [rad, gripper 0-1], ``observation.environment_state``
(10), ``observation.images.<camera>`` (H, W, 3) as video or PNG images, ``action`` (7) [rad,
gripper 0-1]; fps 10; the task string is the instruction.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx.expert import CARRY_PATHS
from lerobot_prefpi.io import write_episode_columns

logger = logging.getLogger(__name__)

ENV_STATE_NAMES = ["cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz",
                   "plate_x", "plate_y", "plate_z"]


@dataclass
class Spread:
    """Values spread evenly over [center - spread/2, center + spread/2] across episodes."""

    center: float
    spread: float = 0.0

    def __post_init__(self):
        if self.spread < 0:
            raise ValueError(f"spread must be >= 0, got {self.spread}")

    def values(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` evenly spaced values (n = 1: the centre) in a random order."""
        if n == 1 or self.spread == 0:
            return np.full(n, float(self.center))
        return rng.permutation(np.linspace(self.center - self.spread / 2, self.center + self.spread / 2, n))


@dataclass
class DemosConfig:
    repo_id: str = "local/widowx_cube_demos"  # dataset repo id (local/... when not pushed)
    root: str | None = None  # dataset folder; default $HF_LEROBOT_HOME/<repo_id>
    overwrite: bool = False  # delete an existing dataset folder first
    push_to_hub: bool = False  # push the dataset to the Hub (needs network and a user/name repo_id)
    private: bool = False  # create the Hub repo private

    num_episodes: int = 50  # successful expert episodes to record
    seed: int = 0  # first env seed; failed episodes move on to the next seed
    task: str = C.TASK  # language task recorded with every frame
    cameras: list[str] = field(default_factory=lambda: list(C.CAMERAS))  # subset of agentview, wrist; [] = state only
    image_height: int = 96  # camera image height [px]
    image_width: int = 96  # camera image width [px]
    video: bool = True  # MP4 videos (true) or PNG images (false)
    max_steps: int = C.EPISODE_STEPS  # control steps per episode
    # frames past the first successful step (the release, then the retreat): without them an
    # episode ends on the one frame whose action opens the gripper, and a learned policy hardly ever opens
    post_success_steps: int = 10
    max_failure_fraction: float = 0.5  # give up when more than this fraction of the seeds fail
    scene_randomization: float = 1.0  # cube/plate pose ranges (1 = full workspace); match --env.scene_randomization
    mirror_scene: bool = True  # cube/plate sides random; match --env.mirror_scene

    height: Spread = field(default_factory=lambda: Spread(0.10, 0.0))  # transport height [m] (--height.center, .spread)
    speed: Spread = field(default_factory=lambda: Spread(0.15, 0.0))  # [m/s]
    lateral_offset: Spread = field(default_factory=lambda: Spread(0.0, 0.0))  # [m], > 0 left of travel
    release_distance: Spread = field(default_factory=lambda: Spread(0.0, 0.0))  # [m], > 0 tosses the cube
    joint_noise: float = 0.0  # std of the noise on commanded joint targets [rad]
    waypoint_noise: float = 0.0  # std of the noise on the expert's waypoints [m]
    carry_path: str = "box"  # box (up, level, down) | arc (one arc peaking at the height)

    def __post_init__(self):
        if self.num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {self.num_episodes}")
        unknown = [c for c in self.cameras if c not in C.CAMERAS]
        if unknown:
            raise ValueError(f"cameras must be a subset of {list(C.CAMERAS)}, got {self.cameras}")
        if not 0 < self.max_failure_fraction < 1:
            raise ValueError(f"max_failure_fraction must be in (0, 1), got {self.max_failure_fraction}")
        for name in ("image_height", "image_width", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.post_success_steps < 0:
            raise ValueError(f"post_success_steps must be >= 0 control steps, got {self.post_success_steps}")
        if self.carry_path not in CARRY_PATHS:
            raise ValueError(f"carry_path must be one of {CARRY_PATHS}, got {self.carry_path!r}")
        lo, hi = self.height.center - self.height.spread / 2, self.height.center + self.height.spread / 2
        if lo < 0 or hi > 0.30:
            raise ValueError(f"height range [{lo:.3f}, {hi:.3f}] m must lie within [0, 0.30] m")


@dataclass
class DemosResult:
    root: Path
    repo_id: str
    num_saved: int
    num_failed: int
    seeds: list[int]  # env seed of each saved episode, in dataset order
    episode_params: list[dict[str, float]]  # behaviour parameters of each saved episode


def dataset_features(cfg: DemosConfig) -> dict[str, dict]:
    """LeRobot feature spec of the demos dataset."""
    feats = {
        "observation.state": {"dtype": "float32", "shape": (C.AGENT_POS_DIM,), "names": list(C.JOINT_NAMES)},
        "observation.environment_state": {"dtype": "float32", "shape": (C.ENV_STATE_DIM,),
                                          "names": ENV_STATE_NAMES},
        "action": {"dtype": "float32", "shape": (C.ACTION_DIM,), "names": list(C.JOINT_NAMES)},
    }
    for cam in cfg.cameras:
        feats[f"observation.images.{cam}"] = {
            "dtype": "video" if cfg.video else "image",
            "shape": (cfg.image_height, cfg.image_width, 3),
            "names": ["height", "width", "channels"],
        }
    return feats


def record_demos(cfg: DemosConfig) -> DemosResult:
    """Write ``cfg.num_episodes`` successful expert episodes; see the module docstring."""
    import gymnasium as gym
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import lerobot_prefpi.envs  # noqa: F401  (registers the gym id)
    from lerobot_prefpi.envs import WIDOWX_GYM_ID
    from lerobot_prefpi.envs.widowx.expert import ExpertConfig, ScriptedExpert

    if cfg.root is not None and Path(cfg.root).exists():
        if not cfg.overwrite:
            raise FileExistsError(f"dataset root {cfg.root} exists; pass --overwrite=true or another --root")
        shutil.rmtree(cfg.root)
    rng = np.random.default_rng(cfg.seed)
    n = cfg.num_episodes
    plan = {
        "transport_height": cfg.height.values(n, rng),
        "speed": cfg.speed.values(n, rng),
        "lateral_offset": cfg.lateral_offset.values(n, rng),
        "release_distance": cfg.release_distance.values(n, rng),
    }
    obs_type = "pixels_agent_pos_state" if cfg.cameras else "state"
    env = gym.make(WIDOWX_GYM_ID, obs_type=obs_type, observation_height=cfg.image_height,
                   observation_width=cfg.image_width, render_mode=None, max_episode_steps=cfg.max_steps,
                   instruction=cfg.task, scene_randomization=cfg.scene_randomization,
                   mirror_scene=cfg.mirror_scene, terminate_on_success=False)
    ds = LeRobotDataset.create(repo_id=cfg.repo_id, fps=C.CONTROL_FPS, features=dataset_features(cfg),
                               root=cfg.root, robot_type="widowx250_sim", use_videos=cfg.video,
                               image_writer_threads=2 if cfg.cameras else 0)
    seeds: list[int] = []
    params: list[dict[str, float]] = []
    failed = 0
    seed = cfg.seed
    try:
        while len(seeds) < n:
            if failed > cfg.max_failure_fraction * (len(seeds) + failed + 1) and failed >= 5:
                raise RuntimeError(
                    f"the scripted expert failed {failed} of {len(seeds) + failed} episodes; "
                    "check the behaviour priors (height, speed, lateral_offset, noise)"
                )
            k = len(seeds)
            p = {name: float(v[k]) for name, v in plan.items()}
            expert = ScriptedExpert(ExpertConfig(**p, joint_noise=cfg.joint_noise,
                                                 waypoint_noise=cfg.waypoint_noise, carry_path=cfg.carry_path))
            obs, _ = env.reset(seed=seed)
            expert.reset(env, seed=seed)
            success, after = False, 0
            for _ in range(cfg.max_steps):
                action = expert.act()
                frame = {
                    "observation.state": obs["agent_pos"],
                    "observation.environment_state": obs["environment_state"],
                    "action": action,
                    "task": cfg.task,
                }
                for cam in cfg.cameras:
                    frame[f"observation.images.{cam}"] = obs["pixels"][cam]
                ds.add_frame(frame)
                obs, _, terminated, truncated, info = env.step(action)
                after += success  # steps recorded after the first successful one
                if not success and info["is_success"]:
                    judged = dict(info["episode_metrics"])  # as a rollout is judged: at its first success
                success = success or bool(info["is_success"])
                if terminated or truncated or (success and after >= cfg.post_success_steps):
                    break
            if success:
                ds.save_episode()
                seeds.append(seed)
                params.append(p | {"seed": float(seed)} | {f"metric/{k}": float(v) for k, v in judged.items()})
                logger.info("episode %d saved (seed %d, %s)", k, seed, p)
            else:
                ds.clear_episode_buffer()
                failed += 1
                logger.warning("expert failed on seed %d (%s); retrying with the next seed", seed, p)
            seed += 1
    finally:
        ds.finalize()
        env.close()
    root = Path(ds.root)
    write_episode_columns(root, dict(enumerate(params)))
    widen_quaternion_stats(root)
    if cfg.push_to_hub:
        LeRobotDataset(cfg.repo_id, root=root).push_to_hub(private=cfg.private)
    logger.info("saved %d episodes to %s (%d failed expert episodes discarded)", len(seeds), root, failed)
    return DemosResult(root=root, repo_id=cfg.repo_id, num_saved=len(seeds), num_failed=failed,
                       seeds=seeds, episode_params=params)


QUATERNION_DIMS = (3, 4, 5, 6)  # cube_qw, cube_qx, cube_qy, cube_qz in observation.environment_state


def widen_quaternion_stats(root: Path) -> None:
    """Set the min/max of the cube quaternion in ``meta/stats.json`` to its natural range [-1, 1].

    Expert demos hardly tilt the cube, so the observed range of qx / qy is a few thousandths; a
    policy that MIN_MAX-normalises ``observation.environment_state`` (``"ENV": "MIN_MAX"``) then maps
    the few degrees of tilt of its own less precise grasp to |x| >> 1 (measured: 10.8) and fails
    after every grasp. Mean, std and quantiles stay as measured.
    """

    from lerobot.datasets.io_utils import load_stats, write_stats

    stats = load_stats(root)
    feat = (stats or {}).get("observation.environment_state")
    if not feat:
        return
    for i in QUATERNION_DIMS:
        feat["min"][i], feat["max"][i] = -1.0, 1.0
    write_stats(stats, root)
