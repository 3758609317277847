"""The prefpi policy over LeRobot's diffusion policy: branches, guidance, save/load, init."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig

import lerobot_prefpi  # noqa: F401  (registers the configs)
from helpers import TASK, features_of, tiny_dataset, tiny_diffusion_backbone
from lerobot_prefpi.policy.condition import CONDITION_KEY
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
from lerobot_prefpi.policy.guidance import CFGConfig, make_guider
from lerobot_prefpi.policy.sampler import SamplerConfig


@dataclass
class Wrapper:
    policy: PreTrainedConfig | None = None


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")


def make_policy(dataset, scale=5.0, **kw):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inp, out = features_of(dataset)
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out,
                       condition_embed_dim=8, device="cpu", guidance=CFGConfig(scale=scale), **kw)
    policy = PrefPIPolicy(cfg)
    # Make the condition matter: fresh FiLM columns are zero (function-preserving init).
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return policy.eval()


def obs_batch(b=3, n_obs=2):
    g = torch.Generator().manual_seed(1)
    return {
        "observation.state": torch.randn(b, n_obs, 4, generator=g),
        "observation.environment_state": torch.randn(b, n_obs, 3, generator=g),
    }


def sample_with(policy, branch: int | None, noise):
    """Sample one fixed branch (0/1) with LeRobot's own unguided loop (None: guided)."""
    torch.manual_seed(123)  # DDPM steps draw fresh noise: same seed, same draws
    model = policy.backbone.diffusion
    batch = obs_batch()
    if branch is None:
        return model.generate_actions(batch, noise=noise)
    batch[CONDITION_KEY] = torch.full((3,), branch, dtype=torch.long)
    gc = model._prepare_global_conditioning(batch)
    out = super(type(model), model).conditional_sample(3, global_cond=gc, noise=noise)
    return out[:, 1:5]


def test_import_is_cheap():
    code = ("import sys, lerobot_prefpi; "
            "bad=[m for m in sys.modules if m.startswith('lerobot_prefpi') and ('modeling' in m or 'backbones' in m "
            "or 'steering' in m)]; "
            "assert not bad, bad; assert 'mujoco' not in sys.modules; "
            "from lerobot.configs.policies import PreTrainedConfig; "
            "assert 'prefpi' in PreTrainedConfig.get_known_choices()")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_parse_reaches_backbone_options():
    import draccus

    cfg = draccus.parse(Wrapper, args=["--policy.type=prefpi", "--policy.backbone.type=diffusion",
                                       "--policy.backbone.horizon=8", "--policy.backbone.n_action_steps=4",
                                       "--policy.guidance.scale=2.5", "--policy.condition_token=<pref>"])
    assert cfg.policy.backbone.horizon == 8 and cfg.policy.guidance.scale == 2.5
    assert cfg.policy.condition_token == "<pref>"
    # The backbone's options are visible through the wrapper (LeRobot reads these).
    assert cfg.policy.drop_n_last_frames == cfg.policy.backbone.drop_n_last_frames
    assert cfg.policy.action_delta_indices == cfg.policy.backbone.action_delta_indices
    assert len(cfg.policy.action_delta_indices) == 8


@pytest.mark.parametrize("args, field", [
    (["--policy.backbone.type=act"], "backbone"),
    (["--policy.guidance.scale=-1"], "guidance.scale"),
    (["--policy.condition_token="], "condition_token"),
])
def test_bad_config_names_the_field(args, field):
    import draccus

    with pytest.raises(BaseException) as err:
        draccus.parse(Wrapper, args=["--policy.type=prefpi", *args])
    text = "".join(str(e) for e in _chain(err.value))
    assert field in text


def _chain(e):
    while e is not None:
        yield e
        e = e.__cause__ or e.__context__


def test_direct_errors():
    with pytest.raises(ValueError, match=r"guidance.scale.*>= 0.*-0.5"):
        CFGConfig(scale=-0.5)
    with pytest.raises(ValueError, match="condition_token"):
        PrefPIConfig(condition_token="  ")
    with pytest.raises(ValueError, match="guidance.stop"):
        CFGConfig(start=0.5, stop=0.2)


def test_dataset_without_needed_features(dataset):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inp, out = features_of(dataset)
    inp.pop("observation.environment_state")
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out, device="cpu")
    with pytest.raises(ValueError, match=r"observation.environment_state.*got \['observation.state'\]"):
        PrefPIPolicy(cfg)


