"""Why PrefPI moves the behaviour: the selection probability of top-m selection and the tilt.

Numbers for the argument in docs/theory.md ("Why it works"), numpy only (no
torch, no scipy), so it can be imported anywhere.

Provenance: the PrefPI paper's argument (preference-guided policy iteration with classifier-free
guidance). Let each of N i.i.d. rollouts of pi_k have a latent utility U with CDF F, and keep
the top m by the ranking (D+_k). A rollout with utility u is kept iff fewer than m of the other
N - 1 beat it, and the number that beat it is Binomial(N - 1, 1 - F(u)), so

    g(u) = Pr(selected | U = u) = sum_{j < m} C(N-1, j) (1 - F(u))^j F(u)^(N-1-j)
         = BinomCDF(m - 1; N - 1, 1 - F(u)),

non-decreasing in u (more of the other rollouts beat a smaller u) and averaging to
E[g(U)] = m / N. Hence the preferred data has density p+(tau) = p(tau) g(U(tau)) N / m, i.e.
p+/p ∝ g(U). A network trained on p (unconditional branch) and p+ (conditional branch) and
sampled with classifier-free guidance at scale w follows the score

    grad log p + w (grad log p+ - grad log p) = grad log [p g(U)^w],

so at the data end of the sampler it targets the tilted density p_w ∝ p g(U)^w (exactly at zero
noise; at intermediate noise levels the guided score is only an approximation of the noised p_w's,
see docs/theory.md). The expected utility under the tilt grows with w:

    d/dw E_w[U] = Cov_w(U, log g(U)) >= 0,

because U and log g(U) are both non-decreasing functions of U (Chebyshev's association
inequality). w = 0 is p, w = 1 is p+, w > 1 extrapolates.

Examples::

    import numpy as np
    from lerobot_prefpi import theory

    u = np.linspace(-3, 3, 201)
    F = theory.normal_mixture_cdf(u, weights=[1.0], means=[0.0], stds=[1.0])
    g = theory.selection_probability(F, n=40, m=16)            # the paper's N = 40, top 40 %
    mc = theory.monte_carlo_selection_probability(
        u[::20], lambda rng, size: rng.standard_normal(size), n=40, m=16, seed=0)
    mom = theory.tilted_moments(u, theory.log_selection_probability(F, 40, 16), [0, 1, 5],
                                density=np.exp(-u**2 / 2))
    mom.mean        # E_w[U] for w = 0, 1, 5: non-decreasing

``examples/theory_check.py`` checks all of it, then the same on a trained 2-D CFG model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

# Sampler of utilities: (rng, shape) -> array of that shape.
UtilitySampler = Callable[[np.random.Generator, tuple[int, ...]], np.ndarray]

_LOG_TINY = math.log(np.finfo(np.float64).tiny)  # floor for log g where g underflows to 0


def _check_n_m(n: int, m: int) -> tuple[int, int]:
    """Validate (N, m) and return them as ints; the errors name the argument."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"`n` (rollouts per iteration, N) must be an integer >= 1, got {n!r}.")
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not (1 <= m <= n):
        raise ValueError(f"`m` (number selected, top-m) must be an integer in [1, n={int(n)}], got {m!r}.")
    return int(n), int(m)


def _check_cdf(cdf_values: np.ndarray | Sequence[float] | float) -> np.ndarray:
    F = np.asarray(cdf_values, dtype=np.float64)
    if not np.all(np.isfinite(F)) or np.any(F < 0.0) or np.any(F > 1.0):
        bad = F[~(np.isfinite(F) & (F >= 0.0) & (F <= 1.0))].ravel()[:5]
        raise ValueError(
            "`cdf_values` must be CDF values F(u) in [0, 1] (the utility's CDF at each u), "
            f"got e.g. {bad.tolist()}."
        )
    return F


