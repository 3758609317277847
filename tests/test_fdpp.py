"""FDPP (--method=fdpp): DPPO's chain steps, the recorded stochastic chain, the PPO loss at its first update, the
advantages, and the driver end to end with a crash and resume."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi.steering import fdpp
from lerobot_prefpi.steering.settings import FDPPSettings
from test_dsrl import features, obs_batch, tiny_policy


def test_ddim_mean_is_the_schedulers_step_at_every_timestep():
    policy = tiny_policy()
    model = policy.backbone.diffusion
    model.noise_scheduler.set_timesteps(model.num_inference_steps)
    g = torch.Generator().manual_seed(0)
    for t in model.noise_scheduler.timesteps:
        x = 2 * torch.randn(5, 8, 2, generator=g)  # large enough that clip_sample acts
        eps = torch.randn(5, 8, 2, generator=g)
        expected = model.noise_scheduler.step(eps, t, x).prev_sample
        got = fdpp.ddim_mean(model, x, torch.full((5,), int(t)), eps)
        torch.testing.assert_close(got, expected)


def test_the_recorded_chain_ends_in_the_executed_chunk_and_the_sampler_is_restored():
    policy = tiny_policy()
    batch = obs_batch()

    def chunk_of():
        policy.reset()
        return torch.stack([policy.select_action({k: v.clone() for k, v in batch.items()}) for _ in range(4)], 1)

    torch.manual_seed(5)
    plain = chunk_of()
    with fdpp.recording_chains(policy, std=1e-9) as recorder:  # a vanishing std: the deterministic chain
        torch.manual_seed(5)
        recorded = chunk_of()
    (chain,) = recorder.batches[0]
    steps = policy.config.backbone.num_inference_steps
    assert chain.shape == (3, steps + 1, policy.config.backbone.horizon, 2)
    torch.testing.assert_close(recorded, plain, atol=1e-5, rtol=1e-5)
    start = policy.config.backbone.n_obs_steps - 1
    torch.testing.assert_close(chain[:, -1, start:start + 4], recorded)  # the chain's last sample is executed
    assert "conditional_sample" not in vars(policy.backbone.diffusion)  # the class's sampler is back
    with fdpp.recording_chains(policy, std=0.5) as recorder:
        torch.manual_seed(5)
        noisy = chunk_of()
    assert not torch.allclose(noisy, plain)


def ppo_batch(policy, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    model = policy.backbone.diffusion
    model.noise_scheduler.set_timesteps(model.num_inference_steps)
    feats = features(policy, obs_batch(b=n, seed=seed + 1))
    samples = torch.randn(n, 8, 2, generator=g)
    targets = torch.randn(n, 8, 2, generator=g)
    timesteps = model.noise_scheduler.timesteps[torch.randint(len(model.noise_scheduler.timesteps), (n,),
                                                              generator=g)].long()
    with torch.no_grad():
        old = fdpp.gaussian_log_prob(targets, fdpp.step_means(policy, feats, samples, timesteps), 0.1)
    return fdpp.PPOBatch(features=feats, samples=samples, targets=targets, timesteps=timesteps, old_log_prob=old,
                         advantages=torch.randn(n, generator=g))


def test_dppo_at_its_first_update_is_the_plain_policy_gradient_and_its_kl_is_zero_at_the_base():
    policy = tiny_policy().train()
    base = copy.deepcopy(policy).eval().requires_grad_(False)
    settings = FDPPSettings(exploration_std=0.1, clip=0.01, kl_weight=0.5)
    batch = ppo_batch(policy)
    loss, info = fdpp.dppo_loss(policy, base, batch, settings)
    assert info["ratio"] == pytest.approx(1.0, abs=1e-6) and info["kl"] == pytest.approx(0.0, abs=1e-10)
    assert info["pg"] == pytest.approx(-float(batch.advantages.mean()), abs=1e-5)
    params = [p for p in policy.parameters() if p.requires_grad]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    log_prob = fdpp.gaussian_log_prob(batch.targets, fdpp.step_means(policy, batch.features, batch.samples,
                                                                      batch.timesteps), 0.1)
    reinforce = torch.autograd.grad(-(batch.advantages * log_prob).mean(), params, allow_unused=True)
    compared = 0
    for a, b in zip(grads, reinforce, strict=True):
        if a is None:
            assert b is None
            continue
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-4)
        compared += int(a.abs().sum() > 0)
    assert compared > 3
    # away from the base, the KL term is positive and grows with the distance
    with torch.no_grad():
        for p in policy.backbone.diffusion.unet.parameters():
            p.add_(0.01 * torch.randn_like(p))
    _, near = fdpp.dppo_loss(policy, base, batch, settings)
    with torch.no_grad():
        for p in policy.backbone.diffusion.unet.parameters():
            p.add_(0.05 * torch.randn_like(p))
    _, far = fdpp.dppo_loss(policy, base, batch, settings)
    assert 0 < near["kl"] < far["kl"]


def test_returns_and_gae_over_two_episodes():
    rewards = torch.tensor([1.0, 1.0, 1.0, 2.0, 0.0])
    done = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0])
    assert fdpp.discounted_returns(rewards, done, 0.5).tolist() == [1.75, 1.5, 1.0, 2.0, 0.0]
    values = torch.tensor([0.5, 0.5, 0.5, 1.0, 1.0])
    adv = fdpp.gae(rewards, values, done, gamma=0.5, lam=1.0)  # lambda = 1: the Monte-Carlo return minus V
    torch.testing.assert_close(adv, fdpp.discounted_returns(rewards, done, 0.5) - values)
    adv0 = fdpp.gae(rewards, values, done, gamma=0.5, lam=0.0)  # lambda = 0: the one-step TD error
    torch.testing.assert_close(adv0, torch.tensor([1.0 + 0.25 - 0.5, 1.0 + 0.25 - 0.5, 0.5, 2.0 + 0.5 - 1.0, -1.0]))


def test_episode_decisions_take_their_rows_of_the_batch_chains():
    chains = [torch.full((2, 3, 8, 2), float(m)) + torch.arange(2.0).view(2, 1, 1, 1) * 10 for m in range(3)]
    d = fdpp.episode_decisions(torch.arange(9.0).view(9, 1), torch.ones(9), chains, row=1, n=4, discount=1.0,
                               episode=7)
    assert d.features.flatten().tolist() == [0, 4, 8] and d.done.tolist() == [0, 0, 1]
    assert d.rewards.tolist() == [4, 4, 1] and d.episode.tolist() == [7, 7, 7]
    assert d.chains[:, 0, 0, 0].tolist() == [10, 11, 12]
    with pytest.raises(ValueError, match=r"online rollout 7 has 9 frames \(3 chunks\) but 2 recorded chains"):
        fdpp.episode_decisions(torch.zeros(9, 1), torch.ones(9), chains[:2], row=0, n=4, discount=1.0, episode=7)


def test_fdpp_settings_errors_name_the_field():
    with pytest.raises(ValueError, match=r"`fdpp.clip` must be a finite number > 0, got 0"):
        FDPPSettings(clip=0)
    with pytest.raises(ValueError, match=r"`fdpp.online_rollouts` must be an integer >= 1, got 0"):
        FDPPSettings(online_rollouts=0)
    with pytest.raises(ValueError, match=r"`fdpp.gae_lambda` must be a finite number in \[0, 1\], got 1.5"):
        FDPPSettings(gae_lambda=1.5)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    from helpers import widowx_base_policy

    return widowx_base_policy(tmp_path_factory.mktemp("widowx_fdpp"))


def test_fdpp_through_the_driver_resumes_and_deploys_a_fine_tuned_checkpoint(base, tmp_path, monkeypatch):
    """Two iterations of --method=fdpp: each rolls out its online rollouts apart from the labelled ones, fine-tunes the
    denoiser by DPPO on the reward model's rewards and writes fdpp.json and the metrics; a crash in iteration 1's
    update resumes (its online rollouts again) without a ranking asked twice; the checkpoint loads and differs from
    pi_0's weights."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from test_steering_e2e import CountingSource, Crash, _crash_once, make_cfg, rankings_dir, run

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"

    def cfg(resume=False):
        policy = PreTrainedConfig.from_pretrained(base)
        policy.pretrained_path, policy.noise_scheduler_type = base, "DDIM"
        c = make_cfg(base, out, resume=resume)
        c.policy, c.method = policy, "fdpp"
        c.reward_model.fit, c.reward_model.steps = True, 20
        c.fdpp.online_rollouts, c.fdpp.epochs, c.fdpp.batch_size, c.fdpp.value_steps = 3, 1, 64, 10
        c.fdpp.lr = 1e-3
        c.validate()
        return c

    with monkeypatch.context() as m:
        _crash_once(m, fdpp, "fdpp_update", after_calls=1)  # iteration 1's update dies
        with pytest.raises(Crash):
            run(cfg(), src)
    assert (out / "iter_000" / "fdpp.json").is_file() and not (out / "iter_001" / "train.json").exists()
    run(cfg(resume=True), src)
    assert src.calls == 2
    start = PrefPIPolicy.from_backbone_pretrained(base).backbone.state_dict()
    for k in range(2):
        d = out / f"iter_{k:03d}"
        report = json.loads((d / "fdpp.json").read_text())
        assert report["online_rollouts"] == 3 and report["online_steps"] == 3 * 20  # 20-step episodes
        assert report["first_ratio"] == pytest.approx(1.0, abs=1e-5) and report["decisions"] == 3 * 5
        assert len(list((d / "online_rollouts").glob("ep_*.json"))) == 3
        assert len(list((d / "rollouts").glob("ep_*.json"))) == 4  # the labelled ones, apart
        metrics = json.loads((d / "metrics.json").read_text())
        assert metrics["fdpp"]["online_steps"] == 60 and metrics["rollouts"] == 4
        policy = PrefPIPolicy.from_pretrained(d / "pretrained_model")
        assert policy.config.guidance.scale == 0.0 and policy.config.noise_actor is None
        own = policy.backbone.state_dict()
        unet = [key for key in start if key.startswith("diffusion.unet.")]
        assert any(not torch.equal(own[key], start[key]) for key in unet)


