"""The guidance variants' formulas on known tensors, their degenerate cases, configs and errors."""

from __future__ import annotations

import math

import draccus
import pytest
import torch

from lerobot_prefpi.policy.guidance import (
    GUIDERS,
    APGConfig,
    APGGuider,
    CFGConfig,
    CFGGuider,
    CFGZeroStarConfig,
    CFGZeroStarGuider,
    ClassifierFreeGuidance,
    EntryWeights,
    GuidanceConfig,
    guides,
    make_guider,
)
from lerobot_prefpi.policy.sampler import SamplerConfig

N = 10


def preds(seed=0, shape=(3, 8, 7)):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g), torch.randn(shape, generator=g)


def test_cfg_formula_and_its_ends():
    u, c = preds()
    g = make_guider(CFGConfig(scale=5.0))
    torch.testing.assert_close(g.combine(u, c, 0, N), u + 5 * (c - u), rtol=0, atol=0)
    g.config.scale = 0.0
    assert g.combine(u, c, 0, N) is u and g.branches(0, N) == (True, False)
    g.config.scale = 1.0
    assert g.combine(u, c, 0, N) is c and g.branches(0, N) == (False, True)
    assert g.combine(None, c, 0, N) is c  # the unneeded branch is not read


@pytest.mark.parametrize("schedule, expected", [
    ("constant", [5, 5, 5, 5, 5]),
    ("linear_decay", [5, 4, 3, 2, 1]),
    ("linear_rise", [1, 2, 3, 4, 5]),
    ("cosine_decay", [5, 1 + 4 * (1 + math.cos(math.pi / 4)) / 2, 3, 1 + 4 * (1 + math.cos(3 * math.pi / 4)) / 2, 1]),
])
def test_schedules_over_the_interval(schedule, expected):
    # interval [0.2, 0.6) of 10 steps = steps 2..5; f = 0, 0.25, 0.5, 0.75 there; stop itself is outside
    g = make_guider(CFGConfig(scale=5.0, start=0.2, stop=0.6, schedule=schedule))
    got = [g.effective_scale(k, N) for k in (2, 3, 4, 5)]
    assert got == pytest.approx(expected[:4])
    assert g.effective_scale(1, N) == 1.0 and g.effective_scale(6, N) == 1.0
    u, c = preds()
    torch.testing.assert_close(g.combine(u, c, 3, N), u + got[1] * (c - u))


def test_uses_tells_which_branches_a_trajectory_needs():
    assert make_guider(CFGConfig(scale=1.0)).uses(N) == (False, True)
    assert make_guider(CFGConfig(scale=0.0)).uses(N) == (True, False)
    assert make_guider(CFGConfig(scale=3.0, stop=0.5)).uses(N) == (True, True)
    assert make_guider(CFGConfig(scale=3.0, enabled=False)).uses(N) == (False, True)


def test_apg_without_cap_and_with_full_parallel_part_is_cfg():
    u, c = preds()
    g = make_guider(APGConfig(scale=4.0, norm_threshold=0.0, eta=1.0))
    torch.testing.assert_close(g.combine(u, c, 0, N), u + 4 * (c - u), rtol=1e-6, atol=1e-6)


def test_apg_caps_the_guidance_term_per_sample():
    u, c = preds()
    cap = 0.5
    g = make_guider(APGConfig(scale=4.0, norm_threshold=cap, eta=1.0))
    diff = c - u
    norms = diff.flatten(1).norm(dim=1).view(-1, 1, 1)
    expected = u + 4 * diff * torch.clamp(cap / norms, max=1.0)
    torch.testing.assert_close(g.combine(u, c, 0, N), expected, rtol=1e-5, atol=1e-6)
    update = (g.combine(u, c, 0, N) - u) / 4
    assert torch.all(update.flatten(1).norm(dim=1) <= cap + 1e-5)


def test_apg_eta_zero_drops_the_part_parallel_to_the_conditional_prediction():
    u, c = preds()
    g = make_guider(APGConfig(scale=3.0, norm_threshold=0.0, eta=0.0))
    update = (g.combine(u, c, 0, N) - u) / 3
    dot = (update * c).flatten(1).sum(1)
    assert torch.allclose(dot, torch.zeros_like(dot), atol=1e-5)
    assert update.abs().max() > 0.1


