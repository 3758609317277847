"""Gymnasium-Robotics through the generic gym route: the MuJoCo compatibility fix, and a Fetch env
steered end to end (goal-dict observations mapped, a scripted metric preference, datasets and
checkpoints written and reloaded)."""

from __future__ import annotations

import json

import numpy as np

import lerobot_prefpi  # noqa: F401
from helpers import features_of, tiny_diffusion_backbone
from lerobot_prefpi.envs.gym_robotics import import_gymnasium_robotics, joint_type_check_broken
from lerobot_prefpi.steering.config import GymTargetConfig, SteerConfig
from lerobot_prefpi.steering.loop import SteeringRun
from lerobot_prefpi.steering.preferences import MetricPreference
from lerobot_prefpi.steering.targets import closing_all, make_gym_targets, make_targets

OBS_MAP = {"observation": "agent_pos", "desired_goal": "environment_state"}
# Dense reward (return = -sum of distances: a metric worth ranking), through --gym.kwargs.
FETCH = GymTargetConfig(id="FetchReach-v4", package="gymnasium_robotics", obs_map=OBS_MAP,
                        kwargs={"reward_type": "dense"}, task="reach the goal", fps=25)


def easy(targets):
    """A 30 cm success radius (FetchReach hard-codes 5 cm), so every rollout of the untrained policy
    succeeds at once and the fine-tune has data."""
    for t in targets:
        t.env.unwrapped.distance_threshold = 0.3
    return targets


def test_the_joint_type_fix_is_applied_only_where_needed():
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    import_gymnasium_robotics()
    import_gymnasium_robotics()  # idempotent
    patched = mujoco_utils.mujoco is not mujoco
    assert patched is joint_type_check_broken(mujoco)
    if patched:
        assert mujoco_utils.mujoco.mj_name2id is mujoco.mj_name2id  # everything else is MuJoCo's
        assert np.int32(int(mujoco.mjtJoint.mjJNT_HINGE)) in (mujoco_utils.mujoco.mjtJoint.mjJNT_HINGE,)
    import gymnasium as gym

    env = gym.make("FetchPickAndPlace-v4")  # its reset sets joint positions through mujoco_utils
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (25,) and obs["desired_goal"].shape == (3,)
    env.close()


def test_fetch_steered_end_to_end(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefpi.steering.checkpoints import load_policy
    from lerobot_prefpi.steering.datasets import write_iteration_dataset
    from lerobot_prefpi.steering.rollout import rollout_episodes

    # A tiny random base policy whose features and stats come from random-action episodes through
    # the same mapping the driver uses.
    rng = np.random.default_rng(0)
    with closing_all(make_gym_targets(FETCH, 2)) as targets:
        recs = rollout_episodes(targets, lambda b: rng.uniform(-1, 1, (len(b["agent_pos"]), 4)).astype(np.float32),
                                2, tmp_path / "random", seed=0, max_steps=8, progress=False)
    assert recs[0].frames["observation.state"].shape == (8, 10)  # FetchReach's 'observation'
    assert recs[0].frames["observation.environment_state"].shape == (8, 3)  # desired_goal
    write_iteration_dataset(recs, tmp_path / "ds", repo_id="local/fetch", task=FETCH.task, fps=25,
                            rows={r.episode: {"seed": r.seed} for r in recs})
    ds = LeRobotDataset("local/fetch", root=tmp_path / "ds")
    inp, out = features_of(ds)
    bb = tiny_diffusion_backbone(input_features=inp, output_features=out)
    pre, post = make_pre_post_processors(bb, dataset_stats=ds.meta.stats)
    DiffusionPolicy(bb).save_pretrained(tmp_path / "base")
    pre.save_pretrained(tmp_path / "base")
    post.save_pretrained(tmp_path / "base")

    policy = PreTrainedConfig.from_pretrained(tmp_path / "base")
    policy.pretrained_path = tmp_path / "base"
    cfg = SteerConfig(policy=policy, gym=FETCH, preference=MetricPreference(metric="return"), iterations=2,
                      rollouts=4, n_envs=2, post_success_steps=3, output_dir=tmp_path / "steer", progress=False)
    cfg.train.steps, cfg.train.batch_size = 2, 4
    with closing_all(easy(make_targets(cfg))) as targets:
        history = SteeringRun(cfg, targets, cfg.preference.build()).run()
    assert [h["success_rate"] for h in history] == [1.0, 1.0]
    for k in range(2):
        d = tmp_path / "steer" / f"iter_{k:03d}"
        ranking = json.loads((d / "ranking.json").read_text())
        returns = [ranking["scores"][str(e)] for e in ranking["order"]]
        assert ranking["source"] == "metric:return" and returns == sorted(returns, reverse=True)
        data = LeRobotDataset(cfg.dataset.repo_id, root=d / "dataset")
        assert data.num_episodes == 4 and list(data.meta.episodes["prefpi/iteration"]) == [k] * 4
        assert all(n == 4 for n in data.meta.episodes["length"])  # the success step + 3 post-success frames
        assert data[0]["observation.state"].shape == (10,)
        assert json.loads((d / "train.json").read_text())["steps"] == 2
    reloaded, pre2, post2 = load_policy(tmp_path / "steer" / "iter_001" / "pretrained_model")
    assert reloaded.config.type == "prefpi" and reloaded.config.guidance.scale == 5.0
    assert set(reloaded.config.input_features) == {"observation.state", "observation.environment_state"}

    with closing_all(make_gym_targets(FETCH, 1)) as (target,):
        assert target.env.unwrapped.reward_type == "dense"  # --gym.kwargs reach the env
