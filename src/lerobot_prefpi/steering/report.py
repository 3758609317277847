"""Per-iteration metrics, the end-of-run summary table, and plots (PNG)."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_prefpi.io import atomic_write_json, read_json
from lerobot_prefpi.steering.targets.protocol import PathPlot

logger = logging.getLogger(__name__)


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"mean": math.nan, "std": math.nan, "max": math.nan, "min": math.nan}
    return {"mean": float(a.mean()), "std": float(a.std()), "max": float(a.max()), "min": float(a.min())}


def iteration_metrics(k, records, success, ranking, preferred, buffers, train) -> dict[str, Any]:
    """``metrics.json``: metric mean/std/max over rollouts, success rate, buffers, training loss."""
    names = sorted({m for r in records for m in r.metrics})
    return {
        "iteration": k,
        "rollouts": len(records),
        "success_rate": float(np.mean([success[r.episode] for r in records])) if records else math.nan,
        "metrics": {m: _stats([r.metrics[m] for r in records if m in r.metrics]) for m in names},
        "metrics_successful": {m: _stats([r.metrics[m] for r in records if m in r.metrics and success[r.episode]])
                               for m in names},
        "preferred": list(preferred),
        "buffers": {"accumulated": len(buffers.accumulated), "preferred": len(buffers.preferred)},
        "train": None if train is None else {"steps": train.steps, "final_loss": train.final_loss,
                                             "cond_fraction": train.cond_fraction},
        "ranking_source": None if ranking is None else ranking.source,
    }


def log_iteration(m: dict[str, Any]) -> None:
    """One line per iteration; the fine-tune's loss where it trained (the final evaluation trains nothing)."""
    trained = f", loss {m['train']['final_loss']:.4f}" if m.get("train") else " (no fine-tune)"  # a nan loss shows
    logger.info("iteration %d: success %.0f%%, D_acc %d, D+ %d%s", m["iteration"],
                100 * m["success_rate"], m["buffers"]["accumulated"], m["buffers"]["preferred"], trained)


def summary_table(history: list[dict[str, Any]], metric: str | None,
                  base_same_scenes: dict[str, Any] | None = None) -> str:
    """One row per iteration: success, the metric over all rollouts and over the successful ones
    (a failed rollout's metric is often not the behaviour: a cube never grasped has height 0).
    ``base_same_scenes``: pi_0 on the final evaluation's env seeds (``--eval_base``), a last row
    and the final policy's ratios to it."""
    metric = metric or "success"
    lines = [f"{'iter':>4} {'success':>8} {metric + ' mean':>24} {'std':>8} {'max':>8} {'mean (succ.)':>12} "
             f"{'D_acc':>6} {'D+':>4} {'loss':>8}"]

    def row(m: dict[str, Any], label: str) -> str:
        s = m["metrics"].get(metric, _stats([]))
        ok = m.get("metrics_successful", {}).get(metric, _stats([]))
        loss = m["train"]["final_loss"] if m.get("train") else math.nan
        return (f"{label:>4} {100 * m['success_rate']:>7.0f}% {s['mean']:>24.4f} {s['std']:>8.4f} "
                f"{s['max']:>8.4f} {ok['mean']:>12.4f} {m['buffers']['accumulated']:>6} "
                f"{m['buffers']['preferred']:>4} {loss:>8.4f}")

    for m in history:
        lines.append(row(m, f"{m['iteration']}*" if m.get("evaluation") else str(m["iteration"])))
    if base_same_scenes is not None:
        lines.append(row(base_same_scenes, "0+"))
    if any(m.get("evaluation") for m in history):
        lines.append("   * the final policy, evaluated (no ranking, no training)")
    if base_same_scenes is not None:
        lines.append("   + the starting policy pi_0 on the final evaluation's env seeds (--eval_base)")
        final = next((m for m in reversed(history) if m.get("evaluation")), None)
        if final is not None and metric in final["metrics"]:
            ratios = [f"{name} {_ratio(final, base_same_scenes, key, metric)}"
                      for name, key in (("successful", "metrics_successful"), ("all", "metrics"))]
            lines.append(f"     final vs base on the same scenes, {metric}: " + ", ".join(ratios))
    return "\n".join(lines)


def _ratio(final: dict[str, Any], base: dict[str, Any], key: str, metric: str) -> str:
    """``final / base`` of the metric's mean; for a metric that takes signs (below 0 by more than 1% of its largest
    magnitude), or a base whose mean lies within one standard deviation of 0 (where a ratio says nothing), the shift
    ``final - base`` in the metric's unit."""
    fs = final.get(key, {}).get(metric, _stats([]))
    bs = base.get(key, {}).get(metric, _stats([]))
    a, b = fs["mean"], bs["mean"]
    if not (np.isfinite(a) and np.isfinite(b)):
        return "n/a"
    # signed: values below 0 beyond rounding (a failure's cube a fraction of a millimetre under its start is not)
    lowest = min(fs.get("min", 0.0), bs.get("min", 0.0))
    scale = max(abs(v) for v in (fs.get("min", 0.0), fs.get("max", 0.0), bs.get("min", 0.0), bs.get("max", 0.0)))
    signed = "signed" in metric or lowest < -0.01 * scale
    if signed or b == 0 or abs(b) <= bs.get("std", 0.0):
        return f"shift {a - b:+.4f}"
    return f"{a / b:.2f}x"


