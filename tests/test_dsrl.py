"""DSRL (--method=dsrl): the noise actor in the policy, its checkpoint, the DSRL-NA trainer on a toy target, and the
driver end to end with a crash and resume."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import lerobot_prefpi  # noqa: F401
from helpers import tiny_diffusion_backbone
from lerobot_prefpi.policy.noise_actor import NoiseActor, NoiseActorConfig
from lerobot_prefpi.steering import dsrl
from lerobot_prefpi.steering.settings import DSRLSettings


def tiny_policy(scheduler="DDIM"):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(3,)),
              "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(2,))}
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
    backbone = tiny_diffusion_backbone(noise_scheduler_type=scheduler, input_features=inputs, output_features=outputs)
    config = PrefPIConfig(backbone=backbone, input_features=inputs, output_features=outputs,
                          guidance=CFGConfig(scale=0.0), device="cpu", condition_embed_dim=8)
    torch.manual_seed(0)
    return PrefPIPolicy(config).eval()


def obs_batch(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(b, 3, generator=g),
            "observation.environment_state": torch.randn(b, 2, generator=g)}


def features(policy, batch):
    """The observation features the policy's sampler sees on its first chunk (the history: the first frame twice)."""
    hist = {k: torch.stack([v, v], dim=1) for k, v in batch.items()}
    return policy.guidance_features(hist)


def test_noise_actor_log_prob_is_the_squashed_gaussians_and_an_untrained_actor_draws_near_n01():
    torch.manual_seed(0)
    cfg = NoiseActorConfig(feature_dim=5, horizon=4, action_dim=2, hidden_dim=16, magnitude=1.5)
    actor = NoiseActor(cfg)
    with torch.no_grad():
        actor.mu.bias.normal_()
        actor.log_std.bias.normal_(std=0.3)
    x = torch.randn(7, 5)
    w, log_prob = actor.sample(x)
    assert w.shape == (7, 4, 2) and log_prob.shape == (7,) and float(w.detach().abs().max()) < 1.5
    mu, log_std = actor._heads(x)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Independent(torch.distributions.Normal(mu, log_std.exp()), 1),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(0.0, 1.5)])
    torch.testing.assert_close(log_prob, dist.log_prob(w.flatten(1)), atol=2e-3, rtol=1e-4)
    fresh = NoiseActor(cfg)
    with torch.no_grad():
        draws = fresh.sample(torch.randn(4000, 5))[0]
    assert abs(float(draws.mean())) < 0.05 and 0.6 < float(draws.std()) < 1.0  # 1.5 tanh(N(0, 1))
    with pytest.raises(ValueError, match=r"reads \(batch, 5\) observation features, got shape \(2, 4\)"):
        fresh(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"`noise_actor.magnitude` must be a finite number > 0, got 0"):
        NoiseActorConfig(feature_dim=5, horizon=4, action_dim=2, magnitude=0)


def test_the_policy_samples_from_its_actors_noise_and_decode_noise_is_that_chunk(tmp_path):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    policy = tiny_policy()
    batch = obs_batch()
    feats = features(policy, batch)
    noise = torch.randn(3, policy.config.backbone.horizon, 2, generator=torch.Generator().manual_seed(3))

    def chunk_of(p, noise=None):  # one chunk through LeRobot's select_action: (B, n_action_steps, A)
        p.reset()
        return torch.stack([p.select_action({k: v.clone() for k, v in batch.items()}, noise=noise)
                            for _ in range(p.config.backbone.n_action_steps)], 1)

    chunk = chunk_of(policy, noise)
    # decode_noise runs the same chain from features: the executed part equals the policy's chunk
    decoded = dsrl.executed(policy, dsrl.decode_noise(policy, feats, noise)).view_as(chunk)
    torch.testing.assert_close(decoded, chunk)

    actor = dsrl.new_actor(policy, feats.shape[1], DSRLSettings(hidden_dim=16, layers=1, deterministic=True))
    with torch.no_grad():
        actor.mu.bias.normal_()
    policy.set_noise_actor(actor)
    assert policy.config.noise_actor == actor.config
    actions = chunk_of(policy)
    expected = dsrl.executed(policy, dsrl.decode_noise(policy, feats, actor.mode(feats))).view_as(actions)
    torch.testing.assert_close(actions, expected)
    # an explicit noise still wins over the actor's
    torch.testing.assert_close(chunk_of(policy, noise), chunk)

    # the checkpoint carries the actor: from_pretrained acts the same
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = PrefPIPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config.noise_actor == actor.config
    torch.testing.assert_close(chunk_of(loaded), actions)
    # a plain policy of the same weights (no actor) samples N(0, I): other actions
    policy.set_noise_actor(None)
    assert policy.config.noise_actor is None
    assert not torch.allclose(chunk_of(policy), actions)