def test_apg_momentum_restarts_with_each_trajectory():
    u, c = preds()
    g = make_guider(APGConfig(scale=3.0, norm_threshold=0.0, eta=1.0, momentum=-0.5))
    first = [g.combine(u, c, k, N) for k in range(3)]
    again = [g.combine(u, c, k, N) for k in range(3)]
    for a, b in zip(first, again, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # step 1 sees diff + (-0.5) diff = 0.5 diff
    torch.testing.assert_close(first[1], u + 3 * 0.5 * (c - u), rtol=1e-5, atol=1e-6)


def test_cfg_zero_star_rescales_uncond_and_zero_inits():
    u, c = preds()
    g = make_guider(CFGZeroStarConfig(scale=4.0, zero_init_steps=1))
    assert torch.equal(g.combine(u, c, 0, N), torch.zeros_like(c))
    alpha = ((c * u).flatten(1).sum(1) / (u.flatten(1) ** 2).sum(1)).view(-1, 1, 1)
    torch.testing.assert_close(g.combine(u, c, 1, N), alpha * u + 4 * (c - alpha * u), rtol=1e-5, atol=1e-6)
    # identical branches: alpha = 1, the result is the conditional prediction
    torch.testing.assert_close(g.combine(c, c, 2, N), c, rtol=1e-5, atol=1e-6)
    assert g.branches(0, N) == (False, True) and g.branches(1, N) == (True, True)
    g.config.scale = 0.0  # still both: the rescale needs pred_cond
    assert g.branches(1, N) == (True, True)


@pytest.mark.parametrize("make, field", [
    (lambda: CFGConfig(scale=-1.0), "guidance.scale"),
    (lambda: CFGConfig(scale=float("nan")), "guidance.scale"),
    (lambda: CFGConfig(start=0.5, stop=0.5), "guidance.stop"),
    (lambda: CFGConfig(start=1.0), "guidance.start"),
    (lambda: CFGConfig(schedule="exponential"), "guidance.schedule"),
    (lambda: APGConfig(norm_threshold=-1.0), "guidance.norm_threshold"),
    (lambda: APGConfig(eta=-0.1), "guidance.eta"),
    (lambda: APGConfig(momentum=1.5), "guidance.momentum"),
    (lambda: CFGZeroStarConfig(zero_init_steps=-1), "guidance.zero_init_steps"),
    (lambda: SamplerConfig(join_hold=-1), "sampler.join_hold"),
    (lambda: SamplerConfig(join_hold=1.5), "sampler.join_hold"),
    (lambda: SamplerConfig(join_hold=True), "sampler.join_hold"),
])
def test_bad_values_name_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()


def test_configs_choose_by_type_and_old_configs_load_as_cfg():
    from dataclasses import dataclass, field

    @dataclass
    class Holder:
        guidance: GuidanceConfig = field(default_factory=CFGConfig)

    old = draccus.decode(Holder, {"guidance": {"scale": 2.0, "start": 0.0, "stop": 1.0, "enabled": True}})
    assert type(old.guidance) is CFGConfig and old.guidance.scale == 2.0
    parsed = draccus.parse(Holder, args=["--guidance.type=apg", "--guidance.norm_threshold=0.3", "--guidance.scale=8"])
    assert isinstance(parsed.guidance, APGConfig) and parsed.guidance.norm_threshold == 0.3
    encoded = draccus.encode(parsed)
    assert encoded["guidance"]["type"] == "apg"
    assert draccus.decode(Holder, encoded) == parsed
    with pytest.raises(SystemExit):  # argparse: "invalid choice: .cgf. (choose from .cfg., .apg., .cfg_zero_star.)"
        draccus.parse(Holder, args=["--guidance.type=cgf"])


# the guidance fields the version before the learned guidance weights saved (commit bcb55e7), at their defaults there
HAND_SET_DEFAULTS = {"gate_dim": None, "gate_below": None, "gate_off_scale": 1.0, "unguided_dims": None,
                     "near_feature": "observation.environment_state", "near_dims": None, "near_within": None,
                     "near_units": None}


def test_a_config_saved_with_removed_guidance_fields_at_their_defaults_loads_without_them(tmp_path):
    """smooth_degree, smooth_from, carry_after_stop, the state gate, the near zone, unguided_dims and
    gate_off_scale (removed): a prefpi config.json an older version saved with them at their defaults reads as
    without them; one that set them is refused, named."""
    import dataclasses
    import json

    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config
    from lerobot_prefpi.policy.guidance import REMOVED_GUIDANCE_FIELDS

    PrefPIConfig(guidance=APGConfig(scale=3.0))._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert not set(saved["guidance"]) & set(REMOVED_GUIDANCE_FIELDS)
    saved["guidance"].update({"smooth_degree": None, "smooth_from": 0.0, "carry_after_stop": False,
                              **HAND_SET_DEFAULTS})
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = read_config(tmp_path)
    assert isinstance(cfg, PrefPIConfig) and cfg.guidance == APGConfig(scale=3.0)
    old = json.loads(json.dumps(saved))
    saved["guidance"].update({"smooth_degree": 1, "carry_after_stop": True})
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"removed: smooth_degree=1, carry_after_stop=true; .*smooth_degree=null"):
        read_config(tmp_path)
    # a checkpoint the driver's state gate and near zone wrote (their normalised values) is refused, by name
    gated = {"gate_dim": -1, "gate_below": 0.52, "gate_off_scale": 0.0, "unguided_dims": [6], "near_dims": [0, 1, 7, 8],
             "near_within": 0.15, "near_units": [[0.1, 0.3]] * 4}
    for field, value in gated.items():
        one = json.loads(json.dumps(old))
        one["guidance"][field] = value
        (tmp_path / "config.json").write_text(json.dumps(one))
        with pytest.raises(ValueError, match=rf"policy\.guidance options this version removed: {field}=.*"
                                             rf"set them back to their defaults there \({field}="):
            read_config(tmp_path)
    old["guidance"].update(gated)
    (tmp_path / "config.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"removed: gate_dim=-1, gate_below=0\.52, gate_off_scale=0\.0, "
                                         r"unguided_dims=\[6\], near_dims=\[0, 1, 7, 8\], near_within=0\.15, "
                                         r"near_units=.*\(gate_dim=null, gate_below=null, gate_off_scale=1\.0"):
        read_config(tmp_path)
    assert not set(HAND_SET_DEFAULTS) & {f.name for f in dataclasses.fields(APGConfig)}  # gone from the config


