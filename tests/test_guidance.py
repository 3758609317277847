"""The guidance variants' formulas on known tensors, their degenerate cases, configs and errors."""

from __future__ import annotations

import math

import draccus
import pytest
import torch

from lerobot_prefpi.policy.guidance import (
    APGConfig,
    CFGConfig,
    CFGZeroStarConfig,
    ClassifierFreeGuidance,
    GuidanceConfig,
)

N = 10


def preds(seed=0, shape=(3, 8, 7)):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g), torch.randn(shape, generator=g)


def test_cfg_formula_and_its_ends():
    u, c = preds()
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0))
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
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, start=0.2, stop=0.6, schedule=schedule))
    got = [g.effective_scale(k, N) for k in (2, 3, 4, 5)]
    assert got == pytest.approx(expected[:4])
    assert g.effective_scale(1, N) == 1.0 and g.effective_scale(6, N) == 1.0
    u, c = preds()
    torch.testing.assert_close(g.combine(u, c, 3, N), u + got[1] * (c - u))


def test_uses_tells_which_branches_a_trajectory_needs():
    assert ClassifierFreeGuidance(CFGConfig(scale=1.0)).uses(N) == (False, True)
    assert ClassifierFreeGuidance(CFGConfig(scale=0.0)).uses(N) == (True, False)
    assert ClassifierFreeGuidance(CFGConfig(scale=3.0, stop=0.5)).uses(N) == (True, True)
    assert ClassifierFreeGuidance(CFGConfig(scale=3.0, enabled=False)).uses(N) == (False, True)


def test_apg_without_cap_and_with_full_parallel_part_is_cfg():
    u, c = preds()
    g = ClassifierFreeGuidance(APGConfig(scale=4.0, norm_threshold=0.0, eta=1.0))
    torch.testing.assert_close(g.combine(u, c, 0, N), u + 4 * (c - u), rtol=1e-6, atol=1e-6)


def test_apg_caps_the_guidance_term_per_sample():
    u, c = preds()
    cap = 0.5
    g = ClassifierFreeGuidance(APGConfig(scale=4.0, norm_threshold=cap, eta=1.0))
    diff = c - u
    norms = diff.flatten(1).norm(dim=1).view(-1, 1, 1)
    expected = u + 4 * diff * torch.clamp(cap / norms, max=1.0)
    torch.testing.assert_close(g.combine(u, c, 0, N), expected, rtol=1e-5, atol=1e-6)
    update = (g.combine(u, c, 0, N) - u) / 4
    assert torch.all(update.flatten(1).norm(dim=1) <= cap + 1e-5)


def test_apg_eta_zero_drops_the_part_parallel_to_the_conditional_prediction():
    u, c = preds()
    g = ClassifierFreeGuidance(APGConfig(scale=3.0, norm_threshold=0.0, eta=0.0))
    update = (g.combine(u, c, 0, N) - u) / 3
    dot = (update * c).flatten(1).sum(1)
    assert torch.allclose(dot, torch.zeros_like(dot), atol=1e-5)
    assert update.abs().max() > 0.1


