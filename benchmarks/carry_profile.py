"""The carry of a finished steering run's rollouts, per iteration: how high, how long, how smooth.

    .venv/bin/python benchmarks/carry_profile.py outputs/widowx_height/steer [more run dirs ...]

Reads each ``iter_KKK/rollouts/ep_*.json`` (the WidowX target's per-step ``cube_height`` and
``grasped``; no simulator, no policy) and ``iter_KKK/selection.json``, and prints, for the successful
rollouts of every iteration and for the ones preferred into D+_k, over the frames with the cube held:

- ``max``   the preference's metric (highest cube z while grasped) [cm], mean over rollouts
- ``mean``  the mean cube z over those frames [cm]: the whole carry, not its highest point
- ``held``  frames with the cube held (the carry's duration at the env's 10 Hz)
- ``jerk``  mean |second difference| of the cube z over those frames [mm]: how much the carry shakes

The inverted control reads off it: a preference the policy follows moves ``max`` and ``mean``
its way; a shift that comes with a growing ``jerk`` whatever the ranking is the guidance's
amplification, not the preference (docs/benchmarks.md, issue 13, tenth session).
``--json PATH`` writes the same numbers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def carry_stats(episode: dict) -> dict | None:
    """One rollout's carry (its json: ``trajectory.cube_height`` [m], ``trajectory.grasped``), or None when
    the cube was held for fewer than 3 frames. Returns max / mean [m], held [frames], jerk [m]."""
    traj = episode["trajectory"]
    z, held = np.asarray(traj["cube_height"], float), np.asarray(traj["grasped"], bool)
    n = min(len(z), len(held))
    zg = z[:n][held[:n]]
    if len(zg) < 3:
        return None
    return {"max": float(zg.max()), "mean": float(zg.mean()), "held": int(len(zg)),
            "jerk": float(np.abs(np.diff(zg, 2)).mean())}


def run_profile(run_dir: Path) -> list[dict]:
    """Per iteration of ``run_dir``: ``{"iteration", "group" (successful | D+), "n", "max", "mean", "held",
    "jerk"}`` rows, the means over that group's rollouts (an iteration without selection.json — the final
    evaluation — has the successful row only)."""
    rows = []
    for it in sorted(run_dir.glob("iter_*")):
        episodes = [json.loads(p.read_text()) for p in sorted((it / "rollouts").glob("ep_*.json"))]
        selection = it / "selection.json"
        preferred = set(json.loads(selection.read_text())["preferred"]) if selection.is_file() else None
        groups: dict[str, list[dict]] = {"successful": [], "D+": []}
        for ep in episodes:
            stats = carry_stats(ep) if ep.get("success") else None
            if stats is None:
                continue
            groups["successful"].append(stats)
            if preferred is not None and ep["episode"] in preferred:
                groups["D+"].append(stats)
        for group, stats in groups.items():
            if stats:
                rows.append({"iteration": int(it.name.split("_")[1]), "group": group, "n": len(stats),
                             **{k: float(np.mean([s[k] for s in stats])) for k in ("max", "mean", "held", "jerk")}})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="steering run dirs (with iter_KKK/rollouts/)")
    p.add_argument("--json", type=Path, default=None, help="write {run dir: rows} here too")
    args = p.parse_args()
    out = {}
    for run in args.runs:
        if not any(run.glob("iter_*/rollouts/ep_*.json")):
            raise SystemExit(f"{run}: no iter_KKK/rollouts/ep_*.json (a steering run's output dir is expected)")
        rows = out[str(run)] = run_profile(run)
        print(f"\n{run}\n{'iter':>4} {'group':>10} {'n':>3} {'max cm':>7} {'mean cm':>8} {'held':>5} {'jerk mm':>8}")
        for r in rows:
            print(f"{r['iteration']:>4} {r['group']:>10} {r['n']:>3} {100 * r['max']:7.1f} {100 * r['mean']:8.1f} "
                  f"{r['held']:5.0f} {1000 * r['jerk']:8.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
