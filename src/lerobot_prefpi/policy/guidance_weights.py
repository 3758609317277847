"""Where to guide, learned from the ranked data: per state and action dimension weights m(s, d) in [0, 1].

Guidance extrapolates the learned difference of the two branches, ``w (pred_cond - pred_uncond)``. Where
the preferred rollouts D+ and the other successful ones ask for the same actions, that difference is the
fine-tune's noise, and w multiplies it (on the WidowX sim: one offset shared by the approach, the carry
and the place, which broke the grasp and the place at large w). The guidance weights deploy instead

    w(s, d) = 1 + (w - 1) m(s, d)

with ``m`` estimated from the successful rollouts and their ranking:

1. **Regions of like states.** k-means (``regions`` centres) over the policy's own observation features
   of every frame of the rollouts (what its denoiser is conditioned on: normalised state, environment state
   and camera embeddings, its observation history included), standardised. On the WidowX sim the regions
   come out as the task's phases and places (the approach, the lift, the carry, the place). The steering
   driver fits them once, on the first iteration's rollouts (the base's behaviour), and keeps them: as the
   policy moves, its new states fall in the regions they grew out of, whose evidence keeps adding up.
2. **Evidence per region, episodes as units.** In each region, every episode that visits it gives its mean
   action chunk there (normalised, averaged over the chunk's time, per action dimension); within each
   iteration, Welch's t of the episodes its ranking preferred against its other successful ones, per
   dimension, and the iterations' t added up (Stouffer's rule, weighted by the episodes each compares):
   every ranking is evidence of its own, compared among the rollouts of one policy, and the evidence
   grows with the labels. One frame's difference is noise; an episode's mean over a region is the unit
   the ranking chose.
3. **Calibrated against a null.** The same t for ``null_draws`` stand-ins for the preferred episodes (from
   each iteration as many random successful rollouts as its ranking preferred: with no preference in the
   rankings, the preferred ones are one more such draw) gives the null's spread;
   ``m_region = clip((|t| - t_low) / (t_high - t_low), 0, 1)``
   with ``t_low`` the larger of ``t_floor`` and the null draws' ``null_quantile`` of |t| over every
   region and dimension, ``t_high = t_low + t_span``. Regions that fewer than ``min_episodes`` episodes of
   either side visit get 0.
4. **Not past where rollouts failed.** The failed rollouts' mean actions against their iterations' successful
   ones, the same t: in a region and dimension where they went the preferred way further than the successful
   ones (a carry held so high that it never came down to the plate, say), m is scaled down by the same ramp
   (to 0 at ``t_high``): guidance stops where going further already failed.
5. **Smooth across regions.** ``m(s) = sum_c softmax_c(-|z(s) - mu_c|^2 / (2 tau^2)) m_c``, ``tau^2`` set so
   that a typical frame's nearest region weighs 10 times its second nearest: a chunk's weights change
   gradually from one region to the next, never in a jump.

Everything here is a tensor function; the steering driver collects the features and fits the module
after each iteration's selection (``steering/weights.py``). The fitted module lives in the policy's
state dict as buffers only (never trained by a fine-tune) and travels with the checkpoint, so
``lerobot-eval`` and every other LeRobot pipeline sample with the same weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class GuidanceWeightsConfig:
    """The learned guidance weights' shape (saved in the policy's config; the values are buffers).

    Attributes:
        feature_dim: size of the observation features m reads (the policy's denoiser conditioning, without
            the preference condition).
        action_dim: action dimensions (one weight each).
        regions: k-means centres over the observation features.
    """

    feature_dim: int
    action_dim: int
    regions: int = 12

    def __post_init__(self) -> None:
        for name in ("feature_dim", "action_dim", "regions"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`guidance_weights.{name}` must be an integer >= 1, got {value!r}.")


class GuidanceWeights(nn.Module):
    """m(s, d): features (B, F) -> weights (B, D) in [0, 1]. Buffers only (persistent, no parameters)."""

    def __init__(self, config: GuidanceWeightsConfig):
        super().__init__()
        self.config = config
        f, d, k = config.feature_dim, config.action_dim, config.regions
        self.register_buffer("feature_mean", torch.zeros(f))
        self.register_buffer("feature_scale", torch.ones(f))
        self.register_buffer("centres", torch.zeros(k, f))  # in standardised units
        self.register_buffer("tau2", torch.ones(()))  # the soft assignment's squared width
        self.register_buffer("region_weights", torch.zeros(k, d))  # m of each region and action dimension

    def standardise(self, features: Tensor) -> Tensor:
        if features.ndim != 2 or features.shape[1] != self.config.feature_dim:
            raise ValueError(f"guidance weights read (batch, {self.config.feature_dim}) observation features, got "
                             f"shape {tuple(features.shape)} (was the policy's observation layout changed after the "
                             f"weights were fit?).")
        return (features.to(self.centres.dtype) - self.feature_mean) / self.feature_scale

    def assignment(self, features: Tensor) -> Tensor:
        """Each sample's soft share of every region, (B, regions), rows summing to 1."""
        z = self.standardise(features)
        d2 = torch.cdist(z, self.centres).pow(2)  # (B, K)
        return torch.softmax(-d2 / (2 * self.tau2), dim=-1)

    FLOOR = 0.01  # a weight below this is 0 (it changes w by under 1% of w - 1): such chunks run one branch

    def forward(self, features: Tensor) -> Tensor:
        """m (B, D) in [0, 1]; exactly 0 below ``FLOOR`` (the soft assignment is never exactly 0 by itself)."""
        m = self.assignment(features) @ self.region_weights
        return m * (m >= self.FLOOR)