def test_a_config_saved_with_join_hold_in_guidance_loads_it_as_the_samplers(tmp_path):
    """join_hold moved from policy.guidance to policy.sampler: a config.json an older version saved with
    guidance.join_hold loads (read_config: the driver's, the sweep's and PrefPIPolicy.from_pretrained's loader) with
    the hold on the sampler; a --sampler.join_hold given on the command line wins; saved again, it is the sampler's."""
    import json

    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config

    PrefPIConfig(guidance=CFGConfig(scale=20.0, stop=0.85))._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["sampler"] == {"join_hold": 0} and "join_hold" not in saved["guidance"]
    del saved["sampler"]
    saved["guidance"]["join_hold"] = 4  # as an older version saved it
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = read_config(tmp_path)
    assert cfg.sampler == SamplerConfig(join_hold=4) and cfg.guidance == CFGConfig(scale=20.0, stop=0.85)
    cfg = read_config(tmp_path, cli_overrides=["--sampler.join_hold=2"])
    assert cfg.sampler.join_hold == 2
    cfg._save_pretrained(tmp_path)
    again = json.loads((tmp_path / "config.json").read_text())
    assert again["sampler"] == {"join_hold": 2} and "join_hold" not in again["guidance"]


def test_a_new_chunk_forgets_the_last_chunks_weights():
    """observe() (each chunk) and weigh(None) drop the weights: every entry is guided at w again."""
    u, c = preds()  # (3, 8, 7)
    g = make_guider(CFGConfig(scale=5.0))
    for forget in (lambda: g.observe(), lambda: g.weigh(None)):
        g.weigh(torch.zeros(3, 7))
        assert g.branches(0, N) == (False, True) and g.combine(None, c, 0, N) is c
        forget()
        assert g.branches(0, N) == (True, True)
        torch.testing.assert_close(g.combine(u, c, 0, N), u + 5 * (c - u), rtol=0, atol=0)


