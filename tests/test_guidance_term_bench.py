"""experiments/guidance_term.py's bookkeeping: the phase of an env step, and the approach-vs-carry summary."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from guidance_term import phase_of, summarize  # noqa: E402


def test_phase_of_an_env_step():
    grasped = np.array([0, 0, 1, 1, 1, 0, 0], dtype=bool)
    assert [phase_of(grasped, t) for t in range(7)] == ["approach"] * 2 + ["carry"] * 3 + ["after"] * 2
    assert phase_of(grasped, 20) == "after"  # past the recorded steps: the last one's phase
    assert phase_of(np.zeros(5, dtype=bool), 3) == "approach"  # never grasped


def _samples(g_approach, g_carry, steps=4):
    return [{"phase": phase, "success": True, "step": s, "g": g}
            for phase, g in (("approach", g_approach), ("carry", g_carry)) for s in range(steps)]


@pytest.mark.parametrize("scale, cosine, ratio", [(1.0, 1.0, 1.0), (0.5, 1.0, 0.5), (-1.0, -1.0, 1.0)])
def test_summary_tells_a_shared_offset_from_one_in_the_carry(scale, cosine, ratio):
    g = np.arange(6, dtype=float).reshape(3, 2) - 2.0  # (H, A)
    out = summarize(_samples(scale * g, g), last_steps=2)
    assert out["approach_vs_carry"]["cosine"] == pytest.approx(cosine)
    assert out["approach_vs_carry"]["norm_ratio"] == pytest.approx(ratio)
    assert out["carry/success"]["signed_per_dim"] == pytest.approx(g.mean(axis=0).tolist())
    assert out["carry/success"]["chunks"] == 1 and len(out["carry/success"]["abs_by_step"]) == 4


def test_summary_of_a_term_that_vanishes_in_the_approach():
    g = np.ones((3, 2))
    out = summarize(_samples(np.zeros((3, 2)), g), last_steps=2)
    assert out["approach_vs_carry"]["norm_ratio"] == 0.0 and out["approach_vs_carry"]["cosine"] == 0.0
    assert "after/success" not in out  # no samples in that phase


def test_height_profile_bins_the_carry_and_measures_the_term_along_its_mean():
    from guidance_term import height_profile

    rng = np.random.default_rng(0)
    push = rng.normal(size=(4, 2))
    samples = []
    for step in range(3):  # the last two sampling steps count
        for height, scale in ((0.05, 1.0), (0.07, 1.0), (0.15, 0.25)):  # the term fades high up
            samples.append({"phase": "carry", "success": True, "step": step, "g": scale * push, "height": height})
        samples.append({"phase": "approach", "success": True, "step": step, "g": 9 * push, "height": 0.0})
    profile = height_profile(samples, last_steps=2)
    assert [(round(b["from"], 2), b["chunks"]) for b in profile] == [(0.04, 1), (0.06, 1), (0.14, 1)]
    norm = np.linalg.norm(push)
    assert profile[0]["along"] == pytest.approx(norm) and profile[2]["along"] == pytest.approx(0.25 * norm)
    assert profile[2]["abs"] == pytest.approx(0.25 * np.abs(push).mean())
    assert height_profile([s for s in samples if s["phase"] == "approach"], 2) == []
