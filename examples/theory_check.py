"""The theory behind PrefPI, checked numerically (docs/theory.md).

Part A, a 1-D toy with a known utility distribution (a two-component Gaussian mixture):
  * g(u) = Pr(selected | U = u) for top-m of N: the formula vs simulated selection;
  * g non-decreasing in u; E[g(U)] = m / N;
  * E_w[U] under p g^w non-decreasing in w, with dE_w[U]/dw = Cov_w(U, log g).

Part B, a trained 2-D model with real classifier-free guidance:
  * base p = a ring of 8 Gaussians in 2-D, utility U(x) = x . d for a unit direction d;
  * rounds of N samples from p, the top m by U form the preferred set D+ (PrefPI's selection);
  * one small MLP denoiser with a condition embedding {uncond, cond}, trained on p (uncond) and
    D+ (cond), episodes drawn uncond : cond = 0.4 : 1 as in PrefPI;
  * sampled with ``lerobot_prefpi.policy.guidance``'s CFG guider at each w, mean U vs w,
    next to the tilted-density prediction E_w[U] under p g^w (importance weights on base samples).

    .venv/bin/python examples/theory_check.py                   # flow matching, ~25 s on 2 CPU cores
    .venv/bin/python examples/theory_check.py --objective ddim  # epsilon prediction, DDIM sampling
    .venv/bin/python examples/theory_check.py --steps 6000 --scales 0 1 2 3 5 8 --out outputs/theory

Prints the tables and writes ``<out>/theory_check.png``.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_prefpi import theory
from lerobot_prefpi.policy.guidance import CFGConfig, make_guider

# ---- Part A: the 1-D toy --------------------------------------------------------------------
TOY_WEIGHTS, TOY_MEANS, TOY_STDS = [0.7, 0.3], [0.0, 2.5], [1.0, 0.5]  # utility distribution p(u)


def toy_sample(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    comp = rng.random(shape) < TOY_WEIGHTS[1]
    return np.where(
        comp,
        TOY_MEANS[1] + TOY_STDS[1] * rng.standard_normal(shape),
        TOY_MEANS[0] + TOY_STDS[0] * rng.standard_normal(shape),
    )


def toy_cdf(u: np.ndarray) -> np.ndarray:
    return theory.normal_mixture_cdf(u, TOY_WEIGHTS, TOY_MEANS, TOY_STDS)


def toy_pdf(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u)[..., None]
    mu, sd, w = np.array(TOY_MEANS), np.array(TOY_STDS), np.array(TOY_WEIGHTS)
    return (w * np.exp(-0.5 * ((u - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))).sum(-1)


@dataclass
class ToyResult:
    u: np.ndarray  # (U,) where g was checked
    g: dict[tuple[int, int], np.ndarray]  # (N, m) -> formula
    mc: dict[tuple[int, int], theory.MonteCarloEstimate]  # (N, m) -> simulation
    grid: np.ndarray  # fine grid for the curves
    g_grid: dict[tuple[int, int], np.ndarray]
    tilt_grid: theory.TiltedMoments  # grid integration, for (n, m)
    tilt_samples: theory.TiltedMoments  # importance weights on base samples, for (n, m)


def run_toy(n: int, m: int, scales: list[float], *, trials: int, seed: int) -> ToyResult:
    pairs = sorted({(n, m), (n, 1), (n, n), (10, 4)})
    u = np.linspace(-2.0, 4.0, 13)
    grid = np.linspace(-6.0, 6.0, 4001)
    g = {p: theory.selection_probability(toy_cdf(u), *p) for p in pairs}
    mc = {
        p: theory.monte_carlo_selection_probability(u, toy_sample, *p, num_trials=trials, seed=seed)
        for p in pairs
    }
    g_grid = {p: theory.selection_probability(toy_cdf(grid), *p) for p in pairs}
    tilt_grid = theory.tilted_moments(
        grid, theory.log_selection_probability(toy_cdf(grid), n, m), scales, density=toy_pdf(grid)
    )
    x = toy_sample(np.random.default_rng(seed + 1), (200_000,))
    tilt_samples = theory.tilted_moments(x, theory.log_selection_probability(toy_cdf(x), n, m), scales)
    return ToyResult(u, g, mc, grid, g_grid, tilt_grid, tilt_samples)


# ---- Part B: a trained 2-D CFG model ----------------------------------------------------------
@dataclass
class Ring:
    """Base distribution p: n_modes isotropic Gaussians on a circle."""

    n_modes: int = 8
    radius: float = 2.0
    std: float = 0.3

    @property
    def means(self) -> np.ndarray:  # (K, 2)
        a = 2 * np.pi * np.arange(self.n_modes) / self.n_modes
        return self.radius * np.stack([np.cos(a), np.sin(a)], axis=1)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:  # (size, 2)
        k = rng.integers(self.n_modes, size=size)
        return self.means[k] + self.std * rng.standard_normal((size, 2))

    def utility_cdf(self, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """CDF of U = x . d under p (d a unit vector): the projected 1-D mixture."""
        k = self.n_modes
        return theory.normal_mixture_cdf(u, np.ones(k), self.means @ d, np.full(k, self.std))


def preference_data(
    ring: Ring, d: np.ndarray, *, rounds: int, n: int, m: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``rounds`` iterations of N rollouts from p, ranked by U = x . d.

    Returns (every sample (R N, 2), the top m of each iteration (R m, 2))."""
    x = ring.sample(np.random.default_rng(seed), rounds * n).reshape(rounds, n, 2)
    order = np.argsort(-(x @ d), axis=1)[:, :m]
    preferred = np.take_along_axis(x, order[..., None], axis=1)
    return x.reshape(-1, 2), preferred.reshape(-1, 2)