def summarize(out: Path, history: list[dict[str, Any]], metric: str | None = None,
              path_plot: PathPlot | None = None, metric_label: str | None = None,
              base_same_scenes: dict[str, Any] | None = None) -> None:
    """Print the table; write ``summary.json``, ``learning_curve.png`` and (when the target says how
    to draw its rollouts) ``trajectories.png``. ``metric_label``: the metric's name with its unit
    on the plots (default: the metric's name). ``base_same_scenes``: pi_0 on the final evaluation's
    env seeds (``--eval_base``), kept in ``summary.json`` as ``base_on_final_scenes``."""
    out = Path(out)
    table = summary_table(history, metric, base_same_scenes)
    print("\n" + table + "\n", flush=True)
    summary = {"metric": metric, "history": history}
    if base_same_scenes is not None:
        summary["base_on_final_scenes"] = base_same_scenes
    atomic_write_json(out / "summary.json", summary)
    plot_learning_curve(history, metric or "success", out / "learning_curve.png", label=metric_label)
    if path_plot is not None:
        plot_trajectories(out, len(history), out / "trajectories.png", path_plot)
    logger.info("summary written to %s", out)


def plot_metric_and_success(x, xlabel: str, metric: str, mean, std, mean_successful, success_pct,
                            path: Path, title: str, *, xticklabels: list[str] | None = None,
                            reference: tuple[float, str] | None = None, suptitle: str | None = None) -> None:
    """Two panels: the metric over all rollouts (mean ± std, a failure counts as it scored) and over
    the successful ones, and the success rate, against ``x`` (iterations, or guidance scales for a
    sweep). ``metric``: the axis label (name and unit); ``reference``: (value, label) drawn as a
    dashed line (e.g. the base policy's mean)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.9))
    a, b = fig.subplots(1, 2)
    a.errorbar(x, mean, yerr=std, marker="o", capsize=3, label="all rollouts (mean ± std)")
    a.plot(x, mean_successful, marker="s", ls="--", label="successful rollouts (mean)")
    if reference is not None and np.isfinite(reference[0]):
        a.axhline(reference[0], color="grey", ls=":", lw=1, label=reference[1])
    a.legend(fontsize=8)
    a.set(xlabel=xlabel, ylabel=metric, title=title)
    b.plot(x, success_pct, marker="o", color="tab:green")
    b.set(xlabel=xlabel, ylabel="success rate [%]", ylim=(0, 105), title=f"success rate, {title}")
    for ax in (a, b):
        ax.set_xticks(list(x), labels=xticklabels)
        ax.grid(alpha=0.3)
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _iteration_label(m: dict[str, Any]) -> str:
    k = m["iteration"]
    if m.get("evaluation"):
        return f"{k}\nfinal pi_{k}"
    return f"{k}\nbase pi_0" if k == 0 else str(k)


def plot_learning_curve(history, metric: str, path: Path, label: str | None = None) -> None:
    """The metric and the success rate of each iteration's rollouts (iteration k rolls out pi_k; 0 is
    the starting policy, a last "final" one the evaluation of the last fine-tune)."""
    def stat(m, key, field):
        return m.get(key, {}).get(metric, _stats([]))[field]

    n = sum(1 for m in history if not m.get("evaluation"))
    base = stat(history[0], "metrics_successful", "mean") if history else float("nan")
    plot_metric_and_success([m["iteration"] for m in history], "iteration k (rollouts of pi_k)", label or metric,
                            [stat(m, "metrics", "mean") for m in history], [stat(m, "metrics", "std") for m in history],
                            [stat(m, "metrics_successful", "mean") for m in history],
                            [100 * m["success_rate"] for m in history], path, "per iteration",
                            xticklabels=[_iteration_label(m) for m in history],
                            reference=(base, "base policy, successful rollouts"),
                            suptitle=f"PrefPI: {n} iteration{'s' * (n != 1)} of "
                                     f"{history[0].get('rollouts', '?') if history else '?'} ranked rollouts")


def plot_trajectories(out: Path, n_iterations: int, path: Path, plot: PathPlot) -> None:
    """The target's paths (side view: distance travelled vs height) of the first and last iteration."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    shown = sorted({0, n_iterations - 1})
    fig = Figure(figsize=(5.2 * len(shown), 4))
    axes = fig.subplots(1, len(shown), squeeze=False, sharey=True)
    for ax, k in zip(axes[0], shown, strict=True):
        rdir = out / f"iter_{k:03d}" / "rollouts"
        n_ok = n_all = 0
        for p in sorted(rdir.glob("ep_*.json")):
            meta = read_json(p)
            pos = np.asarray(meta["trajectory"].get(plot.key, []), dtype=float)
            if pos.ndim != 2 or len(pos) < 2:
                continue
            n_all += 1
            n_ok += bool(meta["success"])
            dist = np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1)
            ax.plot(dist, pos[:, 2], color="tab:blue" if meta["success"] else "tab:red", alpha=0.5, lw=1)
        final = read_json(out / f"iter_{k:03d}" / "metrics.json", {}).get("evaluation")
        label = f"final policy pi_{k} (evaluation)" if final else ("base policy pi_0" if k == 0 else f"pi_{k}")
        ax.set(title=f"{label}: {n_ok}/{n_all} successful", xlabel="horizontal distance from start [m]")
        ax.legend(handles=[Line2D([], [], color="tab:blue", label="successful"),
                           Line2D([], [], color="tab:red", label="failed")], fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    axes[0][0].set(ylabel=plot.ylabel)
    fig.suptitle(f"{plot.title}, side view", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