def test_apg_momentum_restarts_with_each_trajectory():
    u, c = preds()
    g = ClassifierFreeGuidance(APGConfig(scale=3.0, norm_threshold=0.0, eta=1.0, momentum=-0.5))
    first = [g.combine(u, c, k, N) for k in range(3)]
    again = [g.combine(u, c, k, N) for k in range(3)]
    for a, b in zip(first, again, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # step 1 sees diff + (-0.5) diff = 0.5 diff
    torch.testing.assert_close(first[1], u + 3 * 0.5 * (c - u), rtol=1e-5, atol=1e-6)


def test_cfg_zero_star_rescales_uncond_and_zero_inits():
    u, c = preds()
    g = ClassifierFreeGuidance(CFGZeroStarConfig(scale=4.0, zero_init_steps=1))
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
    (lambda: CFGConfig(gate_dim=6), "guidance.gate_dim"),
    (lambda: CFGConfig(gate_below=0.9), "guidance.gate_dim"),
    (lambda: CFGConfig(gate_dim=6, gate_below=float("inf")), "guidance.gate_below"),
    (lambda: CFGConfig(gate_dim=1.5, gate_below=0.0), "guidance.gate_dim"),
    (lambda: CFGConfig(gate_dim=6, gate_below=0.9, gate_off_scale=-1.0), "guidance.gate_off_scale"),
    (lambda: CFGConfig(gate_dim=6, gate_below=0.9, gate_off_scale=float("nan")), "guidance.gate_off_scale"),
    (lambda: CFGConfig(unguided_dims=[]), "guidance.unguided_dims"),
    (lambda: CFGConfig(unguided_dims=[6, 6]), "guidance.unguided_dims"),
    (lambda: CFGConfig(unguided_dims=[1.5]), "guidance.unguided_dims"),
    (lambda: CFGConfig(join_hold=-1), "guidance.join_hold"),
    (lambda: CFGConfig(join_hold=1.5), "guidance.join_hold"),
    (lambda: APGConfig(join_hold=True), "guidance.join_hold"),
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


def test_a_config_saved_with_removed_guidance_fields_at_their_defaults_loads_without_them(tmp_path):
    """smooth_degree, smooth_from, carry_after_stop (removed): a prefpi config.json an older version saved with
    them at their defaults reads as without them; one that set them is refused, named."""
    import json

    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config
    from lerobot_prefpi.policy.guidance import REMOVED_GUIDANCE_FIELDS

    PrefPIConfig(guidance=APGConfig(scale=3.0))._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert not set(saved["guidance"]) & set(REMOVED_GUIDANCE_FIELDS)
    saved["guidance"].update({"smooth_degree": None, "smooth_from": 0.0, "carry_after_stop": False})
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = read_config(tmp_path)
    assert isinstance(cfg, PrefPIConfig) and cfg.guidance == APGConfig(scale=3.0)
    saved["guidance"].update({"smooth_degree": 1, "carry_after_stop": True})
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"removed: smooth_degree=1, carry_after_stop=true; .*smooth_degree=null"):
        read_config(tmp_path)


def test_state_gate_guides_only_the_samples_below_the_threshold():
    """guidance.gate_dim / gate_below: guided where observation.state[dim] < below, w = 1 elsewhere."""
    u, c = preds()  # (3, 8, 7)
    g = ClassifierFreeGuidance(APGConfig(scale=5.0, norm_threshold=0.0, eta=1.0, gate_dim=1, gate_below=0.0))
    state = torch.tensor([[9.0, -1.0, 9.0], [9.0, 0.5, 9.0], [9.0, -0.2, 9.0]])  # (B, D): guided 0 and 2
    assert g.observe(state).tolist() == [True, False, True]
    out = g.combine(u, c, 0, N)
    torch.testing.assert_close(out[[0, 2]], (u + 5 * (c - u))[[0, 2]], rtol=0, atol=1e-6)
    assert torch.equal(out[1], c[1])  # left out: the conditional prediction alone
    assert g.branches(0, N) == (True, True)
    g.config.scale = 0.0  # w = 0 needs the conditional branch too, for the samples left out
    assert g.branches(0, N) == (True, True)
    out = g.combine(u, c, 0, N)
    assert torch.equal(out[0], u[0]) and torch.equal(out[1], c[1])
    # (B, T, D): the last step is the current observation
    g.config.scale = 5.0
    assert g.observe(torch.stack([state + 5, state], dim=1)).tolist() == [True, False, True]
    # nobody guided: one branch, the conditional one; everybody: plain CFG
    assert g.observe(state + 5).tolist() == [False] * 3 and g.branches(0, N) == (False, True)
    assert torch.equal(g.combine(None, c, 0, N), c)
    g.observe(state - 5)
    torch.testing.assert_close(g.combine(u, c, 0, N), u + 5 * (c - u), rtol=0, atol=1e-6)
    g.config.gate_dim = -2  # from the end, as Python indexes
    assert g.observe(state).tolist() == [True, False, True]
    # errors name the field; a gate read for another batch is refused
    with pytest.raises(ValueError, match=r"guidance\.gate_dim.*observation\.state"):
        g.observe(None)
    g.config.gate_dim = 3
    with pytest.raises(ValueError, match=r"guidance\.gate_dim.*size 3.*got 3"):
        g.observe(state)
    g.config.gate_dim = 1
    g.observe(state[:2])
    with pytest.raises(ValueError, match="batch of 2"):
        g.combine(u, c, 0, N)
    # no gate configured: observe is a no-op and nothing changes
    plain = ClassifierFreeGuidance(CFGConfig(scale=5.0))
    assert plain.observe(None) is None
    torch.testing.assert_close(plain.combine(u, c, 0, N), u + 5 * (c - u), rtol=0, atol=0)