class ToyDenoiser(nn.Module):
    """MLP (x_t (B, 2), t (B,), c (B,) in {0 = uncond, 1 = cond}) -> (B, 2): velocity or epsilon."""

    def __init__(self, hidden: int = 128, embed: int = 16):
        super().__init__()
        self.register_buffer("freqs", torch.exp(torch.linspace(0.0, math.log(100.0), embed // 2)))
        self.cond = nn.Embedding(2, embed)
        self.net = nn.Sequential(
            nn.Linear(2 + 2 * embed, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, 2),
        )  # fmt: skip

    def forward(self, x: Tensor, t: Tensor, c: Tensor) -> Tensor:
        ang = t[:, None] * self.freqs
        return self.net(torch.cat([x, torch.sin(ang), torch.cos(ang), self.cond(c)], dim=1))


def _alpha_bar(t: Tensor) -> Tensor:
    """Cosine schedule (Nichol & Dhariwal 2021), t in [0, 1], floored at alpha_bar = 0.01.

    The floor keeps DDIM's first step stable: x0 = (x - sqrt(1 - ab) eps) / sqrt(ab) amplifies the
    network's eps error by 1 / sqrt(ab) (100x at the usual ~1e-4, which biased even the unguided
    samples here); at 0.01 the start x_T ~ N(0, I) is off by a 0.1 x signal, which is negligible."""
    return (torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2).clamp(min=1e-2)


def train_toy_cfg_model(
    base: np.ndarray,
    preferred: np.ndarray,
    *,
    objective: str = "flow",
    steps: int = 2000,
    batch_size: int = 256,
    lr: float = 2e-3,
    uncond_ratio: float = 0.4,
    seed: int = 0,
) -> ToyDenoiser:
    """One network, two branches: uncond on ``base`` (p), cond on ``preferred`` (D+), mixed uncond : cond
    = ``uncond_ratio`` : 1 per sample. ``objective``: "flow" (x_t = (1-t) z + t x, target x - z) or
    "ddim" (x_t = sqrt(ab) x + sqrt(1-ab) z, target z, cosine schedule)."""
    if objective not in ("flow", "ddim"):
        raise ValueError(f"`objective` must be 'flow' or 'ddim', got {objective!r}.")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = ToyDenoiser()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr / 20)
    data = (torch.as_tensor(base, dtype=torch.float32), torch.as_tensor(preferred, dtype=torch.float32))
    p_cond = 1.0 / (1.0 + uncond_ratio)
    for _ in range(steps):
        c = (torch.rand(batch_size, generator=gen) < p_cond).long()
        iu = torch.randint(len(data[0]), (batch_size,), generator=gen)
        ic = torch.randint(len(data[1]), (batch_size,), generator=gen)
        x = torch.where(c[:, None].bool(), data[1][ic], data[0][iu])
        z = torch.randn(x.shape, generator=gen)
        t = torch.rand(batch_size, generator=gen)
        if objective == "flow":
            xt, target = (1 - t[:, None]) * z + t[:, None] * x, x - z
        else:
            ab = _alpha_bar(t)[:, None]
            xt, target = ab.sqrt() * x + (1 - ab).sqrt() * z, z
        loss = torch.mean((model(xt, t, c) - target) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


@torch.no_grad()
def sample_cfg(
    model: ToyDenoiser,
    scale: float,
    *,
    objective: str = "flow",
    num_samples: int = 4000,
    num_steps: int = 20,
    seed: int = 0,
) -> np.ndarray:
    """Guided samples (num_samples, 2): both branches in one 2B forward per step, combined by PrefPI's
    CFG guider (pred_uncond + w (pred_cond - pred_uncond)).

    Euler steps for "flow", deterministic DDIM (eta = 0) for "ddim"."""
    guidance = make_guider(CFGConfig(scale=float(scale)))
    x = torch.randn(num_samples, 2, generator=torch.Generator().manual_seed(seed))
    c = torch.cat([torch.zeros(num_samples, dtype=torch.long), torch.ones(num_samples, dtype=torch.long)])
    ts = (
        torch.linspace(0.0, 1.0, num_steps + 1)
        if objective == "flow"
        else torch.linspace(1.0, 0.0, num_steps + 1)
    )
    for i in range(num_steps):
        t = ts[i].expand(2 * num_samples)
        pred = guidance.combine_batched(model(torch.cat([x, x]), t, c), i, num_steps)
        if objective == "flow":
            x = x + (ts[i + 1] - ts[i]) * pred
        else:
            ab_t = _alpha_bar(ts[i])
            ab_s = _alpha_bar(ts[i + 1]) if i + 1 < num_steps else torch.tensor(1.0)  # last: clean data
            x0 = (x - (1 - ab_t).sqrt() * pred) / ab_t.sqrt()
            x = ab_s.sqrt() * x0 + (1 - ab_s).sqrt() * pred
    return x.numpy()


@dataclass
class CFGResult:
    scales: list[float]
    cfg_mean: np.ndarray  # (W,) mean U of CFG samples
    cfg_stderr: np.ndarray  # (W,)
    tilt: theory.TiltedMoments  # E_w[U] under p g^w (the prediction)
    samples: dict[float, np.ndarray]  # w -> (S, 2)
    off_support: np.ndarray  # (W,) fraction of CFG samples > 3 std from every mode (p itself: 1.1 %)
    base_mean: float  # mean U of p (analytic 0 for a centred ring; from samples)
    preferred_mean: float  # mean U of D+ (the w = 1 target)
    train_s: float


def run_cfg_2d(
    scales: list[float],
    *,
    d: np.ndarray,
    n: int,
    m: int,
    rounds: int,
    steps: int,
    objective: str,
    num_samples: int,
    num_steps: int,
    seed: int,
) -> CFGResult:
    ring = Ring()
    base, preferred = preference_data(ring, d, rounds=rounds, n=n, m=m, seed=seed)
    t0 = time.perf_counter()
    model = train_toy_cfg_model(base, preferred, objective=objective, steps=steps, seed=seed)
    train_s = time.perf_counter() - t0
    samples = {
        w: sample_cfg(
            model, w, objective=objective, num_samples=num_samples, num_steps=num_steps, seed=seed + 1
        )
        for w in scales
    }
    util = {w: s @ d for w, s in samples.items()}
    off = [
        np.mean(np.min(np.linalg.norm(s[:, None] - ring.means[None], axis=-1), axis=1) > 3 * ring.std)
        for s in samples.values()
    ]
    x = ring.sample(np.random.default_rng(seed + 2), 200_000) @ d
    tilt = theory.tilted_moments(x, theory.log_selection_probability(ring.utility_cdf(x, d), n, m), scales)
    return CFGResult(
        scales=list(scales),
        cfg_mean=np.array([util[w].mean() for w in scales]),
        cfg_stderr=np.array([util[w].std() / math.sqrt(len(util[w])) for w in scales]),
        tilt=tilt,
        samples=samples,
        off_support=np.array(off),
        base_mean=float((base @ d).mean()),
        preferred_mean=float((preferred @ d).mean()),
        train_s=train_s,
    )


# ---- report -----------------------------------------------------------------------------------
def print_toy(r: ToyResult, n: int, m: int) -> None:
    print(
        f"A. 1-D toy: U ~ {TOY_WEIGHTS[0]} N({TOY_MEANS[0]}, {TOY_STDS[0]}^2)"
        f" + {TOY_WEIGHTS[1]} N({TOY_MEANS[1]}, {TOY_STDS[1]}^2)"
    )
    for p in r.g:
        est = r.mc[p]
        z = np.abs(est.probability - r.g[p]) / np.maximum(est.stderr, 1.0 / est.num_trials)
        mono = bool(np.all(np.diff(r.g_grid[p]) >= -1e-12))
        avg = float(np.trapezoid(r.g_grid[p] * toy_pdf(r.grid), r.grid))
        print(
            f"  N={p[0]:3d} m={p[1]:3d}: max |formula - simulation| = "
            f"{np.max(np.abs(est.probability - r.g[p])):.4f}"
            f" (max {z.max():.1f} s.e., {est.num_trials} trials)"
            f"  non-decreasing: {mono}  E[g(U)] = {avg:.4f} (m/N = {p[1] / p[0]:.4f})"
        )
    print(f"\n  N={n} m={m}:      u      F(u)   g formula   g simulated")
    for ui, Fi, gi, mi in zip(r.u, toy_cdf(r.u), r.g[(n, m)], r.mc[(n, m)].probability, strict=True):
        print(f"              {ui:6.2f}  {Fi:7.4f}  {gi:10.4f}  {mi:12.4f}")
    print("\n     w   E_w[U] (grid)  E_w[U] (samples)  dE/dw = Cov_w(U, log g)   ESS")
    tg, ts = r.tilt_grid, r.tilt_samples
    for i, w in enumerate(tg.scale):
        print(
            f"  {w:4.1f}  {tg.mean[i]:13.4f}  {ts.mean[i]:16.4f}  {tg.cov_u_log_g[i]:23.4f}"
            f"  {ts.effective_sample_size[i]:8.0f}"
        )
    print(f"  E_w[U] non-decreasing in w: {bool(np.all(np.diff(tg.mean) >= -1e-12))}")


def print_cfg(r: CFGResult, objective: str, n: int, m: int, d: np.ndarray) -> None:
    print(
        f"\nB. trained 2-D {objective} model, ring of 8 Gaussians, U = x . ({d[0]:.3f}, {d[1]:.3f}),"
        f" top {m} of {n}"
    )
    print(
        f"  trained in {r.train_s:.1f} s; data: mean U of p = {r.base_mean:.3f},"
        f" of D+ = {r.preferred_mean:.3f}"
    )
    print("     w   CFG mean U (± s.e.)   p g^w prediction   CFG samples > 3 std from every mode")
    for i, w in enumerate(r.scales):
        print(
            f"  {w:4.1f}   {r.cfg_mean[i]:8.3f} ± {r.cfg_stderr[i]:.3f}   {r.tilt.mean[i]:16.3f}"
            f"   {100 * r.off_support[i]:8.1f} %  (p: 1.1 %)"
        )
    print(f"  CFG mean U non-decreasing in w: {bool(np.all(np.diff(r.cfg_mean) >= 0))}")


def plot(toy: ToyResult, cfg: CFGResult, n: int, m: int, d: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 9))
    a = ax[0, 0]
    for p, gg in toy.g_grid.items():
        (line,) = a.plot(toy.grid, gg, label=f"formula N={p[0]} m={p[1]}")
        est = toy.mc[p]
        a.errorbar(toy.u, est.probability, yerr=2 * est.stderr, fmt="o", ms=4, color=line.get_color())
    a.plot(toy.grid, toy_pdf(toy.grid) / toy_pdf(toy.grid).max(), "k:", lw=1, label="p(u) (scaled)")
    a.set(
        xlim=(-3, 5),
        xlabel="utility u",
        ylabel="g(u) = Pr(selected | U = u)",
        title="A. selection probability: formula (lines) vs simulation (dots)",
    )
    a.legend(fontsize=8)
    a = ax[0, 1]
    a.plot(toy.tilt_grid.scale, toy.tilt_grid.mean, "o-", label="grid integration")
    a.plot(toy.tilt_samples.scale, toy.tilt_samples.mean, "x--", label="importance weights")
    a.set(
        xlabel="guidance scale w",
        ylabel="E_w[U] under p g^w",
        title=f"A. tilted expected utility (N={n}, m={m})",
    )
    a.legend()
    a = ax[1, 0]
    shown = [w for w in cfg.scales if w in (0.0, 1.0, max(cfg.scales))]
    for w in shown:
        s = cfg.samples[w][:1500]
        a.scatter(s[:, 0], s[:, 1], s=3, alpha=0.4, label=f"CFG w={w:g}")
    a.arrow(0, 0, 1.5 * d[0], 1.5 * d[1], width=0.03, color="k")
    a.set(
        aspect="equal",
        xlim=(-3.5, 3.5),
        ylim=(-3.5, 3.5),
        title="B. 2-D CFG samples (arrow: utility direction d)",
    )
    a.legend(markerscale=4, fontsize=8)
    a = ax[1, 1]
    a.errorbar(
        cfg.scales, cfg.cfg_mean, yerr=2 * cfg.cfg_stderr, fmt="o-", label="CFG samples (trained model)"
    )
    a.plot(cfg.tilt.scale, cfg.tilt.mean, "s--", label="p g^w prediction")
    a.set(xlabel="guidance scale w", ylabel="mean utility x . d", title="B. mean utility vs guidance scale")
    a.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=40, help="rollouts per iteration N (paper: 40)")
    ap.add_argument("--m", type=int, default=16, help="top m selected (paper: 40%% of N)")
    ap.add_argument("--scales", type=float, nargs="+", default=[0, 1, 2, 3, 5])
    ap.add_argument("--trials", type=int, default=20_000, help="Monte-Carlo trials per u (part A)")
    ap.add_argument(
        "--objective",
        choices=["flow", "ddim"],
        default="flow",
        help="part B: flow matching (velocity) or DDPM epsilon + DDIM",
    )
    ap.add_argument(
        "--direction", type=float, nargs=2, default=[1.0, 0.5], help="utility direction d (normalised)"
    )
    ap.add_argument(
        "--rounds", type=int, default=1000, help="part B: iterations of N samples for the training data"
    )
    ap.add_argument("--steps", type=int, default=2000, help="part B: training steps")
    ap.add_argument("--samples", type=int, default=4000, help="part B: CFG samples per w")
    ap.add_argument("--sample_steps", type=int, default=20, help="part B: denoising / Euler steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--out", type=Path, default=Path("outputs/theory_check"))
    args = ap.parse_args(argv)
    try:
        theory.selection_probability(0.5, args.n, args.m)  # validates n and m
    except ValueError as e:
        ap.error(str(e))
    torch.set_num_threads(args.threads)
    d = np.asarray(args.direction, dtype=np.float64)
    if not np.linalg.norm(d) > 0:
        raise SystemExit("--direction must be a non-zero vector")
    d = d / np.linalg.norm(d)

    t0 = time.perf_counter()
    toy = run_toy(args.n, args.m, args.scales, trials=args.trials, seed=args.seed)
    print_toy(toy, args.n, args.m)
    cfg = run_cfg_2d(
        args.scales, d=d, n=args.n, m=args.m, rounds=args.rounds, steps=args.steps, objective=args.objective,
        num_samples=args.samples, num_steps=args.sample_steps, seed=args.seed,
    )  # fmt: skip
    print_cfg(cfg, args.objective, args.n, args.m, d)
    path = args.out / "theory_check.png"
    plot(toy, cfg, args.n, args.m, d, path)
    print(f"\nwrote {path}  ({time.perf_counter() - t0:.1f} s total)")


if __name__ == "__main__":
    main()