def log_selection_probability(cdf_values: np.ndarray | Sequence[float] | float, n: int, m: int) -> np.ndarray:
    """log g(u) = log BinomCDF(m - 1; N - 1, 1 - F(u)), computed in log space.

    Args:
        cdf_values: F(u), the CDF of the utility at each u, any shape, values in [0, 1].
        n: N, the number of i.i.d. rollouts ranked together (>= 1).
        m: the number selected, top-m (1 <= m <= N).

    Returns:
        log g, same shape as ``cdf_values``; 0 everywhere when m = N. Where g underflows (F = 0
        with m < N) the value is floored at log(float64 tiny) ~ -708 instead of -inf, so that
        g^w = exp(w log g) is 1 at w = 0 and ~0 for w > 0.

    Both binomial tails are summed as log-add-exp loops (O(N) vector operations, O(size) memory):
    the lower tail is log g, the upper tail log(1 - g), used through log1p where g > 1/2 so that
    g near 1 keeps full precision; no product under/overflows for F near 0 or 1.
    """
    n, m = _check_n_m(n, m)
    F = _check_cdf(cdf_values)
    if m == n:  # every rollout is selected
        return np.zeros_like(F)
    k = n - 1  # the other rollouts
    q = 1.0 - F  # Pr(another rollout beats u)
    with np.errstate(divide="ignore"):
        log_q, log_p = np.log(q), np.log(F)
    lower = np.full_like(F, -np.inf)  # log sum_{j < m} of the Binomial(k, q) pmf: log g
    upper = np.full_like(F, -np.inf)  # log sum_{j >= m}: log (1 - g)
    for j in range(k + 1):  # m - 1 < k here
        log_comb = math.lgamma(k + 1) - math.lgamma(j + 1) - math.lgamma(k - j + 1)
        term = log_comb + (j * log_q if j > 0 else 0.0) + ((k - j) * log_p if j < k else 0.0)
        if j < m:
            lower = np.logaddexp(lower, term)
        else:
            upper = np.logaddexp(upper, term)
    # near g = 1 the complement is the accurate one (log1p(-(1 - g))); elsewhere the direct sum
    with np.errstate(divide="ignore", invalid="ignore"):  # the branch np.where discards
        out = np.where(upper < math.log(0.5), np.log1p(-np.exp(upper)), lower)
    return np.maximum(np.minimum(out, 0.0), _LOG_TINY)


def selection_probability(cdf_values: np.ndarray | Sequence[float] | float, n: int, m: int) -> np.ndarray:
    """g(u) = Pr(selected | U = u) for top-m selection among N i.i.d. rollouts.

        g(u) = sum_{j < m} C(N-1, j) (1 - F(u))^j F(u)^(N-1-j)

    Edge cases: m = N gives g = 1; m = 1 gives F(u)^(N-1); N = 1 (so m = 1) gives 1. For a
    continuous utility E[g(U)] = m / N. See :func:`log_selection_probability` for the arguments.
    """
    g = np.exp(log_selection_probability(cdf_values, n, m))
    return np.where(g <= math.exp(_LOG_TINY) * (1 + 1e-12), 0.0, g)


@dataclass
class MonteCarloEstimate:
    """Monte-Carlo estimate of g at given utilities.

    Attributes:
        probability: (U,) fraction of simulated iterations in which the rollout was selected.
        stderr: (U,) binomial standard error, sqrt(g (1 - g) / num_trials).
        num_trials: simulated iterations per utility value.
    """

    probability: np.ndarray
    stderr: np.ndarray
    num_trials: int


def monte_carlo_selection_probability(
    u: np.ndarray | Sequence[float],
    sample_utility: UtilitySampler,
    n: int,
    m: int,
    *,
    num_trials: int = 20_000,
    seed: int | None = None,
) -> MonteCarloEstimate:
    """Estimate g(u) by simulating the selection: one rollout has utility u, N - 1 others are drawn.

    Each trial ranks the N utilities best first (ties broken uniformly at random, as an arbitrary
    ranking would) and keeps the top m; the estimate is the fraction of trials that keep the
    rollout with utility u. The same N - 1 other draws are reused for every u (common random
    numbers), so differences between u values have low noise.

    Args:
        u: (U,) utilities to estimate g at.
        sample_utility: ``(rng, shape) -> utilities`` drawing i.i.d. from the utility distribution.
        n, m: N rollouts, top-m selected (as in :func:`selection_probability`).
        num_trials: simulated iterations per u.
        seed: seed for ``numpy.random.default_rng``.
    """
    n, m = _check_n_m(n, m)
    if isinstance(num_trials, bool) or not isinstance(num_trials, (int, np.integer)) or num_trials < 1:
        raise ValueError(f"`num_trials` must be an integer >= 1, got {num_trials!r}.")
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    rng = np.random.default_rng(seed)
    others = np.asarray(sample_utility(rng, (num_trials, n - 1)), dtype=np.float64).reshape(num_trials, n - 1)
    tiebreak = rng.random((num_trials, n))  # column 0 is the rollout with utility u
    prob = np.empty_like(u)
    for i, ui in enumerate(u):
        # rank of u among N = (# others strictly better) + (# tied others that win the tie-break)
        better = (others > ui) | ((others == ui) & (tiebreak[:, 1:] > tiebreak[:, :1]))
        prob[i] = np.mean(better.sum(axis=1) < m)
    return MonteCarloEstimate(prob, np.sqrt(prob * (1 - prob) / num_trials), int(num_trials))