def test_gate_off_scale_is_the_w_of_the_samples_the_gate_leaves_out():
    """guidance.gate_off_scale: 0 = the unconditional branch where the gate is off, 1 = the conditional one."""
    u, c = preds()  # (3, 8, 7)
    state = torch.tensor([[-1.0], [0.5], [-0.2]])  # guided 0 and 2, row 1 left out
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, gate_dim=0, gate_below=0.0, gate_off_scale=0.0))
    g.observe(state)
    assert g.branches(0, N) == (True, True)
    out = g.combine(u, c, 0, N)
    torch.testing.assert_close(out[[0, 2]], (u + 5 * (c - u))[[0, 2]], rtol=0, atol=1e-6)
    assert torch.equal(out[1], u[1])  # the unconditional prediction, bit for bit
    g.config.gate_off_scale = 0.5
    torch.testing.assert_close(g.combine(u, c, 0, N)[1], (u + 0.5 * (c - u))[1], rtol=0, atol=1e-6)
    # nobody guided: only the branch gate_off_scale needs (0: the unconditional one, never read cond)
    g.config.gate_off_scale = 0.0
    g.observe(state + 5)
    assert g.branches(0, N) == (True, False)
    assert torch.equal(g.combine(u, None, 0, N), u)
    g.config.gate_off_scale = 0.5
    assert g.branches(0, N) == (True, True)
    # outside the guidance interval the guided samples get w = 1, the left-out ones still gate_off_scale
    g.config.gate_off_scale, g.config.stop = 0.0, 0.5
    g.observe(state)
    assert g.branches(N - 1, N) == (True, True)
    out = g.combine(u, c, N - 1, N)
    assert torch.equal(out[0], c[0]) and torch.equal(out[1], u[1])
    g.observe(state - 5)  # everybody guided, outside the interval: the conditional branch alone
    assert g.branches(N - 1, N) == (False, True)
    # guidance disabled: the conditional branch for everyone, whatever gate_off_scale says
    g.config.enabled = False
    g.observe(state)
    assert g.branches(0, N) == (False, True)
    assert torch.equal(g.combine(None, c, 0, N), c)
    # CFG-Zero*'s zero-init steps: the guided samples predict zero, the left-out ones their own w
    z = ClassifierFreeGuidance(CFGZeroStarConfig(scale=5.0, zero_init_steps=1, gate_dim=0, gate_below=0.0,
                                                 gate_off_scale=0.0))
    z.observe(state)
    assert z.branches(0, N) == (True, True)
    out = z.combine(u, c, 0, N)
    assert torch.equal(out[0], torch.zeros_like(c[0])) and torch.equal(out[1], u[1])