def test_w0_is_uncond_w1_is_cond(dataset):
    policy = make_policy(dataset)
    noise = torch.randn(3, 8, 2)
    uncond = sample_with(policy, 0, noise)
    cond = sample_with(policy, 1, noise)
    assert not torch.allclose(uncond, cond, atol=1e-3), "the condition should change the sample"
    policy.config.guidance.scale = 0.0
    torch.testing.assert_close(sample_with(policy, None, noise), uncond, atol=0, rtol=0)
    policy.config.guidance.scale = 1.0
    torch.testing.assert_close(sample_with(policy, None, noise), cond, atol=0, rtol=0)


def test_batched_guidance_equals_two_passes(dataset):
    policy = make_policy(dataset, scale=5.0)
    model = policy.backbone.diffusion
    noise = torch.randn(3, 8, 2)
    guided = sample_with(policy, None, noise)
    torch.manual_seed(123)

    # Reference: two separate UNet calls per step, combined by hand.
    batch = obs_batch()
    gc = model._prepare_global_conditioning(batch)
    sample = noise.clone()
    model.noise_scheduler.set_timesteps(model.num_inference_steps)
    for t in model.noise_scheduler.timesteps:
        ts = torch.full((3,), t, dtype=torch.long)
        eps_u = model.unet(sample, ts, global_cond=gc.uncond)
        eps_c = model.unet(sample, ts, global_cond=gc.cond)
        sample = model.noise_scheduler.step(eps_u + 5.0 * (eps_c - eps_u), t, sample).prev_sample
    torch.testing.assert_close(guided, sample[:, 1:5], atol=1e-5, rtol=1e-5)


def test_single_branch_runs_one_unet_pass(dataset):
    policy = make_policy(dataset)
    model = policy.backbone.diffusion
    sizes = []
    hook = model.unet.register_forward_hook(lambda m, i, o: sizes.append(i[0].shape[0]))
    try:
        for scale, expected in [(1.0, 3), (0.0, 3), (5.0, 6)]:
            sizes.clear()
            policy.config.guidance.scale = scale
            policy.reset()
            policy.predict_action_chunk(obs_batch())
            assert sizes == [expected] * model.num_inference_steps, (scale, sizes)
    finally:
        hook.remove()


def test_set_guidance_hands_the_sampler_the_guider_of_the_new_type(dataset):
    from lerobot_prefpi.policy.guidance import CFGGuider, CFGZeroStarConfig, CFGZeroStarGuider
    from lerobot_prefpi.steering.checkpoints import set_guidance

    policy = make_policy(dataset, scale=0.0)
    model = policy.backbone.diffusion
    assert type(policy.guidance) is CFGGuider and model.guidance is policy.guidance
    sizes = []
    hook = model.unet.register_forward_hook(lambda m, i, o: sizes.append(i[0].shape[0]))
    try:
        policy.predict_action_chunk(obs_batch())
        assert sizes == [3] * model.num_inference_steps  # cfg at w = 0: the unconditional branch alone
        wanted = CFGZeroStarConfig(scale=0.0)
        set_guidance(policy, wanted)
        assert type(policy.guidance) is CFGZeroStarGuider and model.guidance is policy.guidance
        assert policy.config.guidance is policy.guidance.config == wanted and policy.guidance.config is not wanted
        sizes.clear()
        policy.reset()
        policy.predict_action_chunk(obs_batch())
        assert sizes == [6] * model.num_inference_steps  # CFG-Zero*'s rescale reads both branches at w = 0
    finally:
        hook.remove()


def test_guidance_window():
    cfg = CFGConfig(scale=4.0, start=0.2, stop=0.6)
    g = make_guider(cfg)
    u, c = torch.zeros(2), torch.ones(2)
    assert torch.equal(g.combine(u, c, 1, 10), c)
    assert torch.equal(g.combine(u, c, 3, 10), 4 * c)
    assert g.branches(7, 10) == (False, True)