def test_chunk_transitions_cut_an_episode_at_the_chunk_boundaries():
    feats = torch.arange(10.0).view(10, 1)
    actions = torch.arange(10.0).view(10, 1) * 10
    rewards = torch.ones(10)
    t = dsrl.chunk_transitions(feats, actions, rewards, n=4, discount=0.5)
    assert t.states.flatten().tolist() == [0, 4, 8]
    assert t.next_states.flatten().tolist() == [4, 8, 9]
    assert t.done.tolist() == [0, 0, 1]
    assert t.actions.tolist() == [[0, 10, 20, 30], [40, 50, 60, 70], [80, 90, 90, 90]]  # the last repeats
    assert t.rewards.tolist() == [1.875, 1.875, 1.5]  # 1 + .5 + .25 + .125; the last chunk's 2 frames only


def test_dsrl_raises_the_reward_of_the_decoded_chunks_on_a_toy_target():
    """Rewards that prefer a high first action dimension (of the executed chunk): after training, the chunks the
    frozen policy decodes from the actor's noise score higher than those from N(0, I), where the rollouts were."""
    policy = tiny_policy()
    g = torch.Generator().manual_seed(0)
    states = features(policy, obs_batch(b=200, seed=2))
    noise = torch.randn(200, policy.config.backbone.horizon, 2, generator=g)
    chunks = dsrl.executed(policy, dsrl.decode_noise(policy, states, noise))  # what the base executed there
    first = chunks.view(200, -1, 2)[..., 0].mean(1)
    rewards = (first - first.mean()) / first.std()
    transitions = dsrl.Transitions(states=states, actions=chunks, rewards=rewards, next_states=states,
                                   done=torch.ones(200))
    settings = DSRLSettings(steps=300, batch_size=64, hidden_dim=64, layers=2, lr=1e-3, target_refresh=100)

    def reward_of(s, chunk):
        executed_first = dsrl.executed(policy, chunk).view(len(s), -1, 2)[..., 0].mean(1)
        return (executed_first - first.mean()) / first.std()

    actor, report, losses = dsrl.train_noise_actor(policy, transitions, settings, seed=0, reward_of=reward_of)
    assert report["transitions"] == 200 and report["decoded_pool"] == 200 * settings.pool_noises
    assert len(losses) == settings.steps and all(math.isfinite(v) for v in losses)
    assert report["reward_actor"] > report["reward_base"] + 0.5, report
    assert report["noise_critic_actor_minus_base"] > 0, report
    assert not any(p.requires_grad for p in actor.parameters())
    # warm-started on other states, the actor keeps its standardisation (its function) and the given one is untouched
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    shifted = dsrl.Transitions(states=states + 3.0, actions=chunks, rewards=rewards, next_states=states + 3.0,
                               done=torch.ones(200))
    again, _, _ = dsrl.train_noise_actor(policy, shifted, DSRLSettings(steps=5, batch_size=16, hidden_dim=64,
                                                                       target_refresh=5), seed=1, actor=actor)
    torch.testing.assert_close(again.feature_mean, before["feature_mean"])
    assert all(torch.equal(actor.state_dict()[k], v) for k, v in before.items())