def test_the_factory_builds_the_guider_of_each_type():
    expected = {"cfg": CFGGuider, "apg": APGGuider, "cfg_zero_star": CFGZeroStarGuider}
    choices = GuidanceConfig.get_known_choices()
    assert set(choices) == set(expected)  # a new guidance type needs its guider here and in GUIDERS
    for name, config_cls in choices.items():
        assert GUIDERS[config_cls] is expected[name]
        config = config_cls(scale=3.0)
        guider = make_guider(config)
        assert type(guider) is expected[name] and guider.config is config
    with pytest.raises(TypeError, match="abstract"):  # the base has no rule of its own
        ClassifierFreeGuidance(CFGConfig())


def test_an_unregistered_config_type_is_refused_by_name():
    from dataclasses import dataclass

    @dataclass
    class HalfConfig(CFGConfig):
        pass

    with pytest.raises(ValueError, match=r"no guider for the guidance config HalfConfig.*@guides\(HalfConfig\)"):
        make_guider(HalfConfig())


def test_a_new_rule_is_a_subclass_with_only_its_rule(monkeypatch):
    """The base does the rest: the ends of w, the window, the branches a step needs, the weights."""
    from dataclasses import dataclass

    @dataclass
    class MidpointConfig(CFGConfig):
        pass

    class MidpointGuider(ClassifierFreeGuidance):
        def _rule(self, pred_uncond, pred_cond, scale):
            return 0.5 * (pred_uncond + pred_cond) + 0 * scale

    monkeypatch.setitem(GUIDERS, MidpointConfig, guides(MidpointConfig)(MidpointGuider))
    u, c = preds()  # (3, 8, 7)
    g = make_guider(MidpointConfig(scale=5.0, stop=0.5))
    assert type(g) is MidpointGuider
    torch.testing.assert_close(g.combine(u, c, 0, N), 0.5 * (u + c), rtol=0, atol=0)
    assert g.combine(u, c, 5, N) is c and g.branches(5, N) == (False, True)  # outside [start, stop): w = 1
    m = torch.rand(3, 7, generator=torch.Generator().manual_seed(1))
    g.weigh(m)
    torch.testing.assert_close(g.combine_batched(torch.cat([u, c]), 1, N), c + m[:, None] * (0.5 * (u + c) - c))
    g.weigh(torch.zeros(3, 7))
    assert g.branches(1, N) == (False, True) and g.combine(None, c, 1, N) is c
    g.config.scale = 0.0
    g.weigh(None)
    assert g.combine(u, None, 1, N) is u and g.branches(1, N) == (True, False)  # w = 0: the rule is not asked


def test_entry_weights_hold_one_chunks_m():
    none = EntryWeights.of(None)
    assert none == EntryWeights() and none.guided_any and none.guided_all
    guided = torch.randn(2, 4, 3)
    assert none.apply(guided, torch.zeros_like(guided)) is guided
    w = EntryWeights.of(torch.tensor([[-1.0, 0.5, 2.0], [0.0, 0.0, 0.0]]))
    torch.testing.assert_close(w.m, torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.0, 0.0]]), rtol=0, atol=0)
    assert w.guided_any and not w.guided_all
    left_out = torch.ones_like(guided)
    expected = left_out + w.m[:, None] * (guided - left_out)
    torch.testing.assert_close(w.apply(guided, left_out), expected, rtol=0, atol=0)
    assert not EntryWeights.of(torch.zeros(2, 3)).guided_any and EntryWeights.of(torch.ones(2, 3)).guided_all
    with pytest.raises(ValueError, match=r"\(batch, action_dim\)"):
        EntryWeights.of(torch.ones(2, 3, 1))
    with pytest.raises(ValueError, match="one weight per sample and action dimension"):
        w.apply(torch.zeros(2, 4, 5), torch.zeros(2, 4, 5))
