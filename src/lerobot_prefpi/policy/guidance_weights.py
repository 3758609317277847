"""Where to guide, learned from the ranked data: per state and action dimension weights m(s, d) in [0, 1].

Guidance extrapolates the learned difference of the two branches, ``w (pred_cond - pred_uncond)``. Where
the preferred data D+ and the rest of the successful rollouts ask for the same actions, that difference is
the fine-tune's noise, and w multiplies it (on the WidowX sim: one offset shared by the approach, the carry
and the place, which broke the grasp and the place at large w). The guidance weights deploy instead

    w(s, d) = 1 + (w - 1) m(s, d)

with ``m`` estimated from the successful rollouts and their ranking, calibrated against a null:

1. **Per-frame evidence.** A small MLP trunk over the policy's own observation features (what its
   denoiser is conditioned on: normalised state, environment state and camera embeddings, its
   observation history included) is fit to each frame's action chunk (normalised, averaged over the
   chunk's time, per action dimension) on every frame; then one head per set of episodes, the trunk's
   own plus a ridge regression of the set's residuals on the trunk's features (shrunk towards no
   difference): head 0 on the accepted episodes (the unconditional branch's; reported only), head 1 on
   D+, heads 2.. on ``null_draws`` random subsets, of D+'s size, of all the successful rollouts (the
   permutation null: with no preference in the ranking, D+ is one more such draw; every head is fit the
   same way). At each frame, ``z = |f_+ - mean_r f_r| / std_r f_r``: how far D+'s prediction lies from
   the null draws', in units of their spread; each null draw is judged the same way against the others.
2. **Regional evidence.** One frame's ``z`` is noisy (few episodes pass near any one state), so the
   evidence is pooled over similar states: ``min(z, z_cap)^2`` of D+ and of each null draw, regressed
   (ridge, ``region_ridge``) on the trunk's features, gives the local mean evidence ``E_+(s)`` and
   ``E_r(s)``.
3. **The weight.** ``m = gain_d * clip((E_+ / max_r E_r - ratio_low) / (ratio_high - ratio_low), 0, 1)``:
   0 where D+'s evidence is no larger than the most extreme null draw's there, 1 where it is
   ``ratio_high`` times that; ``gain_d`` the same comparison over all frames at once (0 at the most
   extreme null draw's overall evidence, 1 at ``1 + gain_margin`` times it), so a D+ that differs from
   the successful rollouts no more than a random subset does gets m = 0 everywhere.

Everything here is a tensor function; the steering driver collects the features and fits the module
after each iteration's selection (``steering/weights.py``). The fitted module lives in the policy's
state dict as buffers only (never trained by a fine-tune) and travels with the checkpoint, so
``lerobot-eval`` and every other LeRobot pipeline sample with the same weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

ACCEPTED, PREFERRED = 0, 1  # head indices; the null heads follow


@dataclass
class GuidanceWeightsConfig:
    """The learned guidance weights' shape and the map from evidence to weight (saved in the policy's config).

    Attributes:
        feature_dim: size of the observation features m reads (the policy's denoiser conditioning, without
            the preference condition).
        action_dim: action dimensions (one weight each).
        hidden_dim: the trunk's width (two layers).
        null_draws: null heads (random subsets of the successful rollouts, D+'s size).
        z_cap: a frame's evidence counts up to this (one frame cannot make a region).
        ratio_low: m = 0 where D+'s regional evidence is at most this times the largest null draw's ...
        ratio_high: ... and 1 from this times it on (linear in between).
    """

    feature_dim: int
    action_dim: int
    hidden_dim: int = 8
    null_draws: int = 16
    z_cap: float = 3.0
    ratio_low: float = 1.5
    ratio_high: float = 2.5

    def __post_init__(self) -> None:
        for name in ("feature_dim", "action_dim", "hidden_dim", "null_draws"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`guidance_weights.{name}` must be an integer >= 1, got {value!r}.")
        if self.null_draws < 3:
            raise ValueError(f"`guidance_weights.null_draws` must be >= 3 (each null draw is judged against the "
                             f"others' spread), got {self.null_draws}.")
        for name in ("z_cap", "ratio_low", "ratio_high"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"`guidance_weights.{name}` must be a finite number > 0, got {value!r}.")
        if self.ratio_high <= self.ratio_low:
            raise ValueError(f"`guidance_weights.ratio_high` must be above ratio_low ({self.ratio_low}), got "
                             f"{self.ratio_high}.")

    @property
    def heads(self) -> int:
        return 2 + self.null_draws


class GuidanceWeights(nn.Module):
    """m(s, d): features (B, F) -> weights (B, D) in [0, 1]. Buffers only (persistent, no parameters)."""

    EPS = 1e-3  # normalised action units: a null spread below this counts as this

    def __init__(self, config: GuidanceWeightsConfig):
        super().__init__()
        self.config = config
        f, h, d, n = config.feature_dim, config.hidden_dim, config.action_dim, config.heads
        self.register_buffer("feature_mean", torch.zeros(f))
        self.register_buffer("feature_scale", torch.ones(f))
        self.register_buffer("w1", torch.zeros(h, f))
        self.register_buffer("b1", torch.zeros(h))
        self.register_buffer("w2", torch.zeros(h, h))
        self.register_buffer("b2", torch.zeros(h))
        self.register_buffer("head_w", torch.zeros(n, d, h))
        self.register_buffer("head_b", torch.zeros(n, d))
        self.register_buffer("region_w", torch.zeros(n - 1, d, h))  # regional evidence: D+, then each null draw
        self.register_buffer("region_b", torch.zeros(n - 1, d))
        self.register_buffer("gain", torch.zeros(d))  # the global evidence gate per dimension, in [0, 1]

    def hidden(self, features: Tensor) -> Tensor:
        """The trunk's features, (B, hidden_dim), for observation features (B, F)."""
        if features.ndim != 2 or features.shape[1] != self.config.feature_dim:
            raise ValueError(f"guidance weights read (batch, {self.config.feature_dim}) observation features, got "
                             f"shape {tuple(features.shape)} (was the policy's observation layout changed after the "
                             f"weights were fit?).")
        x = (features.to(self.w1.dtype) - self.feature_mean) / self.feature_scale
        x = nn.functional.mish(x @ self.w1.T + self.b1)
        return nn.functional.mish(x @ self.w2.T + self.b2)

    def predictions(self, features: Tensor) -> Tensor:
        """Every head's predicted mean action chunk, (heads, B, D), for features (B, F)."""
        return torch.einsum("bh,ndh->nbd", self.hidden(features), self.head_w) + self.head_b[:, None]

    def evidence(self, features: Tensor) -> Tensor:
        """``z = |f_+ - mean_r f_r| / (spread of the f_r + eps)``, (B, D): how far D+'s prediction lies from the null
        draws' mean, in units of the null draws' own spread (as one more draw would)."""
        pred = self.predictions(features)
        null = pred[2:]  # (R, B, D)
        r = null.shape[0]
        centre = null.mean(0)
        spread = (null - centre).pow(2).sum(0).div(r - 1).mul(1 + 1 / r).sqrt()
        return (pred[PREFERRED] - centre).abs() / (spread + self.EPS)

    def null_evidence(self, features: Tensor) -> Tensor:
        """Each null draw's evidence against the other draws, as :meth:`evidence` judges D+, (null_draws, B, D):
        the distribution the preferred draw's evidence is compared with."""
        null = self.predictions(features)[2:]  # (R, B, D)
        r = null.shape[0]
        total, squares = null.sum(0), null.pow(2).sum(0)
        centre = (total[None] - null) / (r - 1)  # the others' mean, per draw
        # the others' sum of squared deviations from their own mean
        ss = (squares[None] - null.pow(2)) - (r - 1) * centre.pow(2)
        spread = ss.clamp_min(0).div(r - 2).mul(1 + 1 / (r - 1)).sqrt()
        return (null - centre).abs() / (spread + self.EPS)

    def regional_evidence(self, features: Tensor) -> Tensor:
        """The local mean evidence of D+ (row 0) and of each null draw (rows 1..), (1 + null_draws, B, D)."""
        return torch.einsum("bh,ndh->nbd", self.hidden(features), self.region_w) + self.region_b[:, None]

    def forward(self, features: Tensor) -> Tensor:
        """m (B, D) in [0, 1]."""
        cfg = self.config
        e = self.regional_evidence(features)
        ratio = e[0] / e[1:].max(0).values.clamp_min(self.EPS)
        return self.gain * ((ratio - cfg.ratio_low) / (cfg.ratio_high - cfg.ratio_low)).clamp(0.0, 1.0)


def fit_guidance_weights(config: GuidanceWeightsConfig, features: Tensor, targets: Tensor, members: Tensor, *,
                         steps: int = 800, batch_size: int = 1024, lr: float = 3e-3, weight_decay: float = 1e-4,
                         ridge: float = 1e-2, region_ridge: float = 0.1, gain_margin: float = 0.25,
                         seed: int = 0) -> tuple[GuidanceWeights, dict]:
    """Fit the trunk on every frame, then each head by ridge regression on the trunk's features; returns the
    module and a report.

    The trunk is one regressor of the action chunk from the features over all frames (no head of its own
    set: the preferred head and the null heads are then fit by the same procedure, so the null is a fair
    one); each head is a ridge regression of its own frames' targets on the trunk's features, with
    ``ridge`` times its frame count as the penalty (its smoothness).

    Args:
        features: (N, F) observation features, one row per frame.
        targets: (N, D) each frame's action chunk, normalised, averaged over the chunk's time.
        members: (N, heads) bool: which heads' episode sets the frame belongs to (column 0 the accepted
            episodes, 1 D+, 2.. the null subsets).

    The report: every head's frame count and training error, and the mean m over the accepted and the
    preferred frames per action dimension.
    """
    n, f = features.shape
    if targets.shape != (n, config.action_dim) or members.shape != (n, config.heads) or f != config.feature_dim:
        raise ValueError(f"fit_guidance_weights: features {tuple(features.shape)}, targets {tuple(targets.shape)} and "
                         f"members {tuple(members.shape)} must be (N, {config.feature_dim}), (N, {config.action_dim}) and "
                         f"(N, {config.heads}).")
    counts = members.sum(0)
    if bool((counts == 0).any()):
        raise ValueError(f"fit_guidance_weights: every head needs frames; per head: {counts.tolist()}.")
    gen = torch.Generator().manual_seed(seed)
    x = features.float()
    y = targets.float()
    mean = x.mean(0)
    scale = x.std(0).clamp_min(1e-3)
    xs = (x - mean) / scale
    h = config.hidden_dim
    layers = [nn.Linear(f, h), nn.Linear(h, h), nn.Linear(h, config.action_dim)]
    for layer in layers:
        nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=gen)
        bound = 1 / math.sqrt(layer.in_features)
        nn.init.uniform_(layer.bias, -bound, bound, generator=gen)
    modules = nn.ModuleList(layers)
    optimizer = torch.optim.AdamW(modules.parameters(), lr=lr, weight_decay=weight_decay)
    for _ in range(steps):
        rows = torch.randint(n, (min(n, batch_size),), generator=gen) if n > batch_size else slice(None)
        hidden = nn.functional.mish(layers[1](nn.functional.mish(layers[0](xs[rows]))))
        loss = (layers[2](hidden) - y[rows]).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    module = GuidanceWeights(config)
    with torch.no_grad():
        module.feature_mean.copy_(mean)
        module.feature_scale.copy_(scale)
        module.w1.copy_(layers[0].weight)
        module.b1.copy_(layers[0].bias)
        module.w2.copy_(layers[1].weight)
        module.b2.copy_(layers[1].bias)
        phi = module.hidden(x).double()  # (N, h)
        phi1 = torch.cat([phi, torch.ones(n, 1, dtype=phi.dtype)], 1)
        base = torch.cat([layers[2].weight.T, layers[2].bias[None]]).double()  # (h + 1, D): the trunk's own head
        residual = y.double() - phi1 @ base
        eye = torch.eye(h + 1, dtype=phi.dtype)
        for k in range(config.heads):  # each head: the base plus a ridge fit of its frames' residuals (shrunk to 0)
            rows = members[:, k]
            a = phi1[rows]
            coef = base + torch.linalg.solve(a.T @ a + ridge * int(rows.sum()) * eye, a.T @ residual[rows])
            module.head_w[k].copy_(coef[:-1].T.float())
            module.head_b[k].copy_(coef[-1].float())
        # regional evidence: each draw's capped per-frame evidence, pooled over similar states (ridge on the trunk)
        cap = config.z_cap
        evidence = torch.cat([module.evidence(x)[None], module.null_evidence(x)]).clamp(max=cap).pow(2)  # (1+R, N, D)
        solve = torch.linalg.solve(phi1.T @ phi1 + region_ridge * n * eye, phi1.T)  # (h + 1, N)
        for k in range(config.heads - 1):
            coef = solve @ evidence[k].double()  # (h + 1, D)
            module.region_w[k].copy_(coef[:-1].T.float())
            module.region_b[k].copy_(coef[-1].float())
        # the global gate per dimension: D+'s overall evidence (the mean over all frames) against the null draws'
        overall, null_overall = evidence[0].mean(0), evidence[1:].mean(1)  # (D,), (R, D)
        top = null_overall.max(0).values.clamp_min(1e-12)
        module.gain.copy_(((overall / top - 1.0) / gain_margin).clamp(0.0, 1.0))
        pred = module.predictions(x)  # (heads, N, D)
        err = (pred - y[None]).pow(2).mean(-1).T  # (N, heads)
        per_head = (err * members.float()).sum(0) / counts.float()
        m = module(x)
    report = {
        "frames_per_head": counts.tolist(),
        "trunk_loss": round(float(loss.detach()), 6),
        "train_mse_per_head": [round(float(v), 6) for v in per_head],
        "gain": [round(float(v), 4) for v in module.gain],
        "evidence_overall": [round(float(v), 4) for v in overall],
        "null_evidence_overall_max": [round(float(v), 4) for v in top],
        "mean_weight_accepted": [round(float(v), 4) for v in m[members[:, ACCEPTED]].mean(0)],
        "mean_weight_preferred": [round(float(v), 4) for v in m[members[:, PREFERRED]].mean(0)],
    }
    return module, report
