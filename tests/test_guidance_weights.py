"""The learned guidance weights m(s, d): the estimator on synthetic data, the weighted combination, the
one-branch path, and the weights' trip through a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import lerobot_prefpi  # noqa: F401  (registers the configs)
from helpers import features_of, tiny_dataset, tiny_diffusion_backbone
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
from lerobot_prefpi.policy.guidance import CFGConfig, make_guider
from lerobot_prefpi.policy.guidance_weights import GuidanceWeights, GuidanceWeightsConfig, fit_guidance_weights

N_EP, LEN, PREF = 40, 50, 12


def synthetic_episodes(seed=0):
    """40 episodes of 50 frames of one task: a 2-D state that every episode moves through from left to right
    (its phases: s0 from about -1 to 1.5) along its own path (its scene: a start and a slant in s1), 3 action
    dims that depend on the state alone (plus noise)."""
    g = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(N_EP):
        start = np.array([g.uniform(-1.2, -0.8), g.uniform(-0.5, 0.5)])
        angle = g.uniform(-0.3, 0.3)
        s = start + 2.5 * np.linspace(0, 1, LEN)[:, None] * np.array([np.cos(angle), np.sin(angle)])
        y = np.stack([np.sin(s[:, 0]), s[:, 1] ** 2, 0.5 * s[:, 0] * s[:, 1]], 1) + 0.05 * g.standard_normal((LEN, 3))
        xs.append(s)
        ys.append(y)
    return xs, ys


def fit(xs, ys, preferred, seed=1):
    """m fit on all 40 episodes: D+ = ``preferred``, the accepted episodes all, 16 random stand-ins for D+."""
    g = np.random.default_rng(seed)
    cfg = GuidanceWeightsConfig(feature_dim=2, action_dim=3, regions=8)
    mask = lambda ids: torch.tensor(np.isin(np.arange(N_EP), ids))  # noqa: E731
    draws = [mask(g.choice(N_EP, PREF, replace=False)) for _ in range(16)]
    x = torch.tensor(np.concatenate(xs), dtype=torch.float32)
    y = torch.tensor(np.concatenate(ys), dtype=torch.float32)
    episode = torch.arange(N_EP).repeat_interleave(LEN)
    module, report = fit_guidance_weights(cfg, x, y, episode, mask(preferred), torch.ones(N_EP, dtype=torch.bool),
                                          draws, seed=seed)
    return module, report, x


def test_a_random_subset_as_preferred_gives_weights_near_zero():
    xs, ys = synthetic_episodes()
    preferred = sorted(np.random.default_rng(7).choice(N_EP, PREF, replace=False))
    module, report, states = fit(xs, ys, preferred)
    assert float(module(states).mean()) < 0.05, report.to_json()
    assert max(max(row) for row in report.weights) < 0.5


def test_a_preference_in_one_dimension_over_one_region_is_found_there():
    xs, ys = synthetic_episodes()
    preferred = sorted(np.random.default_rng(7).choice(N_EP, PREF, replace=False))
    for e in preferred:
        ys[e][xs[e][:, 0] > 0.3, 1] += 0.5  # D+ asks for more of dim 1, only where s0 > 0.3
    module, report, states = fit(xs, ys, preferred)
    m = module(states)  # at the states the episodes visit
    inside, outside = states[:, 0] > 0.6, states[:, 0] < -0.3
    assert float(m[inside, 1].mean()) > 0.4, m[inside, 1].mean()
    assert float(m[outside, 1].mean()) < 0.1, m[outside, 1].mean()
    assert float(m[:, [0, 2]].mean()) < 0.05


def test_the_weighted_combination_is_w_per_entry():
    u, c = torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    g = make_guider(CFGConfig(scale=5.0))
    m = torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.0, 1.0]])
    g.observe()
    g.weigh(m)
    assert g.branches(0, 10) == (True, True)
    w = 1 + 4 * m[:, None, :]
    torch.testing.assert_close(g.combine(u, c, 0, 10), u + w * (c - u))
    g.weigh(torch.zeros(2, 3))
    assert g.branches(0, 10) == (False, True)
    assert g.combine(None, c, 0, 10) is c
    g.weigh(torch.ones(2, 3))
    torch.testing.assert_close(g.combine(u, c, 0, 10), u + 5 * (c - u), rtol=0, atol=0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")


def make_policy(dataset):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inp, out = features_of(dataset)
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out,
                       condition_embed_dim=8, device="cpu", guidance=CFGConfig(scale=5.0))
    policy = PrefPIPolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return policy.eval()


def obs_batch(b=3, n_obs=2):
    g = torch.Generator().manual_seed(1)
    return {"observation.state": torch.randn(b, n_obs, 4, generator=g),
            "observation.environment_state": torch.randn(b, n_obs, 3, generator=g)}


class FixedWeights(GuidanceWeights):
    """m = a fixed (B, D) tensor whatever the features (for the sampler's tests)."""

    def __init__(self, config, m):
        super().__init__(config)
        self.m = m

    def forward(self, features):
        return self.m


def chunk(policy, seed=7):
    policy.reset()
    torch.manual_seed(seed)
    return policy.predict_action_chunk(obs_batch())


def test_zero_weights_sample_one_branch_bit_identical_to_the_unguided_chunk(dataset):
    policy = make_policy(dataset)
    features = policy.guidance_features(obs_batch())
    assert features.shape == (3, 14)  # (state 4 + env 3) x 2 observation steps
    cfg = GuidanceWeightsConfig(feature_dim=14, action_dim=2)
    sizes = []
    hook = policy.backbone.diffusion.unet.register_forward_hook(lambda m, i, o: sizes.append(i[0].shape[0]))
    try:
        policy.config.guidance.enabled = False
        unguided = chunk(policy)
        policy.config.guidance.enabled = True
        guided = chunk(policy)
        assert not torch.allclose(guided, unguided, atol=1e-3)
        policy.set_guidance_weights(FixedWeights(cfg, torch.zeros(3, 2)))
        sizes.clear()
        zero = chunk(policy)
        torch.testing.assert_close(zero, unguided, rtol=0, atol=0)
        assert sizes == [3] * policy.backbone.diffusion.num_inference_steps  # one branch at every step
        policy.set_guidance_weights(FixedWeights(cfg, torch.ones(3, 2)))
        sizes.clear()
        torch.testing.assert_close(chunk(policy), guided, rtol=0, atol=1e-6)
        assert sizes == [6] * policy.backbone.diffusion.num_inference_steps
        rows = torch.tensor([[1.0, 1.0], [0.0, 0.0], [1.0, 1.0]])  # the middle sample unguided
        policy.set_guidance_weights(FixedWeights(cfg, rows))
        mixed = chunk(policy)
        torch.testing.assert_close(mixed[[0, 2]], guided[[0, 2]], rtol=0, atol=1e-5)
        torch.testing.assert_close(mixed[1], unguided[1], rtol=0, atol=1e-5)
    finally:
        hook.remove()


def test_fitted_weights_travel_with_the_checkpoint(dataset, tmp_path):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    policy = make_policy(dataset)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 14, generator=g)
    episode = torch.arange(20).repeat_interleave(10)
    preferred = torch.arange(20) < 8
    shift = 3.0 * preferred[episode, None] * torch.tensor([1.0, 0.0])  # D+ differs in dim 0
    y = torch.randn(200, 2, generator=g) + shift
    draws = [torch.randperm(20, generator=g) < 8 for _ in range(8)]
    cfg = GuidanceWeightsConfig(feature_dim=14, action_dim=2, regions=2)
    module, report = fit_guidance_weights(cfg, x, y, episode, preferred, torch.ones(20, dtype=torch.bool), draws)
    policy.set_guidance_weights(module)
    m = module(policy.guidance_features(obs_batch()))
    assert (m[:, 0] > 0.9).all() and (m[:, 1] == 0).all(), report.to_json()
    before = chunk(policy)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = PrefPIPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config.guidance_weights == cfg
    torch.testing.assert_close(loaded.backbone.diffusion.guidance_weights(loaded.guidance_features(obs_batch())), m)
    torch.testing.assert_close(chunk(loaded), before, rtol=0, atol=0)


@pytest.mark.parametrize("kwargs, field", [
    (dict(feature_dim=0, action_dim=2), "guidance_weights.feature_dim"),
    (dict(feature_dim=3, action_dim=2, regions=0), "guidance_weights.regions"),
    (dict(feature_dim=3, action_dim=True), "guidance_weights.action_dim"),
])
def test_bad_weights_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        GuidanceWeightsConfig(**kwargs)


def test_weights_of_another_feature_layout_are_refused():
    module = GuidanceWeights(GuidanceWeightsConfig(feature_dim=5, action_dim=2))
    with pytest.raises(ValueError, match=r"\(batch, 5\) observation features, got shape \(3, 4\)"):
        module(torch.zeros(3, 4))