@dataclass
class SelectionSimulation:
    """Repeated top-m selection among N i.i.d. rollouts, literally: sort, keep the first m.

    Attributes:
        utilities: (R, N) utilities of R simulated iterations.
        selected: (R, N) bool, exactly m True per row (the top m by utility).
    """

    utilities: np.ndarray
    selected: np.ndarray

    def rate_in_bins(self, edges: np.ndarray | Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Pr(selected | U in bin): (rate (B,), count (B,)) for the B = len(edges) - 1 bins.

        The rate is NaN for an empty bin. It estimates the average of g over the bin (weighted by
        p), which is g at the bin's centre up to O(width^2).
        """
        edges = np.asarray(edges, dtype=np.float64)
        idx = np.digitize(self.utilities.ravel(), edges) - 1
        ok = (idx >= 0) & (idx < len(edges) - 1)
        count = np.bincount(idx[ok], minlength=len(edges) - 1).astype(np.float64)
        hits = np.bincount(idx[ok], weights=self.selected.ravel()[ok], minlength=len(edges) - 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return hits / count, count


def simulate_top_m_selection(
    sample_utility: UtilitySampler, n: int, m: int, *, num_rounds: int, seed: int | None = None
) -> SelectionSimulation:
    """R = ``num_rounds`` iterations of: draw N utilities, sort them best first, select the top m."""
    n, m = _check_n_m(n, m)
    if isinstance(num_rounds, bool) or not isinstance(num_rounds, (int, np.integer)) or num_rounds < 1:
        raise ValueError(f"`num_rounds` must be an integer >= 1, got {num_rounds!r}.")
    rng = np.random.default_rng(seed)
    util = np.asarray(sample_utility(rng, (num_rounds, n)), dtype=np.float64).reshape(num_rounds, n)
    order = np.argsort(-util, axis=1, kind="stable")  # best first
    selected = np.zeros_like(util, dtype=bool)
    np.put_along_axis(selected, order[:, :m], True, axis=1)
    return SelectionSimulation(util, selected)


@dataclass
class TiltedMoments:
    """Moments of U under the tilted density p_w(u) ∝ p(u) g(u)^w, one entry per scale w.

    Attributes:
        scale: (W,) the scales w.
        mean: (W,) E_w[U].
        cov_u_log_g: (W,) Cov_w(U, log g(U)) = d E_w[U] / dw (>= 0 when g is non-decreasing).
        effective_sample_size: (W,) Kish ESS (sum w_i)^2 / sum w_i^2 of the importance weights in
            sample mode (how many base samples the estimate rests on); NaN in grid mode.
    """

    scale: np.ndarray
    mean: np.ndarray
    cov_u_log_g: np.ndarray
    effective_sample_size: np.ndarray


def tilted_moments(
    u: np.ndarray | Sequence[float],
    log_g: np.ndarray | Sequence[float],
    scales: np.ndarray | Sequence[float] | float,
    *,
    density: np.ndarray | Sequence[float] | None = None,
) -> TiltedMoments:
    """E_w[U] and Cov_w(U, log g) under p_w ∝ p g^w, for each w in ``scales``.

    Two modes:
      * sample mode (``density=None``): ``u`` are i.i.d. samples from p; self-normalised
        importance weights g(u_i)^w, E_w[U] ≈ sum_i g_i^w u_i / sum_i g_i^w.
      * grid mode: ``u`` is an increasing grid and ``density`` the (unnormalised) p on it;
        trapezoidal integration of u p g^w / p g^w.

    Args:
        u: (M,) utilities (samples or grid).
        log_g: (M,) log g(u), e.g. from :func:`log_selection_probability`.
        scales: the guidance scales w (finite reals; w = 0 is p, w = 1 the preferred data p+).
        density: (M,) p(u) >= 0 on the grid, or None for sample mode.
    """
    u = np.asarray(u, dtype=np.float64).ravel()
    log_g = np.asarray(log_g, dtype=np.float64).ravel()
    scales = np.atleast_1d(np.asarray(scales, dtype=np.float64))
    if u.shape != log_g.shape or u.size < 2:
        raise ValueError(
            f"`u` and `log_g` must be 1-D of the same length >= 2, got {u.shape} and {log_g.shape}."
        )
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(log_g)) and np.all(log_g <= 0)):
        raise ValueError("`u` must be finite and `log_g` finite and <= 0 (log of a probability).")
    if not np.all(np.isfinite(scales)):
        raise ValueError(f"`scales` must be finite, got {scales.tolist()}.")
    if density is None:
        log_base = np.zeros_like(u)
        quad = np.full_like(u, 1.0)
    else:
        dens = np.asarray(density, dtype=np.float64).ravel()
        if dens.shape != u.shape or not np.all(np.isfinite(dens)) or np.any(dens < 0) or not np.any(dens > 0):
            raise ValueError("`density` must be finite, >= 0, not all 0, and the same length as `u`.")
        if np.any(np.diff(u) <= 0):
            raise ValueError("grid mode (`density` given) needs `u` strictly increasing.")
        with np.errstate(divide="ignore"):
            log_base = np.log(dens)
        quad = np.zeros_like(u)  # trapezoid weights
        du = np.diff(u)
        quad[:-1] += du / 2
        quad[1:] += du / 2
    mean, cov, ess = (np.empty_like(scales) for _ in range(3))
    for i, w in enumerate(scales):
        logw = log_base + w * log_g
        wt = quad * np.exp(logw - np.max(logw[quad > 0]))
        wt /= wt.sum()
        mean[i] = np.dot(wt, u)
        cov[i] = np.dot(wt, (u - mean[i]) * (log_g - np.dot(wt, log_g)))
        ess[i] = 1.0 / np.dot(wt, wt) if density is None else np.nan
    return TiltedMoments(scales, mean, cov, ess)


def normal_mixture_cdf(
    u: np.ndarray | Sequence[float] | float,
    weights: Sequence[float],
    means: Sequence[float],
    stds: Sequence[float],
) -> np.ndarray:
    """CDF of a 1-D Gaussian mixture, sum_k pi_k Phi((u - mu_k) / sigma_k) (pi normalised).

    A 2-D isotropic Gaussian mixture projected on a unit direction d (U = x . d) is the 1-D
    mixture with means mu_k . d and the same stds.
    """
    w = np.asarray(weights, dtype=np.float64)
    mu = np.asarray(means, dtype=np.float64)
    sd = np.asarray(stds, dtype=np.float64)
    if not (w.shape == mu.shape == sd.shape and w.ndim == 1 and w.size >= 1):
        raise ValueError(
            f"`weights`, `means`, `stds` must be 1-D of one length, got {w.shape}, {mu.shape}, {sd.shape}."
        )
    if np.any(w < 0) or w.sum() <= 0 or np.any(sd <= 0):
        raise ValueError("`weights` must be >= 0 with a positive sum and `stds` > 0.")
    u = np.asarray(u, dtype=np.float64)
    z = (u[..., None] - mu) / (sd * math.sqrt(2.0))
    phi = 0.5 * np.vectorize(math.erfc, otypes=[np.float64])(-z)
    return np.clip(phi @ (w / w.sum()), 0.0, 1.0)


def empirical_cdf(samples: np.ndarray | Sequence[float]) -> Callable[[np.ndarray], np.ndarray]:
    """Right-continuous empirical CDF F_n(u) = #{samples <= u} / n of observed utilities."""
    s = np.sort(np.asarray(samples, dtype=np.float64).ravel())
    if s.size == 0 or not np.all(np.isfinite(s)):
        raise ValueError("`samples` must be a non-empty array of finite utilities.")
    return lambda u: np.searchsorted(s, np.asarray(u, dtype=np.float64), side="right") / s.size