@dataclass
class FitReport:
    """What a fit saw: per region, the episodes on each side, D+'s t and the weights; the null's threshold."""

    t_low: float
    t_high: float
    episodes_per_region: list[list[int]]  # [preferred, others] per region
    frames_per_region: list[int]
    t: list[list[float]]  # D+ against the others, per region and dimension
    weights: list[list[float]]  # m per region and dimension

    def to_json(self) -> dict:
        return {"t_low": round(self.t_low, 3), "t_high": round(self.t_high, 3),
                "episodes_per_region": self.episodes_per_region, "frames_per_region": self.frames_per_region,
                "t": [[round(v, 2) for v in row] for row in self.t],
                "weights": [[round(v, 3) for v in row] for row in self.weights]}


def kmeans(x: Tensor, k: int, generator: torch.Generator, iterations: int = 50) -> tuple[Tensor, Tensor]:
    """k-means++ seeded Lloyd iterations on (N, F): (centres (k, F), labels (N,))."""
    n = x.shape[0]
    k = min(k, n)
    centres = x[torch.randint(n, (1,), generator=generator)]
    for _ in range(1, k):
        d2 = torch.cdist(x, centres).pow(2).min(1).values
        centres = torch.cat([centres, x[torch.multinomial(d2 + 1e-12, 1, generator=generator)]])
    for _ in range(iterations):
        labels = torch.cdist(x, centres).argmin(1)
        moved = torch.stack([x[labels == c].mean(0) if bool((labels == c).any()) else centres[c] for c in range(k)])
        if torch.allclose(moved, centres):
            break
        centres = moved
    return centres, torch.cdist(x, centres).argmin(1)