def test_fdpp_config_errors(base, tmp_path):
    from test_steering_e2e import make_cfg

    c = make_cfg(base, tmp_path / "x")
    c.method = "fdpp"
    with pytest.raises(ValueError, match=r"`method=fdpp` needs a DDIM sampler .* got 'DDPM'"):
        c.validate()
    c.policy.noise_scheduler_type = "DDIM"
    with pytest.raises(ValueError, match=r"`method=fdpp` learns from the preference reward model's rewards"):
        c.validate()
    c.reward_model.fit, c.train.reference_weight = True, 0.1
    with pytest.raises(ValueError, match=r"`method=fdpp` has its own KL term toward pi_0 \(`fdpp.kl_weight`\)"):
        c.validate()


def test_the_value_head_fits_returns_of_any_size():
    """Returns in the tens (the reward model's chunk sums over an episode) that the features decide: the value head,
    fit in standardised units, explains most of their variance, and one PPO epoch runs on the advantages."""
    policy = tiny_policy()
    base = copy.deepcopy(policy).eval().requires_grad_(False)
    n, steps = 60, policy.config.backbone.num_inference_steps
    feats = features(policy, obs_batch(b=n, seed=4))
    done = torch.zeros(n)
    done[4::5] = 1.0  # 12 episodes of 5 decisions
    rewards = 20.0 + 10.0 * torch.tanh(feats[:, 0])
    decisions = fdpp.Decisions(features=feats, chains=torch.randn(n, steps + 1, 8, 2), rewards=rewards, done=done,
                               episode=torch.arange(n) // 5)
    report, losses = fdpp.fdpp_update(policy, base, decisions, FDPPSettings(epochs=1, batch_size=64), seed=0)
    assert report["return_mean"] > 20 and report["value_explained_variance"] > 0.5, report
    assert report["samples"] == n * steps and len(losses) == -(-n * steps // 64)
