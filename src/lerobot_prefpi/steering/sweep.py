"""Evaluate one checkpoint at several guidance scales, without retraining (the paper's knob).

For each w, N rollouts with the same seeds (so the scales see the same scenes), then a table and
``sweep.png`` of the preference metric and success rate against w.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_prefpi.io import atomic_write_json
from lerobot_prefpi.steering import report
from lerobot_prefpi.steering.checkpoints import load_policy
from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
from lerobot_prefpi.steering.targets import max_episode_steps

logger = logging.getLogger(__name__)


@dataclass
class SweepResult:
    scale: float
    success_rate: float
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)


def guidance_sweep(checkpoint: Path, targets: list, scales: list[float], rollouts: int, out: Path, *,
                   metric: str, seed: int = 5000, max_steps: int | None = None, device: str | None = None,
                   progress: bool = True) -> list[SweepResult]:
    """Roll out ``checkpoint`` at each guidance scale; writes ``sweep.json`` and ``sweep.png``."""
    if not scales or any(s < 0 for s in scales):
        raise ValueError(f"`scales` must be a non-empty list of numbers >= 0, got {scales}.")
    out = Path(out)
    policy, pre, post = load_policy(checkpoint, device=device)
    runner = PolicyRunner(policy, pre, post, targets[0].task)
    results = []
    for w in scales:
        policy.config.guidance.scale = float(w)
        recs = rollout_episodes(targets, runner, rollouts, out / f"w_{w:g}", seed=seed,
                                max_steps=max_steps or max_episode_steps(targets[0]), reset_act=runner.reset,
                                progress=progress, desc=f"w={w:g}")
        succ = [bool(r.success) for r in recs]
        names = sorted({m for r in recs for m in r.metrics})
        stats = {}
        for m in names:
            v = np.array([r.metrics[m] for r in recs])
            vs = np.array([r.metrics[m] for r, s in zip(recs, succ, strict=True) if s])
            stats[m] = {"mean": float(v.mean()), "std": float(v.std()),
                        "mean_successful": float(vs.mean()) if vs.size else float("nan")}
        results.append(SweepResult(scale=float(w), success_rate=float(np.mean(succ)), metrics=stats))
    atomic_write_json(out / "sweep.json", {"checkpoint": str(checkpoint), "metric": metric,
                                           "results": [r.__dict__ for r in results]})
    print(sweep_table(results, metric))
    stat = [r.metrics.get(metric, {}) for r in results]
    label = getattr(targets[0], "metric_labels", {}).get(metric, metric)
    report.plot_metric_and_success([r.scale for r in results], "guidance scale w", label,
                                   [m.get("mean", np.nan) for m in stat], [m.get("std", np.nan) for m in stat],
                                   [m.get("mean_successful", np.nan) for m in stat],
                                   [100 * r.success_rate for r in results], out / "sweep.png", "vs guidance scale w",
                                   suptitle=f"{rollouts} rollouts per w, the same env seeds in each")
    return results


def sweep_table(results: list[SweepResult], metric: str) -> str:
    lines = [f"{'w':>5} {'success':>8} {metric + ' mean':>26} {'std':>8} {'mean (successful)':>18}"]
    for r in results:
        s = r.metrics.get(metric, {"mean": np.nan, "std": np.nan, "mean_successful": np.nan})
        lines.append(f"{r.scale:>5g} {100 * r.success_rate:>7.0f}% {s['mean']:>26.4f} {s['std']:>8.4f} "
                     f"{s['mean_successful']:>18.4f}")
    return "\n".join(lines)