def region_t(means: Tensor, visits: Tensor, group: Tensor, min_episodes: int) -> tuple[Tensor, Tensor]:
    """Welch's t of ``group`` against the other episodes per region and dimension.

    Args:
        means: (E, K, D) each episode's mean target in each region (anything where it does not visit).
        visits: (E, K) bool, the episode visits the region.
        group: (E,) bool, the episodes of the group.
    Returns:
        t (K, D) (0 where either side has fewer than ``min_episodes`` episodes) and the counts (K, 2).
    """
    stats = []
    for side in (group, ~group):
        w = (visits & side[:, None]).float()  # (E, K)
        n = w.sum(0)  # (K,)
        mean = (w[..., None] * means).sum(0) / n.clamp_min(1)[:, None]
        var = (w[..., None] * (means - mean).pow(2)).sum(0) / (n - 1).clamp_min(1)[:, None]
        stats.append((n, mean, var))
    (n1, m1, v1), (n0, m0, v0) = stats
    se = (v1 / n1.clamp_min(1)[:, None] + v0 / n0.clamp_min(1)[:, None]).sqrt()
    t = (m1 - m0) / se.clamp_min(1e-6)
    ok = (n1 >= min_episodes) & (n0 >= min_episodes)
    return t * ok[:, None], torch.stack([n1, n0], 1)


def stratified_t(means: Tensor, visits: Tensor, group: Tensor, strata: Tensor, min_episodes: int) -> Tensor:
    """Welch's t of ``group`` against the others within each stratum (an iteration: its own ranking), combined
    over the strata by Stouffer's rule weighted by the episodes each compares, (K, D)."""
    total = torch.zeros(means.shape[1:])
    weight = torch.zeros(means.shape[1])
    for s in torch.unique(strata):
        inside = strata == s
        t, sides = region_t(means, visits & inside[:, None], group & inside, min_episodes)
        w = torch.where((sides >= min_episodes).all(1), sides.sum(1), torch.zeros(()))  # (K,)
        total += w.sqrt()[:, None] * t
        weight += w
    return total / weight.sqrt().clamp_min(1e-9)[:, None]