def test_a_policy_refuses_gate_off_scale_without_a_gate():
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig

    with pytest.raises(ValueError, match=r"policy\.guidance\.gate_off_scale.*gate_dim / gate_below, unguided_dims or "
                                         r"near_dims / near_within.*got 0\.0"):
        PrefPIConfig(guidance=CFGConfig(gate_off_scale=0.0))
    assert PrefPIConfig(guidance=CFGConfig(near_dims=[0, 1], near_within=0.1, gate_off_scale=0.0)).guidance.near_dims
    assert PrefPIConfig(guidance=CFGConfig(gate_dim=-1, gate_below=0.5, gate_off_scale=0.0)).guidance.gate_off_scale == 0.0
    assert PrefPIConfig(guidance=CFGConfig(unguided_dims=[-1], gate_off_scale=0.0)).guidance.unguided_dims == [-1]


def test_unguided_dims_take_gate_off_scales_w_for_every_sample():
    """guidance.unguided_dims: those action entries are the conditional (gate_off_scale 1) or the
    unconditional (0) prediction, the others guided; with the state gate both apply; bad indices named."""
    u, c = preds()  # (3, 8, 7)
    guided = u + 5 * (c - u)
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, unguided_dims=[6]))
    assert g.branches(0, N) == (True, True)
    out = g.combine(u, c, 0, N)
    torch.testing.assert_close(out[..., :6], guided[..., :6], rtol=0, atol=1e-6)
    assert torch.equal(out[..., 6], c[..., 6])
    g.config.gate_off_scale = 0.0
    out = g.combine(u, c, 0, N)
    assert torch.equal(out[..., 6], u[..., 6]) and torch.equal(g.combine(u, c, 0, N)[..., :6], out[..., :6])
    # outside the guidance interval: w = 1 on the guided dims, gate_off_scale's on the others; c is not modified
    g.config.stop = 0.5
    before = c.clone()
    out = g.combine(u, c, N - 1, N)
    assert g.branches(N - 1, N) == (True, True)
    assert torch.equal(out[..., :6], c[..., :6]) and torch.equal(out[..., 6], u[..., 6]) and torch.equal(c, before)
    # with the state gate: left-out rows wholly gate_off_scale's, guided rows guided but for dim 6
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, gate_dim=0, gate_below=0.0, gate_off_scale=0.0, unguided_dims=[-1]))
    g.observe(torch.tensor([[-1.0], [0.5], [-0.2]]))
    out = g.combine(u, c, 0, N)
    assert torch.equal(out[1], u[1]) and torch.equal(out[[0, 2]][..., 6], u[[0, 2]][..., 6])
    torch.testing.assert_close(out[[0, 2]][..., :6], guided[[0, 2]][..., :6], rtol=0, atol=1e-6)
    g.config.unguided_dims = [7]
    with pytest.raises(ValueError, match=r"guidance\.unguided_dims.*size 7.*got \[7\]"):
        g.combine(u, c, 0, N)
    # CFG-Zero*'s zero-init steps: the guided entries predict zero, the unguided ones gate_off_scale's w
    z = ClassifierFreeGuidance(CFGZeroStarConfig(scale=5.0, zero_init_steps=1, unguided_dims=[6], gate_off_scale=0.0))
    assert z.branches(0, N) == (True, True)
    out = z.combine(u, c, 0, N)
    assert torch.equal(out[..., :6], torch.zeros_like(c[..., :6])) and torch.equal(out[..., 6], u[..., 6])
    # guidance disabled: the conditional branch everywhere
    g.config.enabled, g.config.unguided_dims = False, [6]
    g.observe(torch.tensor([[-1.0], [0.5], [-0.2]]))
    assert g.branches(0, N) == (False, True) and torch.equal(g.combine(None, c, 0, N), c)


ENV = "observation.environment_state"


