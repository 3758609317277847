"""The generic gym route: a goal-dict env (like Gymnasium-Robotics Fetch) through an observation
mapping, steered by a scripted scorer on the episode return."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import lerobot_prefpi  # noqa: F401
from helpers import tiny_diffusion_backbone
from lerobot_prefpi.steering.config import GymTargetConfig, SteerConfig
from lerobot_prefpi.steering.loop import SteeringRun
from lerobot_prefpi.steering.preferences import MetricPreference
from lerobot_prefpi.steering.targets import make_gym_targets, make_targets

GYM_ID = "prefpi_test/PointGoal-v0"


class PointGoal(gym.Env):
    """A 2-D point that should reach a goal; Fetch-style goal-dict observations."""

    metadata = {"render_fps": 10}

    def __init__(self):
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-2, 2, (4,), np.float32),
            "achieved_goal": spaces.Box(-2, 2, (2,), np.float32),
            "desired_goal": spaces.Box(-2, 2, (2,), np.float32)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return {"observation": np.concatenate([self.p, self.v]).astype(np.float32),
                "achieved_goal": self.p.astype(np.float32), "desired_goal": self.g.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.v = self.np_random.uniform(-1, 1, 2), np.zeros(2)
        self.g = self.np_random.uniform(-1, 1, 2)
        return self._obs(), {}

    def step(self, action):
        self.v = 0.1 * np.clip(action, -1, 1)
        self.p = np.clip(self.p + self.v, -2, 2)
        d = float(np.linalg.norm(self.p - self.g))
        return self._obs(), -d, False, False, {"is_success": d < 0.3}


if GYM_ID not in gym.registry:
    gym.register(GYM_ID, entry_point=PointGoal, max_episode_steps=12)


def test_goal_dict_env_through_obs_map(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from helpers import features_of
    from lerobot_prefpi.steering.datasets import write_iteration_dataset
    from lerobot_prefpi.steering.rollout import rollout_episodes

    gcfg = GymTargetConfig(id=GYM_ID, obs_map={"observation": "agent_pos", "desired_goal": "environment_state"},
                           task="reach the goal")
    # A few random-action episodes through the same mapping give the base policy's features and stats.
    targets = make_gym_targets(gcfg, 2)
    rng = np.random.default_rng(0)
    recs = rollout_episodes(targets, lambda b: rng.uniform(-1, 1, (len(b["agent_pos"]), 2)).astype(np.float32), 4,
                            tmp_path / "random", seed=0, max_steps=12, progress=False)
    assert recs[0].frames["observation.state"].shape == (12, 4)  # Fetch-style 'observation' -> state
    assert recs[0].frames["observation.environment_state"].shape == (12, 2)  # desired_goal -> env state
    ds = write_iteration_dataset(recs, tmp_path / "ds", repo_id="local/pg", task="reach the goal", fps=10,
                                 rows={r.episode: {"seed": r.seed} for r in recs})
    ds = LeRobotDataset("local/pg", root=tmp_path / "ds")
    inp, out = features_of(ds)
    bb = tiny_diffusion_backbone(input_features=inp, output_features=out)
    pre, post = make_pre_post_processors(bb, dataset_stats=ds.meta.stats)
    DiffusionPolicy(bb).save_pretrained(tmp_path / "base")
    pre.save_pretrained(tmp_path / "base")
    post.save_pretrained(tmp_path / "base")

    policy = PreTrainedConfig.from_pretrained(tmp_path / "base")
    policy.pretrained_path = tmp_path / "base"
    cfg = SteerConfig(policy=policy, gym=gcfg, preference=MetricPreference(metric="return"), iterations=1,
                      rollouts=4, n_envs=2, top_fraction=0.5, output_dir=tmp_path / "steer", progress=False)
    cfg.train.steps, cfg.train.batch_size = 2, 4
    for t in targets:
        t.close()
    targets = make_targets(cfg)
    SteeringRun(cfg, targets, cfg.preference.build()).run()
    m = json.loads((tmp_path / "steer" / "iter_000" / "metrics.json").read_text())
    ranking = json.loads((tmp_path / "steer" / "iter_000" / "ranking.json").read_text())
    assert "return" in m["metrics"] and ranking["source"] == "metric:return"
    returns = {int(k): v for k, v in ranking["scores"].items()}
    succ = {e: json.loads((tmp_path / f"steer/iter_000/rollouts/ep_{e:04d}.json").read_text())["success"]
            for e in returns}
    ordered_ok = [e for e in ranking["order"] if succ[e]]
    assert [returns[e] for e in ordered_ok] == sorted((returns[e] for e in ordered_ok), reverse=True)
