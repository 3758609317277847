"""How often a steering run's rollouts command an action on the edge of the sampler's box.

LeRobot's diffusion sampler clips its clean-sample estimate to [-1, 1] in MIN_MAX units, i.e. to
the per-dimension min / max of the base policy's training actions. This reads a finished (or
running) steering run's rollouts and prints, per iteration and action dimension, the share of
frames within ``--tol`` of either edge (in the box's units: ``tol = 0.01`` is 1% of the range from
the edge), over every rollout and over the ones whose carry is above the median of their iteration.

    .venv/bin/python experiments/action_box.py --run outputs/widowx_height/steer \
        --stats outputs/widowx_height/demos/meta/stats.json

``--stats``: the LeRobot ``meta/stats.json`` of the dataset the base policy was trained on (its
MIN_MAX action statistics). Dimensions whose range is below ``--min-range`` are skipped (a joint the
demonstrations never moved). ``--bounds`` reads an iteration's ``action_bounds`` from its
checkpoint instead, where ``--action_margin`` widened them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def box_share(actions: np.ndarray, low: np.ndarray, high: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per dimension, the share of frames of ``actions`` (frames, A) within ``tol`` of ``low`` / ``high``.

    ``tol`` is in units of the box's half-width (the sampler's normalised units): a frame is at the
    top edge when ``(a - mid) / half >= 1 - tol``. Returns (at_low, at_high), each (A,)."""
    if actions.ndim != 2 or actions.shape[1] != low.shape[0]:
        raise ValueError(f"`actions` must be (frames, {low.shape[0]}), got {actions.shape}.")
    mid, half = (high + low) / 2, np.maximum((high - low) / 2, 1e-12)
    z = (actions - mid) / half
    return (z <= -1 + tol).mean(axis=0), (z >= 1 - tol).mean(axis=0)


def iteration_actions(iter_dir: Path, metric: str) -> tuple[list[np.ndarray], list[float]]:
    """Each rollout's actions (T, A) and its ``metric`` in ``iter_dir/rollouts``."""
    acts, vals = [], []
    for js in sorted((iter_dir / "rollouts").glob("ep_*.json")):
        npz = js.with_suffix(".npz")
        if not npz.is_file():
            continue
        meta = json.loads(js.read_text())
        with np.load(npz) as d:
            acts.append(d["action"])
        vals.append(float(meta["metrics"].get(metric, float("nan"))))
    return acts, vals


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, type=Path, help="a steering run's output_dir (holds iter_KKK/)")
    p.add_argument("--stats", required=True, type=Path, help="the base's training dataset's meta/stats.json")
    p.add_argument("--metric", default="max_height_grasped")
    p.add_argument("--tol", type=float, default=0.01)
    p.add_argument("--min-range", type=float, default=1e-3)
    args = p.parse_args()
    stats = json.loads(args.stats.read_text())
    if "action" not in stats or not {"min", "max"} <= set(stats["action"]):
        raise ValueError(f"{args.stats}: expected LeRobot stats with action min / max, got keys {sorted(stats)}.")
    low, high = np.asarray(stats["action"]["min"], float), np.asarray(stats["action"]["max"], float)
    info = args.stats.parent / "info.json"
    names = (json.loads(info.read_text())["features"]["action"].get("names") if info.is_file() else None) \
        or [f"a{i}" for i in range(len(low))]
    keep = [i for i in range(len(low)) if high[i] - low[i] >= args.min_range]
    iters = sorted(args.run.glob("iter_[0-9][0-9][0-9]"))
    if not iters:
        raise ValueError(f"`--run` {args.run}: no iter_KKK/ folders.")
    print(f"share of frames within {args.tol:g} of the box's edge (low / high), per action dimension")
    print(f"{'iteration':<22}" + "".join(f"{names[i]:>16}" for i in keep))
    for d in iters:
        acts, vals = iteration_actions(d, args.metric)
        if not acts:
            continue
        med = float(np.nanmedian(vals))
        above = [a for a, v in zip(acts, vals) if v > med]
        for label, chosen in (("all", acts), (f"carry > {med * 100:.1f} cm", above)):
            if not chosen:
                continue
            lo, hi = box_share(np.concatenate(chosen), low, high, args.tol)
            print(f"{d.name + ' ' + label:<22}" + "".join(f"{100 * lo[i]:>7.1f} /{100 * hi[i]:>5.1f}%" for i in keep))


if __name__ == "__main__":
    main()
