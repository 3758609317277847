"""experiments/guidance_variants.py's pure parts: the variant specs and the WidowX guidance gate."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from guidance_variants import guidance_gate, parse_variant  # noqa: E402


def _env_state(cube_xyz, plate_xyz):
    """(10,): cube xyz, an identity quaternion, plate xyz, as the WidowX env lays it out."""
    return np.array([*cube_xyz, 1.0, 0.0, 0.0, 0.0, *plate_xyz], dtype=np.float32)


def test_the_gate_opens_while_holding_high_and_away_from_the_plate():
    agent = np.zeros((4, 7), dtype=np.float32)
    agent[:, -1] = [1.0, 0.2, 0.2, 0.2]  # sample 0: fingers open
    env = np.stack([
        _env_state((0.30, 0.00, 0.12), (0.30, 0.20, 0.0)),   # open fingers: never guided
        _env_state((0.30, 0.00, 0.12), (0.30, 0.20, 0.0)),   # held, high, 20 cm from the plate
        _env_state((0.30, 0.18, 0.12), (0.30, 0.20, 0.0)),   # held, high, 2 cm from the plate (over it)
        _env_state((0.30, 0.00, 0.03), (0.30, 0.20, 0.0)),   # held, low
    ])
    assert guidance_gate(agent, env, 0.9).tolist() == [False, True, True, True]
    assert guidance_gate(agent, env, 0.9, cube_above=0.06).tolist() == [False, True, True, False]
    assert guidance_gate(agent, env, 0.9, plate_beyond=0.08).tolist() == [False, True, False, True]
    assert guidance_gate(agent, env, 0.9, cube_above=0.06, plate_beyond=0.08).tolist() == [False, True, False, False]
    assert guidance_gate(agent, env, 0.1).tolist() == [False] * 4  # nothing closed that far


def test_variant_specs_decode_to_the_policy_guidance_configs():
    from lerobot_prefpi.policy.guidance import APGConfig, CFGConfig

    cfg = parse_variant("cfg:scale=8,stop=0.5")
    assert type(cfg) is CFGConfig and (cfg.scale, cfg.stop) == (8, 0.5)
    apg = parse_variant("apg:scale=5,norm_threshold=1,eta=0")
    assert type(apg) is APGConfig and (apg.scale, apg.norm_threshold, apg.eta) == (5, 1, 0)
    with pytest.raises(Exception, match="nope"):
        parse_variant("nope:scale=5")
