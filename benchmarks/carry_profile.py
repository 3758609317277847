"""The carry of a finished steering run's rollouts, per iteration: how high, how long, how smooth.

    .venv/bin/python benchmarks/carry_profile.py outputs/widowx_height/steer [more run dirs ...]

Reads each ``iter_KKK/rollouts/ep_*.json`` (the WidowX target's per-step ``cube_height`` and
``grasped``; no simulator, no policy) and ``iter_KKK/selection.json``, and prints, for the successful
rollouts of every iteration and for the ones preferred into D+_k, over the frames with the cube held:

- ``max``   the preference's metric (highest cube z while grasped) [cm], mean over rollouts
- ``mean``  the mean cube z over those frames [cm]: the whole carry, not its highest point
- ``held``  frames with the cube held (the carry's duration at the env's 10 Hz)
- ``jerk``  mean |second difference| of the cube z over those frames [mm]: how much the carry shakes
- ``join`` / ``inside``  mean |second difference| of the commanded arm joints (every action entry but the
  last, the gripper) over those frames [mrad], at the joins between action chunks and inside chunks (from
  ``ep_*.npz``'s actions; the chunk is the policy's ``n_action_steps``, read from ``iter_000/pretrained_model``
  or given with ``--chunk``): where the shake comes from. A chunk starts at frames 0, c, 2c, ...; frame t's
  second difference spans a join when t or t + 1 starts a chunk.

The inverted control reads off it: a preference the policy follows moves ``max`` and ``mean``
its way; a shift that comes with a growing ``jerk`` whatever the ranking is the guidance's
amplification, not the preference (docs/experiments.md, 2026-12-20).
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


def chunk_joins(actions: np.ndarray, held: np.ndarray, chunk: int) -> dict | None:
    """The commanded arm's mean |second difference| over the held frames, at chunk joins and inside chunks:
    ``actions`` (T, A) (the last entry, the gripper, left out), ``held`` (T,) bool. None when either set is
    empty."""
    a = np.asarray(actions, float)[:, :-1]
    n = min(len(a), len(held))
    d2 = np.abs(np.diff(a[:n], 2, axis=0)).mean(1)  # frame t = 1 .. n - 2
    t = np.arange(1, n - 1)
    at_join = (t % chunk == 0) | ((t + 1) % chunk == 0)
    kept = np.asarray(held[:n], bool)[1:n - 1]
    join, inside = d2[kept & at_join], d2[kept & ~at_join]
    if not len(join) or not len(inside):
        return None
    return {"join": float(join.mean()), "inside": float(inside.mean())}


def policy_chunk(run_dir: Path) -> int | None:
    """The ``n_action_steps`` of the run's first fine-tuned policy (its config.json), None if unknown."""
    path = run_dir / "iter_000" / "pretrained_model" / "config.json"
    if not path.is_file():
        return None
    config = json.loads(path.read_text())
    backbone = config.get("backbone") if isinstance(config.get("backbone"), dict) else {}
    return config.get("n_action_steps") or backbone.get("n_action_steps")


def run_profile(run_dir: Path, chunk: int | None = None) -> list[dict]:
    """Per iteration of ``run_dir``: ``{"iteration", "group" (successful | D+), "n", "max", "mean", "held",
    "jerk"}`` rows, the means over that group's rollouts (an iteration without selection.json — the final
    evaluation — has the successful row only), with ``"join"`` / ``"inside"`` too when every rollout of the
    group has its actions (``ep_*.npz``) and the chunk is known (``chunk``, else the run's policy's)."""
    chunk = chunk or policy_chunk(run_dir)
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
            npz = it / "rollouts" / f"ep_{ep['episode']:04d}.npz"
            if chunk and npz.is_file():
                traj = ep["trajectory"]
                joins = chunk_joins(np.load(npz)["action"], np.asarray(traj["grasped"], bool), chunk)
                stats = {**stats, **(joins or {})}
            groups["successful"].append(stats)
            if preferred is not None and ep["episode"] in preferred:
                groups["D+"].append(stats)
        for group, stats in groups.items():
            if stats:
                keys = ["max", "mean", "held", "jerk"] + (["join", "inside"] if all("join" in s for s in stats) else [])
                rows.append({"iteration": int(it.name.split("_")[1]), "group": group, "n": len(stats),
                             **{k: float(np.mean([s[k] for s in stats])) for k in keys}})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="steering run dirs (with iter_KKK/rollouts/)")
    p.add_argument("--json", type=Path, default=None, help="write {run dir: rows} here too")
    p.add_argument("--chunk", type=int, default=None,
                   help="actions executed per chunk (default: the run's policy's n_action_steps)")
    args = p.parse_args()
    out = {}
    for run in args.runs:
        if not any(run.glob("iter_*/rollouts/ep_*.json")):
            raise SystemExit(f"{run}: no iter_KKK/rollouts/ep_*.json (a steering run's output dir is expected)")
        if args.chunk is not None and args.chunk < 2:
            raise SystemExit(f"--chunk must be >= 2 actions per chunk, got {args.chunk}")
        rows = out[str(run)] = run_profile(run, args.chunk)
        print(f"\n{run}\n{'iter':>4} {'group':>10} {'n':>3} {'max cm':>7} {'mean cm':>8} {'held':>5} {'jerk mm':>8}"
              f" {'join mrad':>10} {'inside mrad':>12}")
        for r in rows:
            joins = (f" {1000 * r['join']:10.1f} {1000 * r['inside']:12.1f}" if "join" in r
                     else f" {'-':>10} {'-':>12}")
            print(f"{r['iteration']:>4} {r['group']:>10} {r['n']:>3} {100 * r['max']:7.1f} {100 * r['mean']:8.1f} "
                  f"{r['held']:5.0f} {1000 * r['jerk']:8.2f}" + joins)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