def test_near_zone_leaves_out_the_samples_whose_two_points_are_close():
    """guidance.near_dims / near_within: samples whose two points are closer than near_within (after
    near_units) take gate_off_scale's w; with the state gate a sample is guided only if both allow it."""
    u, c = preds()  # (3, 8, 7)
    guided = u + 5 * (c - u)
    # env state (B, 4): point a = entries 0, 1; point b = entries 2, 3 -> distances 5, 0.5, 1.5
    env = torch.tensor([[0.0, 0.0, 3.0, 4.0], [1.0, 1.0, 1.3, 1.4], [0.0, 0.0, 0.9, 1.2]])
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, near_dims=[0, 1, 2, 3], near_within=1.0, gate_off_scale=0.0))
    assert g.observe(None, {ENV: env}).tolist() == [True, False, True]
    out = g.combine(u, c, 0, N)
    torch.testing.assert_close(out[[0, 2]], guided[[0, 2]], rtol=0, atol=1e-6)
    assert torch.equal(out[1], u[1])  # in the zone: the unconditional prediction, bit for bit
    # near_units: x = scale * n + offset per entry; halving every entry halves the distances (2.5, 0.25, 0.75)
    g.config.near_units = [[0.5, 0.0]] * 4
    assert g.observe(None, {ENV: env}).tolist() == [True, False, False]
    g.config.near_units = [[0.5, 0.0], [0.5, 0.0], [0.5, 10.0], [0.5, 0.0]]  # an offset moves point b only
    assert g.observe(None, {ENV: env}).tolist() == [True, True, True]
    # (B, T, D): the last step is the current one; another feature by name
    g.config.near_units, g.config.near_feature = None, "observation.state"
    assert g.observe(torch.stack([env * 0, env], dim=1), {"observation.state": torch.stack([env * 0, env], dim=1)}
                     ).tolist() == [True, False, True]
    # with the state gate: guided only where both allow it (row 2 fails the gate, row 1 the zone)
    g = ClassifierFreeGuidance(CFGConfig(scale=5.0, gate_dim=0, gate_below=0.0, gate_off_scale=0.0,
                                         near_dims=[0, 1, 2, 3], near_within=1.0))
    state = torch.tensor([[-1.0], [-1.0], [1.0]])
    assert g.observe(state, {ENV: env}).tolist() == [True, False, False]
    out = g.combine(u, c, 0, N)
    torch.testing.assert_close(out[0], guided[0], rtol=0, atol=1e-6)
    assert torch.equal(out[1], u[1]) and torch.equal(out[2], u[2])
    # everyone in the zone: one branch (gate_off_scale's), as a gate nobody passes
    g.observe(torch.full((3, 1), -1.0), {ENV: torch.zeros(3, 4)})
    assert g.branches(0, N) == (True, False) and torch.equal(g.combine(u, None, 0, N), u)
    # errors name the field
    with pytest.raises(ValueError, match=r"guidance\.near_dims.*reads observation\.environment_state.*does not have"):
        g.observe(state, {"observation.state": state})
    with pytest.raises(ValueError, match=r"guidance\.near_dims.*size 4.*got \[0, 1, 2, 4\]"):
        ClassifierFreeGuidance(CFGConfig(near_dims=[0, 1, 2, 4], near_within=1.0)).observe(None, {ENV: env})


@pytest.mark.parametrize("fields, message", [
    ({"near_dims": [0, 1]}, r"guidance\.near_dims.*near_within.*go together"),
    ({"near_within": 0.1}, r"guidance\.near_dims.*near_within.*go together"),
    ({"near_dims": [0, 1, 2], "near_within": 0.1}, r"even-length list.*got \[0, 1, 2\]"),
    ({"near_dims": [], "near_within": 0.1}, r"even-length list.*got \[\]"),
    ({"near_dims": [0, 1], "near_within": 0.0}, r"guidance\.near_within.*finite distance > 0.*got 0\.0"),
    ({"near_dims": [0, 1], "near_within": float("inf")}, r"guidance\.near_within.*got inf"),
    ({"near_dims": [0, 1], "near_within": 0.1, "near_units": [[1.0, 0.0]]}, r"one \[scale, offset\] pair.*\(2\)"),
    ({"near_units": [[1.0, 0.0]]}, r"near_units.*set near_dims"),
])
def test_near_zone_config_errors_name_the_field(fields, message):
    with pytest.raises(ValueError, match=message):
        CFGConfig(**fields)
