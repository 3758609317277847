"""Shared test helpers: tiny LeRobot datasets and tiny PrefPI configs (offline, CPU, seeded)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
STATE_DIM, ENV_DIM, ACTION_DIM = 4, 3, 2
TASK = "push the block"


def tiny_dataset(root: Path, *, n_episodes: int = 4, episode_len: int = 12, cond_episodes=(1, 3),
                 image_shape: tuple[int, int, int] | None = None, repo_id: str = "local/tiny", seed: int = 0,
                 token: str = "[cfg]"):
    """A LeRobot v3 dataset written with ``LeRobotDataset.create``.

    Episodes whose index is in ``cond_episodes`` carry the task ``f"{token} {TASK}"``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if image_shape is not None:
        features["observation.images.cam"] = {"dtype": "image", "shape": image_shape,
                                              "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for ep in range(n_episodes):
        task = f"{token} {TASK}" if ep in cond_episodes else TASK
        for _ in range(episode_len):
            frame = {
                "observation.state": rng.normal(size=STATE_DIM).astype(np.float32),
                "observation.environment_state": rng.normal(size=ENV_DIM).astype(np.float32),
                "action": rng.normal(size=ACTION_DIM).astype(np.float32),
                "task": task,
            }
            if image_shape is not None:
                frame["observation.images.cam"] = rng.integers(0, 255, size=image_shape, dtype=np.uint8)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


TINY_DIFFUSION_ARGS = [
    "--policy.backbone.horizon=8",
    "--policy.backbone.n_action_steps=4",
    "--policy.backbone.n_obs_steps=2",
    "--policy.backbone.down_dims=[16,32]",
    "--policy.backbone.diffusion_step_embed_dim=16",
    "--policy.backbone.kernel_size=3",
    "--policy.backbone.n_groups=4",
    "--policy.backbone.num_inference_steps=5",
    "--policy.backbone.num_train_timesteps=20",
    "--policy.backbone.pretrained_backbone_weights=null",
    "--policy.backbone.use_group_norm=true",
    "--policy.backbone.spatial_softmax_num_keypoints=4",
    "--policy.condition_embed_dim=8",
]


def tiny_diffusion_backbone(**overrides):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    kw = dict(horizon=8, n_action_steps=4, n_obs_steps=2, down_dims=(16, 32), diffusion_step_embed_dim=16,
              kernel_size=3, n_groups=4, num_inference_steps=5, num_train_timesteps=20,
              pretrained_backbone_weights=None, use_group_norm=True, spatial_softmax_num_keypoints=4,
              crop_shape=None, device="cpu")
    kw.update(overrides)
    return DiffusionConfig(**kw)


def features_of(ds):
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = dataset_to_policy_features(ds.meta.features)
    out = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    inp = {k: f for k, f in feats.items() if k not in out}
    return inp, out


def run_cli(args: list[str], *, cwd: Path | None = None, timeout: int = 600, env: dict | None = None):
    """Run a console script of the venv in a fresh process, offline; returns CompletedProcess."""
    full_env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled",
                "TOKENIZERS_PARALLELISM": "false", **(env or {})}
    exe = Path(sys.executable).parent / args[0]
    cmd = [str(exe), *args[1:]] if exe.exists() else [sys.executable, *args]
    proc = subprocess.run(cmd, cwd=cwd, env=full_env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"{cmd} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def widowx_base_policy(root: Path, *, n_demo_episodes: int = 2, seed: int = 0) -> Path:
    """A tiny random-weight LeRobot diffusion checkpoint (with processors) for the WidowX sim,
    state observations; normalisation stats from a few scripted demos. Returns the checkpoint dir."""

    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.demos import DemosConfig, record_demos

    demos = record_demos(DemosConfig(repo_id="local/widowx_tiny", root=str(root / "demos"), cameras=[],
                                     num_episodes=n_demo_episodes, seed=seed, max_steps=150))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/widowx_tiny", root=demos.root)
    inp, out = features_of(ds)
    return _save_random_policy(tiny_diffusion_backbone(input_features=inp, output_features=out), ds, root / "base")


def _save_random_policy(cfg, ds, ckpt: Path) -> Path:
    """A random-weight LeRobot diffusion policy of ``cfg`` with its processors (``ds``'s stats) saved at ``ckpt``."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    DiffusionPolicy(cfg).save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    return ckpt


def widowx_image_policy(root: Path, *, size: int = 32, n_demo_episodes: int = 2, seed: int = 0) -> Path:
    """A tiny random-weight LeRobot diffusion checkpoint that sees what a real WidowX 250 gives: the two cameras
    (``size`` x ``size``) and the joint state, no object pose (``observation.environment_state`` left out);
    normalisation stats from a few scripted demos recorded with the cameras. Returns the checkpoint dir."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.demos import DemosConfig, record_demos

    demos = record_demos(DemosConfig(repo_id="local/widowx_tiny_images", root=str(root / "demos"),
                                     cameras=["agentview", "wrist"], image_height=size, image_width=size, video=False,
                                     num_episodes=n_demo_episodes, seed=seed, max_steps=150))
    ds = LeRobotDataset("local/widowx_tiny_images", root=demos.root)
    inp, out = features_of(ds)
    inp.pop("observation.environment_state")
    cfg = tiny_diffusion_backbone(input_features=inp, output_features=out, noise_scheduler_type="DDIM")
    return _save_random_policy(cfg, ds, root / "base")