def test_training_uses_each_samples_condition(dataset):
    policy = make_policy(dataset).train()
    seen = []
    hook = policy.backbone.diffusion.condition_embedding.register_forward_hook(
        lambda m, i, o: seen.append(i[0].clone()))
    tasks = [f"[cfg] {TASK}", TASK, TASK, f"[cfg] {TASK}"]
    batch = {
        "observation.state": torch.randn(4, 2, 4),
        "observation.environment_state": torch.randn(4, 2, 3),
        "action": torch.randn(4, 8, 2),
        "action_is_pad": torch.zeros(4, 8, dtype=torch.bool),
        "task": tasks,
    }
    loss, info = policy.forward(batch)
    hook.remove()
    assert torch.equal(seen[0], torch.tensor([1, 0, 0, 1]))
    assert info["cond_fraction"] == 0.5
    loss.backward()
    grad = policy.backbone.diffusion.condition_embedding.weight.grad
    assert grad[0].abs().sum() > 0 and grad[1].abs().sum() > 0  # both rows trained

    with pytest.raises(ValueError, match="task"):
        policy.forward({k: v for k, v in batch.items() if k != "task"})


def test_save_load_round_trip_exact(dataset, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    policy = make_policy(dataset, scale=3.0)
    pre, post = make_prefpi_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    loaded = PrefPIPolicy.from_pretrained(tmp_path)
    assert loaded.config.guidance.scale == 3.0 and loaded.config.backbone.horizon == 8
    a, b = policy.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0)

    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    raw = {"observation.state": torch.randn(4), "observation.environment_state": torch.randn(3), "task": TASK}
    out1, out2 = pre(dict(raw)), pre2(dict(raw))
    torch.testing.assert_close(out1["observation.state"], out2["observation.state"], atol=0, rtol=0)
    noise = torch.randn(1, 8, 2)
    policy.reset(), loaded.reset()
    torch.manual_seed(7)
    act1 = post(policy.select_action(out1, noise=noise))
    torch.manual_seed(7)
    act2 = post2(loaded.select_action(out2, noise=noise))
    assert act1.shape == (1, 2)
    torch.testing.assert_close(act1, act2, atol=0, rtol=0)


def test_init_from_plain_diffusion_checkpoint(dataset, tmp_path):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inp, out = features_of(dataset)
    base_cfg = tiny_diffusion_backbone(input_features=inp, output_features=out)
    base = DiffusionPolicy(base_cfg).eval()
    base.save_pretrained(tmp_path / "base")

    policy = PrefPIPolicy.from_backbone_pretrained(tmp_path / "base", device="cpu",
                                                  guidance=CFGConfig(scale=5.0)).eval()
    assert policy.config.backbone.horizon == 8 and policy.config.base_policy == str(tmp_path / "base")
    assert policy.config.init_from is None
    # Same weights; the condition has no effect yet, so guided == plain for the same noise.
    noise = torch.randn(3, 8, 2)
    torch.manual_seed(5)
    ours = policy.predict_action_chunk(obs_batch(), noise=noise)
    torch.manual_seed(5)
    torch.testing.assert_close(ours, base.predict_action_chunk(obs_batch(), noise=noise), atol=1e-5, rtol=0)
    # Saved checkpoints do not point back at the base for loading.
    policy.save_pretrained(tmp_path / "prefpi")
    again = PrefPIPolicy.from_pretrained(tmp_path / "prefpi")
    assert again.config.init_from is None and again.config.base_policy == str(tmp_path / "base")

    # Mismatched checkpoint → clear error naming the field.
    other = tiny_diffusion_backbone(input_features=inp, output_features=out, down_dims=(16, 16))
    DiffusionPolicy(other).save_pretrained(tmp_path / "other")
    cfg = PrefPIConfig(init_from=str(tmp_path / "other"), device="cpu")
    cfg.backbone.down_dims = (16, 32)  # simulate an architecture that does not fit the weights
    with pytest.raises(ValueError, match="init_from"):
        PrefPIPolicy(cfg)


@pytest.fixture()
def plain_checkpoint(dataset, tmp_path):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inp, out = features_of(dataset)
    base = DiffusionPolicy(tiny_diffusion_backbone(input_features=inp, output_features=out,
                                                   noise_scheduler_type="DDIM")).eval()
    with torch.no_grad():  # large predictions: samples leave the [-1, 1] box and the clip binds
        for p in base.parameters():
            p.add_(0.3 * torch.randn_like(p))
        for p in base.diffusion.unet.final_conv.parameters():
            p.mul_(30.0)
    base.save_pretrained(tmp_path / "base")
    return base, tmp_path / "base"


def _chunk(policy, noise, seed=5):
    torch.manual_seed(seed)
    policy.reset()
    return policy.predict_action_chunk(obs_batch(), noise=noise)