def fit_guidance_weights(config: GuidanceWeightsConfig, features: Tensor, targets: Tensor, episode: Tensor,
                         preferred: Tensor, accepted: Tensor, null_draws: Sequence[Tensor], *,
                         strata: Tensor | None = None, ranked: Tensor | None = None, failed: Tensor | None = None,
                         regions_from: GuidanceWeights | None = None, t_floor: float = 3.0,
                         t_span: float = 2.0, null_quantile: float = 0.99, min_episodes: int = 4,
                         seed: int = 0) -> tuple[GuidanceWeights, FitReport]:
    """Fit the regions and their weights.

    Args:
        features: (N, F) observation features of every frame (of the successful rollouts, and of ``failed``).
        targets: (N, D) each frame's action chunk, normalised, averaged over the chunk's time.
        episode: (N,) long, the frame's episode (0 .. E-1).
        preferred: (E,) bool, D+ (the conditional branch's episodes).
        accepted: (E,) bool, the unconditional branch's episodes (the direction guidance extrapolates is D+
            against these).
        null_draws: stand-ins for ``ranked``, each (E,) bool.
        strata: (E,) long, each episode's iteration: the evidence compares the preferred with the others within
            an iteration (one ranking) and adds the iterations up; None = one stratum.
        ranked: (E,) bool, the episodes their own iteration's ranking preferred (the evidence's group); None = D+.
        failed: (E,) bool, failed rollouts among the episodes (their frames join the regions' means, not the
            preferred / other comparison); None = none.
        regions_from: weights fit before (an earlier iteration's): their regions are kept (standardisation,
            centres, width), so a region's evidence keeps adding up as the policy moves; None = new regions.
    """
    n, f = features.shape
    if targets.shape != (n, config.action_dim) or episode.shape != (n,) or f != config.feature_dim:
        raise ValueError(f"fit_guidance_weights: features {tuple(features.shape)}, targets {tuple(targets.shape)} and "
                         f"episode {tuple(episode.shape)} must be (N, {config.feature_dim}), (N, {config.action_dim}) "
                         f"and (N,).")
    e = int(episode.max()) + 1
    masks = [preferred, accepted, *null_draws, *(m for m in (strata, ranked, failed) if m is not None)]
    if any(m.shape != (e,) for m in masks):
        raise ValueError(f"fit_guidance_weights: preferred, accepted, strata, ranked and every null draw must be "
                         f"({e},) "
                         f"per-episode tensors.")
    if len(null_draws) < 2:
        raise ValueError(f"fit_guidance_weights needs at least 2 null draws, got {len(null_draws)}.")
    gen = torch.Generator().manual_seed(seed)
    x = features.float()
    if regions_from is not None:
        if regions_from.config.feature_dim != f or regions_from.config.regions != config.regions:
            kept = regions_from.config
            raise ValueError(f"fit_guidance_weights: the regions to keep have {kept.regions} centres over "
                             f"{kept.feature_dim} features; this fit asks for {config.regions} over {f}.")
        mean, scale = regions_from.feature_mean.clone(), regions_from.feature_scale.clone()
        centres, tau2 = regions_from.centres.clone(), regions_from.tau2.clone()
        z = (x - mean) / scale
        labels = torch.cdist(z, centres).argmin(1)
    else:
        mean, scale = x.mean(0), x.std(0).clamp_min(1e-3)
        z = (x - mean) / scale
        centres, labels = kmeans(z, config.regions, gen)
        k = centres.shape[0]
        if k < config.regions:  # fewer frames than regions: pad with unreachable centres
            centres = torch.cat([centres, torch.full((config.regions - k, f), 1e6)])
        # the soft assignment's width: a typical frame's nearest region weighs 10 times its second nearest
        d2 = torch.cdist(z, centres).pow(2).topk(2, dim=1, largest=False).values if config.regions > 1 else None
        tau2 = (d2[:, 1] - d2[:, 0]).median().clamp_min(1e-6) / (2 * math.log(10)) if d2 is not None else torch.ones(())
    y = targets.float()
    kk, d = config.regions, config.action_dim
    sums = torch.zeros(e, kk, d).index_put_((episode, labels), y, accumulate=True)
    counts = torch.zeros(e, kk).index_put_((episode, labels), torch.ones(n), accumulate=True)
    means = sums / counts.clamp_min(1)[..., None]
    visits = counts >= 2
    strata = torch.zeros(e, dtype=torch.long) if strata is None else strata
    ranked = preferred if ranked is None else ranked
    ok = visits if failed is None else visits & ~failed[:, None]  # the successful episodes' visits
    t = stratified_t(means, ok, ranked, strata, min_episodes)
    _, sides = region_t(means, ok, ranked, 1)
    null_t = torch.stack([stratified_t(means, ok, draw, strata, min_episodes) for draw in null_draws])  # (R, K, D)
    t_low = max(t_floor, float(torch.quantile(null_t.abs().flatten().double(), null_quantile)))
    t_high = t_low + t_span
    m = ((t.abs() - t_low) / (t_high - t_low)).clamp(0.0, 1.0)
    if failed is not None and bool(failed.any()):
        # not where the failed rollouts went further the preferred way than the successful ones of their iterations
        t_fail = stratified_t(means, visits, failed, strata, min_episodes)  # failed against successful, (K, D)
        overshoot = (t_fail * torch.sign(t)).clamp_min(0.0)  # how far past the successful ones, the preferred way
        m = m * (1.0 - ((overshoot - t_low) / (t_high - t_low)).clamp(0.0, 1.0))
    module = GuidanceWeights(config)
    with torch.no_grad():
        module.feature_mean.copy_(mean)
        module.feature_scale.copy_(scale)
        module.centres.copy_(centres)
        module.tau2.fill_(float(tau2))
        module.region_weights.copy_(m)
    report = FitReport(t_low=t_low, t_high=t_high, episodes_per_region=sides.int().tolist(),
                       frames_per_region=torch.bincount(labels, minlength=kk).tolist(), t=t.tolist(),
                       weights=m.tolist())
    return module, report


__all__ = ["FitReport", "GuidanceWeights", "GuidanceWeightsConfig", "fit_guidance_weights", "kmeans", "region_t"]
