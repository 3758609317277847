"""The WidowX env through LeRobot: the `prefpi_widowx` EnvConfig, demos datasets, lerobot-train/eval."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx.demos import DemosConfig, Spread, record_demos
from widowx_helpers import REPO_ROOT, VENV_BIN, sub_env_python


def test_env_config_builds_env_through_lerobot_factory():
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config("prefpi_widowx", obs_type="pixels_agent_pos_state", observation_height=40,
                          observation_width=48, episode_length=3)
    policy_feats = env_to_policy_features(cfg)
    assert policy_feats["observation.images.agentview"].shape == (3, 40, 48)
    assert policy_feats["observation.state"].shape == (7,)
    assert policy_feats["observation.environment_state"].shape == (10,)
    assert policy_feats["action"].shape == (7,)
    vec = make_env(cfg, n_envs=2)["prefpi_widowx"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        batch = preprocess_observation(obs)
        expected = {k for k in policy_feats if k != "action"}
        assert expected <= set(batch), (expected, set(batch))
        assert batch["observation.images.wrist"].shape == (2, 3, 40, 48)
        assert vec.call("task_description") == (C.TASK, C.TASK)
        assert vec.call("_max_episode_steps") == (3, 3)
        for _ in range(3):
            _, _, term, trunc, info = vec.step(vec.action_space.sample())
        assert trunc.all() and "final_info" in info
        assert "episode_metrics" in info["final_info"]
    finally:
        vec.close()


def test_env_config_validation_names_the_field():
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig

    with pytest.raises(ValueError, match="env.obs_type"):
        WidowXEnvConfig(obs_type="rgbd")
    with pytest.raises(ValueError, match="env.fps"):
        WidowXEnvConfig(fps=30)
    cfg = WidowXEnvConfig(obs_type="state", control_mode="ee_delta")
    assert cfg.features["action"].shape == (5,) and "pixels/agentview" not in cfg.features
    assert cfg.gym_kwargs["control_mode"] == "ee_delta"


def test_spread_values_are_even_and_centred():
    v = Spread(center=0.10, spread=0.06).values(4, np.random.default_rng(0))
    np.testing.assert_allclose(np.sort(v), [0.07, 0.09, 0.11, 0.13])
    assert np.all(Spread(0.2).values(3, np.random.default_rng(0)) == 0.2)
    with pytest.raises(ValueError, match="height range"):
        DemosConfig(height=Spread(0.28, 0.1))
    with pytest.raises(ValueError, match="cameras"):
        DemosConfig(cameras=["top"])


def test_video_demos_load_with_lerobot_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "demos"
    res = record_demos(DemosConfig(repo_id="local/widowx_video", root=str(root), num_episodes=2,
                                   image_height=64, image_width=64, video=True,
                                   height=Spread(0.10, 0.06)))
    assert res.num_saved == 2 and res.root == root
    ds = LeRobotDataset("local/widowx_video", root=root)
    assert ds.num_episodes == 2 and ds.fps == C.CONTROL_FPS
    item = ds[3]
    assert item["observation.images.agentview"].shape == (3, 64, 64)
    assert item["observation.images.wrist"].shape == (3, 64, 64)
    assert item["action"].shape == (7,) and item["task"] == C.TASK
    heights = sorted(ds.meta.episodes["prefpi/transport_height"])
    np.testing.assert_allclose(heights, [0.07, 0.13])
    assert [p["seed"] for p in res.episode_params] == [float(s) for s in res.seeds]


def test_failed_expert_episodes_are_left_out_and_counted(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # 76 control steps are too few for the expert on some seeds (its episodes take 69-81 steps)
    res = record_demos(DemosConfig(repo_id="local/widowx_fail", root=str(tmp_path / "d"), num_episodes=3,
                                   cameras=[], max_steps=76))
    assert res.num_saved == 3 and res.num_failed >= 1
    assert len(res.seeds) == 3 and res.seeds[-1] == 2 + res.num_failed  # seeds 0.. with failures skipped
    ds = LeRobotDataset("local/widowx_fail", root=tmp_path / "d")
    assert ds.num_episodes == 3
    assert list(ds.meta.episodes["prefpi/seed"]) == [float(s) for s in res.seeds]
    assert max(ds.meta.episodes["length"]) <= 76
    # The cube quaternion's normalisation range is its natural one, not the demos' tiny tilt range.
    env_stats = ds.meta.stats["observation.environment_state"]
    assert list(env_stats["min"][3:7]) == [-1.0] * 4 and list(env_stats["max"][3:7]) == [1.0] * 4
    assert env_stats["max"][0] - env_stats["min"][0] < 0.2  # cube x: as measured


@pytest.mark.parametrize("post", [0, 6])
def test_demos_keep_recording_the_release_after_success(tmp_path, post):
    """With post_success_steps=P an episode goes on P frames past the first successful step, with
    the gripper open (the rest of the release, then the retreat); with 0 it ends on the opening frame."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / f"d{post}"
    record_demos(DemosConfig(repo_id="local/widowx_post", root=str(root), num_episodes=1, cameras=[],
                             post_success_steps=post))
    ds = LeRobotDataset("local/widowx_post", root=root)
    gripper = torch.stack(list(ds.hf_dataset["action"])).numpy()[:, 6]
    last_closed = int(np.flatnonzero(gripper < 0.5)[-1])  # open during the approach, closed while carrying
    assert ds.num_frames - 1 - last_closed == 1 + post  # the opening frame, then `post` more, all open
    with pytest.raises(ValueError, match="post_success_steps.*-1"):
        DemosConfig(post_success_steps=-1)


def test_expert_that_always_fails_raises(tmp_path):
    # with 8 steps per episode the expert cannot finish: every seed fails -> error after 5 tries
    with pytest.raises(RuntimeError, match="failed"):
        record_demos(DemosConfig(root=str(tmp_path / "d"), num_episodes=1, cameras=[], max_steps=8))


def test_demos_cli_then_one_lerobot_train_step_then_lerobot_eval(tmp_path):
    """lerobot-prefpi-demos -> lerobot-train (1 diffusion step) -> lerobot-eval --env.type=prefpi_widowx."""
    env = sub_env_python()
    root = tmp_path / "demos"
    r = subprocess.run(
        [str(VENV_BIN / "lerobot-prefpi-demos"), "--repo_id=local/widowx_cli", f"--root={root}",
         "--num_episodes=2", "--cameras=[agentview]", "--image_height=32", "--image_width=32",
         "--video=false", "--height.center=0.08", "--height.spread=0.04"],
        capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "saved 2 episodes" in r.stdout

    out = tmp_path / "train"
    r = subprocess.run(
        [str(VENV_BIN / "lerobot-train"), "--policy.type=diffusion", "--policy.pretrained_backbone_weights=null",
         "--policy.use_group_norm=true", "--policy.crop_shape=null", "--policy.down_dims=[32,64]",
         "--policy.horizon=8", "--policy.n_action_steps=4", "--policy.num_inference_steps=2",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/widowx_cli",
         f"--dataset.root={root}", "--steps=1", "--batch_size=2", "--num_workers=0", "--save_freq=1",
         "--log_freq=1", f"--output_dir={out}", "--wandb.enable=false"],
        capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()

    ev = tmp_path / "eval"
    r = subprocess.run(
        [str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu",
         "--env.type=prefpi_widowx", "--env.obs_type=pixels_agent_pos_state", "--env.observation_height=32",
         "--env.observation_width=32", "--env.episode_length=4", "--env.visualization_height=32",
         "--env.visualization_width=32", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={ev}"],
        capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    info = json.loads((ev / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
