"""The theory behind PrefPI (lerobot_prefpi.theory, examples/theory_check.py), checked numerically.

g(u) = Pr(selected | U = u) for top-m of N i.i.d. rollouts: formula vs simulated selection (tight
enough to catch m off by one), monotone in u, edge cases, input errors; E_w[U] under p g^w
non-decreasing in w with dE/dw = Cov_w(U, log g); and a trained 2-D CFG model whose mean utility
grows with the guidance scale. Fixed seeds, CPU, a few seconds.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_prefpi import theory

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "theory_check.py"


def normal(rng, shape):
    return rng.standard_normal(shape)


def normal_cdf(u):
    return theory.normal_mixture_cdf(u, [1.0], [0.0], [1.0])


# a skewed two-mode utility distribution (the example's toy)
W, MU, SD = [0.7, 0.3], [0.0, 2.5], [1.0, 0.5]


def toy_pdf(u):
    u = np.asarray(u)[..., None]
    return (np.array(W) * np.exp(-0.5 * ((u - np.array(MU)) / np.array(SD)) ** 2) / np.array(SD)).sum(
        -1
    ) / math.sqrt(2 * math.pi)


def toy_cdf(u):
    return theory.normal_mixture_cdf(u, W, MU, SD)


# ---- g: formula vs simulation -----------------------------------------------------------------
@pytest.mark.parametrize("n,m", [(10, 4), (40, 16), (7, 1)])
def test_formula_matches_monte_carlo_and_catches_off_by_one(n, m):
    u = np.linspace(-2.0, 2.5, 19)
    trials = 20_000
    mc = theory.monte_carlo_selection_probability(u, normal, n, m, num_trials=trials, seed=0)
    tol = 5 * 0.5 / math.sqrt(trials)  # 5 standard errors at the worst case g = 1/2: 0.018
    err = np.abs(theory.selection_probability(normal_cdf(u), n, m) - mc.probability)
    assert err.max() < tol, (err.max(), tol)
    assert np.all(mc.stderr <= 0.5 / math.sqrt(trials) + 1e-12)
    # the same tolerance rejects the neighbouring m (an off-by-one in the sum's bound)
    for wrong in (m - 1, m + 1):
        if 1 <= wrong <= n:
            off = np.abs(theory.selection_probability(normal_cdf(u), n, wrong) - mc.probability).max()
            assert off > 3 * tol, (wrong, off, tol)


def test_formula_matches_literal_sort_and_select():
    """Sort N utilities, keep the first m: the rate per utility bin is p-weighted g over the bin."""
    n, m = 10, 4
    sim = theory.simulate_top_m_selection(toy_sample, n, m, num_rounds=20_000, seed=1)
    assert np.all(sim.selected.sum(axis=1) == m)
    edges = np.linspace(-1.5, 3.5, 21)
    rate, count = sim.rate_in_bins(edges)
    expected = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        x = np.linspace(lo, hi, 201)
        p = toy_pdf(x)
        expected.append(
            np.trapezoid(p * theory.selection_probability(toy_cdf(x), n, m), x) / np.trapezoid(p, x)
        )
    ok = count >= 2000
    assert ok.sum() >= 15
    se = np.sqrt(0.25 / count[ok])
    assert np.all(np.abs(rate[ok] - np.array(expected)[ok]) < 5 * se)


def test_the_drivers_selection_is_the_selection_the_theory_describes():
    """preferences.select_top_successful (all successful, top 40 %) realises g for m = ceil(0.4 N)."""
    from lerobot_prefpi.ranking import Ranking, select_top_successful

    n, fraction = 10, 0.4
    m = math.ceil(fraction * n)
    rng = np.random.default_rng(2)
    util = rng.standard_normal((4000, n))
    selected = np.zeros_like(util, dtype=bool)
    for r, row in enumerate(util):
        ranking = Ranking(order=[int(e) for e in np.argsort(-row)])
        chosen = select_top_successful(ranking, {e: True for e in range(n)}, fraction)
        selected[r, chosen] = True
    rate, count = theory.SelectionSimulation(util, selected).rate_in_bins(np.linspace(-1.0, 2.0, 13))
    centres = np.linspace(-1.0, 2.0, 13)[:-1] + 0.125
    g = theory.selection_probability(normal_cdf(centres), n, m)
    ok = count >= 1000
    assert ok.sum() >= 8
    # bins are 0.25 wide: allow their curvature (~0.02) on top of 5 s.e.
    assert np.all(np.abs(rate[ok] - g[ok]) < 5 * np.sqrt(0.25 / count[ok]) + 0.03)


def toy_sample(rng, shape):
    hi = rng.random(shape) < W[1]
    return np.where(
        hi, MU[1] + SD[1] * rng.standard_normal(shape), MU[0] + SD[0] * rng.standard_normal(shape)
    )


def test_formula_matches_scipy_binomial_cdf():
    stats = pytest.importorskip("scipy.stats")
    F = np.concatenate([np.linspace(0, 1, 2001), [1e-300, 1e-12, 1 - 1e-12]])
    for n, m in [(1, 1), (2, 1), (10, 1), (10, 4), (10, 9), (10, 10), (40, 16), (300, 120)]:
        ours = theory.selection_probability(F, n, m)
        ref = stats.binom.cdf(m - 1, n - 1, 1 - F)
        np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12)


# ---- g: shape and edge cases ------------------------------------------------------------------
@pytest.mark.parametrize("n,m", [(2, 1), (10, 1), (10, 4), (10, 9), (40, 16), (200, 80)])
def test_g_non_decreasing_and_averages_m_over_n(n, m):
    F = np.linspace(0.0, 1.0, 20_001)
    g = theory.selection_probability(F, n, m)
    assert np.all(np.diff(g) >= -1e-15)
    assert g[0] == 0.0 and g[-1] == pytest.approx(1.0)
    assert np.trapezoid(g, F) == pytest.approx(m / n, abs=1e-6)  # E[g(U)] = m / N
    u = np.linspace(-5, 5, 2001)  # and in u, through the CDF
    assert np.all(np.diff(theory.selection_probability(toy_cdf(u), n, m)) >= -1e-15)


def test_edge_cases():
    F = np.linspace(0.0, 1.0, 11)
    for n in (1, 2, 10, 40):
        np.testing.assert_array_equal(
            theory.selection_probability(F, n, n), np.ones_like(F)
        )  # m = N: everyone
        np.testing.assert_allclose(
            theory.selection_probability(F, n, 1), F ** (n - 1), atol=1e-15
        )  # m = 1: the best
    assert theory.selection_probability(0.3, np.int64(10), np.int64(4)).shape == ()
    assert theory.log_selection_probability(0.0, 10, 4) == pytest.approx(
        math.log(np.finfo(float).tiny)
    )  # floored, finite


def test_bad_input_names_the_argument():
    for m in (0, 11, -1, 2.5, True):
        with pytest.raises(ValueError, match=r"`m`.*\[1, n=10\]"):
            theory.selection_probability(0.5, 10, m)
    for n in (0, -3, 1.0, None):
        with pytest.raises(ValueError, match="`n`"):
            theory.selection_probability(0.5, n, 1)
    for F in (1.5, -0.1, np.nan, [0.2, np.inf]):
        with pytest.raises(ValueError, match="`cdf_values`"):
            theory.selection_probability(F, 10, 4)
    with pytest.raises(ValueError, match="`m`"):
        theory.monte_carlo_selection_probability([0.0], normal, 5, 6)
    with pytest.raises(ValueError, match="`num_trials`"):
        theory.monte_carlo_selection_probability([0.0], normal, 5, 2, num_trials=0)
    with pytest.raises(ValueError, match="`num_rounds`"):
        theory.simulate_top_m_selection(normal, 5, 2, num_rounds=0)
    with pytest.raises(ValueError, match="`u` and `log_g`"):
        theory.tilted_moments([0.0, 1.0], [0.0], [1.0])
    with pytest.raises(ValueError, match="strictly increasing"):
        theory.tilted_moments([1.0, 0.0], [0.0, 0.0], [1.0], density=[1.0, 1.0])


# ---- the tilt p g^w -----------------------------------------------------------------------------
def test_tilted_mean_non_decreasing_in_w_with_derivative_cov():
    n, m = 40, 16
    grid = np.linspace(-7.0, 7.0, 8001)
    log_g = theory.log_selection_probability(toy_cdf(grid), n, m)
    scales = np.linspace(0.0, 10.0, 41)
    mom = theory.tilted_moments(grid, log_g, scales, density=toy_pdf(grid))
    assert np.all(np.diff(mom.mean) >= -1e-12) and np.all(mom.cov_u_log_g >= 0)
    assert mom.mean[-1] > mom.mean[4] > mom.mean[0] + 1.0  # w = 10 > w = 1 > w = 0, clearly
    assert mom.mean[0] == pytest.approx(W[1] * MU[1], abs=1e-6)  # w = 0 is p
    for w in (0.5, 2.0, 5.0):  # dE_w[U]/dw = Cov_w(U, log g)
        h = 1e-4
        lo, mid, hi = theory.tilted_moments(grid, log_g, [w - h, w, w + h], density=toy_pdf(grid)).mean
        cov = theory.tilted_moments(grid, log_g, [w], density=toy_pdf(grid)).cov_u_log_g[0]
        assert (hi - lo) / (2 * h) == pytest.approx(cov, rel=1e-4)
    # sample mode (importance weights on draws from p) agrees with the grid
    x = toy_sample(np.random.default_rng(3), (200_000,))
    ms = theory.tilted_moments(x, theory.log_selection_probability(toy_cdf(x), n, m), scales[::8])
    np.testing.assert_allclose(ms.mean, mom.mean[::8], atol=0.02)
    assert np.all(ms.effective_sample_size > 10_000) and np.all(np.isnan(mom.effective_sample_size))


def test_w1_tilt_is_the_mean_of_the_selected_rollouts():
    """p+ ∝ p g: E_1[U] equals the mean utility of what top-m selection actually keeps."""
    n, m = 10, 4
    sim = theory.simulate_top_m_selection(toy_sample, n, m, num_rounds=20_000, seed=4)
    grid = np.linspace(-7.0, 7.0, 8001)
    e1 = theory.tilted_moments(
        grid, theory.log_selection_probability(toy_cdf(grid), n, m), [1.0], density=toy_pdf(grid)
    )
    kept = sim.utilities[sim.selected]
    assert e1.mean[0] == pytest.approx(kept.mean(), abs=5 * kept.std() / math.sqrt(kept.size))


# ---- a trained 2-D model with real CFG ---------------------------------------------------------
@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("prefpi_theory_check_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve their module
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.mark.parametrize("objective", ["flow", "ddim"])
def test_trained_2d_cfg_mean_utility_grows_with_w(example, objective):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        d = np.array([1.0, 0.5]) / math.hypot(1.0, 0.5)
        base, preferred = example.preference_data(example.Ring(), d, rounds=2000, n=10, m=4, seed=0)
        model = example.train_toy_cfg_model(base, preferred, objective=objective, steps=400, seed=0)
        mean = {
            w: float((example.sample_cfg(model, w, objective=objective, num_samples=2000, seed=1) @ d).mean())
            for w in (0.0, 1.0, 5.0)
        }
    finally:
        torch.set_num_threads(threads)
    # over 10 seeds x 2 objectives the gaps were >= 1.14 and >= 0.57; |w0| <= 0.22, |w1 - D+| <= 0.13
    assert mean[1.0] > mean[0.0] + 0.5, mean
    assert mean[5.0] > mean[1.0] + 0.25, mean
    assert abs(mean[0.0] - float((base @ d).mean())) < 0.3, mean  # w = 0 samples p
    assert abs(mean[1.0] - float((preferred @ d).mean())) < 0.3, mean  # w = 1 imitates D+