def test_dsrl_settings_and_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match=r"`dsrl.discount` must be a finite number in \[0, 1\), got 1.0"):
        DSRLSettings(discount=1.0)
    with pytest.raises(ValueError, match=r"`dsrl.steps` must be an integer >= 1, got 0"):
        DSRLSettings(steps=0)
    with pytest.raises(ValueError, match=r"`dsrl.target_entropy` must be a finite number or null"):
        DSRLSettings(target_entropy=float("nan"))
    policy = tiny_policy(scheduler="DDPM")
    with pytest.raises(ValueError, match=r"--method=dsrl needs a deterministic sampler \(DDIM\).* DDPM"):
        dsrl.decode_noise(policy, torch.zeros(1, 10), torch.zeros(1, 8, 2))


# ---- through the driver ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    from helpers import widowx_base_policy

    return widowx_base_policy(tmp_path_factory.mktemp("widowx_dsrl"))


def test_dsrl_through_the_driver_resumes_and_deploys_a_loadable_checkpoint(base, tmp_path, monkeypatch):
    """Two iterations of --method=dsrl: each trains the noise actor after the reward model (iteration 1's warm-started
    from pi_1's actor), keeps the starting policy's weights, writes dsrl.json and the metrics; a crash in iteration
    1's training resumes without a ranking asked twice; the checkpoint loads with its actor."""
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from test_steering_e2e import CountingSource, Crash, _crash_once, make_cfg, rankings_dir, run

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"

    def dsrl_cfg(resume=False):
        from lerobot.configs.policies import PreTrainedConfig

        policy = PreTrainedConfig.from_pretrained(base)
        policy.pretrained_path, policy.noise_scheduler_type = base, "DDIM"
        c = make_cfg(base, out, resume=resume)
        c.policy, c.method = policy, "dsrl"
        c.reward_model.fit, c.reward_model.steps = True, 20
        c.dsrl.steps, c.dsrl.batch_size, c.dsrl.hidden_dim, c.dsrl.pool_noises = 30, 16, 16, 2
        c.dsrl.target_refresh = 10
        c.validate()
        return c

    with monkeypatch.context() as m:
        _crash_once(m, dsrl, "train_noise_actor", after_calls=1)  # iteration 1's training dies
        with pytest.raises(Crash):
            run(dsrl_cfg(), src)
    assert (out / "iter_000" / "dsrl.json").is_file() and not (out / "iter_001" / "train.json").exists()
    run(dsrl_cfg(resume=True), src)
    assert src.calls == 2
    start = PrefPIPolicy.from_backbone_pretrained(base)
    for k in range(2):
        d = out / f"iter_{k:03d}"
        report = json.loads((d / "dsrl.json").read_text())
        assert report["warm_started"] == (k > 0) and report["episodes"] == 4 * (k + 1)
        metrics = json.loads((d / "metrics.json").read_text())
        assert metrics["dsrl"]["transitions"] == report["transitions"] > 0
        policy = PrefPIPolicy.from_pretrained(d / "pretrained_model")
        assert policy.config.noise_actor is not None and policy.config.guidance.scale == 0.0
        own = policy.backbone.state_dict()
        for key, value in start.backbone.state_dict().items():  # the diffusion policy stays frozen
            if key.startswith("diffusion.unet.") or key.startswith("diffusion.rgb_encoder"):
                torch.testing.assert_close(own[key], value)


def test_dsrl_config_errors(base, tmp_path):
    from test_steering_e2e import make_cfg

    c = make_cfg(base, tmp_path / "x")
    c.method = "dsrl"
    with pytest.raises(ValueError, match=r"`method=dsrl` needs a DDIM sampler .* got 'DDPM'"):
        c.validate()
    c.policy.noise_scheduler_type = "DDIM"
    with pytest.raises(ValueError, match=r"`method=dsrl` learns from the preference reward model's rewards: set "
                                         r"`reward_model.fit=true`"):
        c.validate()
    c.reward_model.fit, c.train.reference_weight = True, 0.1
    with pytest.raises(ValueError, match=r"`train.reference_weight` .* `method=dsrl` trains no policy weights"):
        c.validate()
