"""The driver's fine-tune with the paper's LoRA preset on a tiny pi0.5 (CPU): only the preset's
parameters train, the checkpoint is merged (loads without peft) and acts as the in-memory policy,
and an untrained preset leaves LeRobot's sampling bit for bit unchanged."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from lerobot_prefpi.steering.settings import TrainSettings
from lerobot_prefpi.steering.train import training_view
from test_policy_flow import assets, make_policy, noise_for, observations, plain_twin, predict_plain, with_prompt  # noqa: F401

TASK = "push the block"


def preset_parameter(name: str) -> bool:
    return "lora_" in name or "modules_to_save" in name


def train_step(model, batch):
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=1e-2)
    loss, _ = model(batch)
    loss.backward()
    return opt, loss


def training_batch(assets, policy):  # noqa: F811
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=assets["ds"].meta.stats)
    ds = assets["ds"]
    frames = [ds[i] for i in (0, 13, 26)]
    keys = ("observation.state", "observation.environment_state", "observation.images.cam", "action")
    batch = {k: torch.stack([f[k] for f in frames]) for k in keys}
    batch["action"] = batch["action"][:, None].repeat(1, policy.config.backbone.chunk_size, 1)
    batch["task"] = [f["task"] for f in frames]
    return pre(batch)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_only_the_presets_parameters_train_and_the_merge_is_a_plain_checkpoint(assets, kind, tmp_path):  # noqa: F811
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    policy = make_policy(assets, kind).train()
    names_before = set(dict(policy.named_parameters()))
    with training_view(policy, TrainSettings(peft="auto", bf16=False), "test") as model:
        assert model is not policy  # the peft wrapper
        opt, _ = train_step(model, training_batch(assets, policy))
        grads = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
        assert grads and all(preset_parameter(n) for n in grads), sorted(grads)[:5]
        frozen_with_grad = [n for n, p in model.named_parameters() if not preset_parameter(n) and p.grad is not None]
        assert not frozen_with_grad, frozen_with_grad[:5]
        for group in opt.param_groups:  # move the LoRA weights off their zero start
            for p in group["params"]:
                p.data.add_(0.05 * torch.randn_like(p))
    assert set(dict(policy.named_parameters())) == names_before  # merged: LeRobot's own module tree
    policy.eval().save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    reloaded = PrefPIPolicy.from_pretrained(tmp_path).eval()
    assert not any("lora" in k for k in reloaded.state_dict())
    batch, noise = observations(assets, policy), noise_for(policy)
    torch.testing.assert_close(reloaded.predict_action_chunk(batch, noise=noise),
                               policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=0)
    assert saved["type"] == "prefpi"


def test_an_untrained_preset_samples_as_lerobot_does_at_w0_and_w1(assets):  # noqa: F811
    policy = make_policy(assets, "pi05")
    plain = plain_twin(policy)
    batch, noise = observations(assets, policy), noise_for(policy)
    with training_view(policy, TrainSettings(peft="paper", bf16=False), "test") as model:
        model.eval()
        for scale, branch in ((0.0, "uncond"), (1.0, "cond")):
            policy.config.guidance.scale = scale
            ours = model.predict_action_chunk(batch, noise=noise)
            theirs = predict_plain(plain, with_prompt(batch, branch), noise)
            torch.testing.assert_close(ours, theirs[:, :, : ours.shape[-1]], rtol=0, atol=0)


def test_peft_choices_and_backbones(assets):  # noqa: F811
    from helpers import tiny_diffusion_backbone
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.steering.train import uses_lora

    with pytest.raises(ValueError, match="train.peft"):
        TrainSettings(peft="qlora")
    inp, out = {k: v for k, v in make_policy(assets, "pi05").config.input_features.items()
                if k != "observation.images.cam"}, make_policy(assets, "pi05").config.output_features
    diffusion = PrefPIPolicy(PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out))
    assert not uses_lora(diffusion, TrainSettings(peft="auto"))  # diffusion: a full fine-tune
    with pytest.raises(ValueError, match="LoRA preset of the pi0 / pi05"):
        uses_lora(diffusion, TrainSettings(peft="paper"))
    assert uses_lora(make_policy(assets, "pi05"), TrainSettings(peft="auto"))
    assert not uses_lora(make_policy(assets, "pi05"), TrainSettings(peft="none"))


class ImageTarget(gym.Env):
    """What the tiny flow policies see: a 32 px camera, a 4-D state, a 3-D env state; 2-D actions."""

    metadata = {"render_fps": 10}

    def __init__(self):
        self.observation_space = spaces.Dict({
            "agent_pos": spaces.Box(-1, 1, (4,), np.float32), "environment_state": spaces.Box(-1, 1, (3,), np.float32),
            "cam": spaces.Box(0, 255, (32, 32, 3), np.uint8)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return {"agent_pos": self.np_random.uniform(-1, 1, 4).astype(np.float32),
                "environment_state": self.np_random.uniform(-1, 1, 3).astype(np.float32),
                "cam": self.np_random.integers(0, 255, (32, 32, 3), dtype=np.uint8)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(-np.abs(action).sum()), False, self.t >= 6, {"is_success": self.t >= 4}


def test_two_steering_iterations_with_the_preset_end_to_end(assets, tmp_path):  # noqa: F811
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors
    from lerobot_prefpi.steering.config import GymTargetConfig, SteerConfig
    from lerobot_prefpi.steering.loop import SteeringRun
    from lerobot_prefpi.steering.preferences import MetricPreference
    from lerobot_prefpi.steering.targets import closing_all, make_targets

    gym_id = "prefpi_test/ImageTarget-v0"
    if gym_id not in gym.registry:
        gym.register(gym_id, entry_point=ImageTarget)
    start = make_policy(assets, "pi05")
    pre, post = make_prefpi_pre_post_processors(start.config, dataset_stats=assets["ds"].meta.stats)
    for obj in (start, pre, post):
        obj.save_pretrained(tmp_path / "start")
    policy_cfg = PreTrainedConfig.from_pretrained(tmp_path / "start")
    policy_cfg.pretrained_path = tmp_path / "start"
    gcfg = GymTargetConfig(id=gym_id, task=TASK, obs_map={"agent_pos": "agent_pos",
                                                          "environment_state": "environment_state",
                                                          "cam": "pixels/cam"})
    cfg = SteerConfig(policy=policy_cfg, gym=gcfg, preference=MetricPreference(metric="return"), iterations=2,
                      rollouts=2, n_envs=2, post_success_steps=1, output_dir=tmp_path / "steer", progress=False)
    cfg.train.steps, cfg.train.batch_size = 2, 2
    with closing_all(make_targets(cfg)) as targets:
        history = SteeringRun(cfg, targets, cfg.preference.build()).run()
    assert [h["train"]["steps"] for h in history] == [2, 2]
    last = tmp_path / "steer" / "iter_001" / "pretrained_model"
    saved = json.loads((last / "config.json").read_text())
    assert saved["backbone"]["dtype"] == "bfloat16"  # the preset's bf16 compute, recorded
    reloaded = PrefPIPolicy.from_pretrained(last)
    assert not any("lora" in k for k in reloaded.state_dict())
    assert reloaded.backbone.model.paligemma_with_expert.gemma_expert.model.layers[0].mlp.up_proj.weight.dtype \
        == torch.bfloat16