@pytest.mark.parametrize("scale", [0.0, 1.0])
def test_plain_checkpoint_samples_as_lerobot_does_at_w0_and_w1(plain_checkpoint, scale):
    """With action_bounds off, prefpi's guided loop at w = 0 / 1 is LeRobot's own sampling loop (its
    scalar clip included) on that branch, bit for bit; and within float rounding of the plain policy."""
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    base, ckpt = plain_checkpoint
    noise = torch.randn(3, 8, 2)
    theirs = _chunk(base, noise)
    assert theirs.abs().max() == 1.0  # LeRobot's clip_sample binds on this model
    for path in ("embedding", "mlp"):  # the mlp path starts as the embedding path, exactly
        policy = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", condition_path=path,
                                                      guidance=CFGConfig(scale=scale)).eval()
        ours = _chunk(policy, noise)
        model = policy.backbone.diffusion
        batch = obs_batch()
        batch[CONDITION_KEY] = torch.full((3,), int(scale), dtype=torch.long)
        torch.manual_seed(5)
        lerobot_loop = super(type(model), model).conditional_sample(
            3, global_cond=model._prepare_global_conditioning(batch), noise=noise)[:, 1:5]
        torch.testing.assert_close(ours, lerobot_loop, atol=0, rtol=0)
        torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)  # widened FiLM layers: rounding only


def test_action_bounds_bound_every_sampled_action(plain_checkpoint):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    _, ckpt = plain_checkpoint
    bounds = [[-0.2, 0.3], [-1.6, 1.6]]
    noise = torch.randn(3, 8, 2)
    wide = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", guidance=CFGConfig(scale=3.0),
                                                action_bounds=bounds).eval()
    plain = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", guidance=CFGConfig(scale=3.0)).eval()
    got, ref = _chunk(wide, noise), _chunk(plain, noise)
    low, high = torch.tensor(bounds).unbind(-1)
    assert torch.all(got >= low - 1e-5) and torch.all(got <= high + 1e-5)
    assert (ref[..., 0] > 0.3).any() or (ref[..., 0] < -0.2).any()  # the bound on dim 0 binds
    assert got[..., 1].abs().max() > 1.0  # dim 1 left LeRobot's [-1, 1] box
    assert ref.abs().max() <= 1.0
    # the config round-trips and rebuilds the same bounds
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=wide.config.input_features,
                       output_features=wide.config.output_features, action_bounds=[(-1, 1), (0, 2)])
    assert cfg.action_bounds == [[-1.0, 1.0], [0.0, 2.0]]


def _two_chunks(policy, noise):
    """select_action over two chunks from one reset: each chunk's whole sample, (B, horizon, D) twice."""
    torch.manual_seed(5)
    policy.reset()
    model, plans = policy.backbone.diffusion, []
    for _ in range(2 * policy.config.n_action_steps):
        policy.select_action({k: v[:, -1] for k, v in obs_batch().items()}, noise=noise)
        if model.last_sample is not None and (not plans or model.last_sample is not plans[-1]):
            plans.append(model.last_sample)
    return plans


def test_join_hold_starts_each_chunk_where_the_previous_plan_was(plain_checkpoint):
    """sampler.join_hold: the second chunk's entry 0 is what the first planned for that step (its entry
    n_action_steps); the overlap moves towards that plan; the first chunk, and a chunk after reset(), are
    sampled as without the hold, bit for bit."""
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    _, ckpt = plain_checkpoint
    noise = torch.randn(3, 8, 2)
    chunks = {}
    for hold in (0, 1, 4):
        policy = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", guidance=CFGConfig(scale=3.0),
                                                      sampler=SamplerConfig(join_hold=hold)).eval()
        chunks[hold] = _two_chunks(policy, noise)
        assert len(chunks[hold]) == 2
        after_reset = _two_chunks(policy, noise)[0]
        torch.testing.assert_close(after_reset, chunks[0][0], atol=0, rtol=0)
    k = 4  # n_action_steps: the first chunk's entry k is the second chunk's entry 0
    for hold in (0, 1, 4):
        torch.testing.assert_close(chunks[hold][0], chunks[0][0], atol=0, rtol=0)
    gap = {h: (c[1][:, :4] - c[0][:, k:k + 4]).abs() for h, c in chunks.items()}  # (B, 4, D)
    assert gap[0][:, 0].mean() > 0.1  # without the hold the chunks disagree at the join
    for hold in (1, 4):
        assert gap[hold][:, 0].max() < 1e-3 * max(1.0, chunks[hold][0].abs().max().item())
    assert gap[4][:, 1:].mean() < gap[0][:, 1:].mean()  # the held entries after the join move to the plan too
    assert not torch.equal(chunks[1][1][:, 1:], chunks[0][0][:, k + 1:k + 8])  # but the chunk is sampled anew
    # set on a built policy (as the steering driver deploys it), the hold acts from the next chunk on, the same
    policy = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", guidance=CFGConfig(scale=3.0)).eval()
    policy.set_sampler(SamplerConfig(join_hold=4))
    assert policy.config.sampler.join_hold == 4
    torch.testing.assert_close(_two_chunks(policy, noise)[1], chunks[4][1], atol=0, rtol=0)


def test_a_checkpoint_saved_with_join_hold_in_guidance_loads_with_the_hold_on_the_sampler(plain_checkpoint, tmp_path):
    """PrefPIPolicy.from_pretrained reads a checkpoint an older version saved (join_hold among the guidance
    fields) with the hold on the sampler, and samples as a policy built with it."""
    import json

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    _, ckpt = plain_checkpoint
    policy = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", guidance=CFGConfig(scale=3.0),
                                                  sampler=SamplerConfig(join_hold=4)).eval()
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    saved["guidance"]["join_hold"] = saved.pop("sampler")["join_hold"]  # as an older version saved it
    (tmp_path / "config.json").write_text(json.dumps(saved))
    loaded = PrefPIPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.sampler == SamplerConfig(join_hold=4) and loaded.backbone.sampler.join_hold == 4
    noise = torch.randn(3, 8, 2)
    torch.testing.assert_close(_two_chunks(loaded, noise)[1], _two_chunks(policy, noise)[1], atol=0, rtol=0)


def test_join_hold_refuses_a_plan_of_another_batch(plain_checkpoint):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    _, ckpt = plain_checkpoint
    policy = PrefPIPolicy.from_backbone_pretrained(ckpt, device="cpu", sampler=SamplerConfig(join_hold=2)).eval()
    policy.backbone.diffusion.join_reference = torch.zeros(5, 2, 2)
    with pytest.raises(ValueError, match=r"sampler\.join_hold.*\(5, 2, 2\).*\(3, 8, 2\).*reset"):
        policy.predict_action_chunk(obs_batch())


@pytest.mark.parametrize("bounds, match", [
    ([[-1, 1]], r"one \[low, high\] per action dimension \(2\), got 1"),
    ([[1, -1], [-1, 1]], r"low < high.*dimensions \[0\]"),
    ([[-1, float("inf")], [-1, 1]], r"finite"),
    ([1, 2], r"list of \[low, high\] pairs"),
])
def test_bad_action_bounds_name_the_field(dataset, bounds, match):
    inp, out = features_of(dataset)
    with pytest.raises(ValueError, match=r"policy\.action_bounds.*" + match):
        PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out,
                     action_bounds=bounds)


def test_mlp_condition_path_lets_the_condition_depend_on_the_observation(dataset):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    inp, out = features_of(dataset)
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out,
                       condition_embed_dim=8, condition_path="mlp", condition_mlp_dim=16, device="cpu")
    policy = PrefPIPolicy(cfg).train()
    model = policy.backbone.diffusion
    last = model.condition_mlp[-1]
    assert torch.count_nonzero(last.weight) == 0 and torch.count_nonzero(last.bias) == 0
    batch = {"observation.state": torch.randn(4, 2, 4), "observation.environment_state": torch.randn(4, 2, 3),
             "action": torch.randn(4, 8, 2), "action_is_pad": torch.zeros(4, 8, dtype=torch.bool),
             "task": [f"[cfg] {TASK}", TASK, TASK, f"[cfg] {TASK}"]}
    loss, _ = policy.forward(batch)
    loss.backward()
    assert last.weight.grad.abs().sum() > 0  # it trains from the zero init
    with torch.no_grad():
        last.weight.normal_()
    obs = model._prepare_global_conditioning({k: v for k, v in batch.items() if k.startswith("observation")})
    shift = obs.cond - obs.uncond  # (B, width): the condition's effect on the conditioning
    assert not torch.allclose(shift[0], shift[1], atol=1e-4)  # differs between observations
    with pytest.raises(ValueError, match="condition_path"):
        PrefPIConfig(backbone=tiny_diffusion_backbone(), condition_path="attention")
