"""Where the learned guidance weights m(s, d) put guidance in a steering run's iteration, by task phase.

For iteration K of a run (``iter_KKK/``): the weights that iteration fit (``weights.json``), or, for a run
made without ``--weights.learned``, a fit now with ``--weights.*`` defaults (or the options below) on the
same buffers and the policy that rolled the iteration out. Prints, per action dimension, the mean m over
the frames of each phase of the WidowX task (approach: before the cube is first grasped; carry: grasped;
after: released), separately for D+'s and the accepted episodes' frames, and the fit's report.

    .venv/bin/python benchmarks/guidance_weights_profile.py outputs/widowx_height/steer --iteration 0
    .venv/bin/python benchmarks/guidance_weights_profile.py RUN --iteration 2 --refit --regions 8 --t-floor 2.5

The phases come from the rollouts' recorded ``grasped`` flags (the sim's privileged state, used here for the
read-out only: the weights never see it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

PHASES = ("approach", "carry", "after")


def phases_of(rollout_dir: Path, episode: int) -> np.ndarray:
    """(L,) phase index per frame: 0 approach, 1 carry (grasped), 2 after the release."""
    meta = json.loads((rollout_dir / f"ep_{episode:04d}.json").read_text())
    grasped = np.asarray(meta["trajectory"]["grasped"][1:], dtype=bool)[: meta["length"]]
    out = np.zeros(meta["length"], dtype=int)
    if grasped.any():
        first, last = int(np.argmax(grasped)), int(len(grasped) - 1 - np.argmax(grasped[::-1]))
        out[first:last + 1] = 1
        out[last + 1:] = 2
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("--iteration", type=int, default=0)
    p.add_argument("--refit", action="store_true", help="fit again even when the iteration saved its weights")
    p.add_argument("--regions", type=int, default=None)
    p.add_argument("--null-draws", type=int, default=None)
    p.add_argument("--t-floor", type=float, default=None)
    p.add_argument("--uncond-window", type=int, default=None,
                   help="the accepted episodes: D_acc's newest N iterations (default: the run's --uncond_window)")
    args = p.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(1)
    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.io import read_json
    from lerobot_prefpi.steering.buffers import Buffers
    from lerobot_prefpi.steering.checkpoints import load_policy
    from lerobot_prefpi.steering.settings import WeightsSettings
    from lerobot_prefpi.steering.weights import EpisodeFeatures, fit_iteration_weights, frame_weights, load_weights

    k = args.iteration
    d = args.run / f"iter_{k:03d}"
    state = read_json(args.run / "state.json") or {}
    settings = state.get("settings", {})
    start = Path(state["start_policy"]) if k == 0 else args.run / f"iter_{k - 1:03d}" / "pretrained_model"
    if not start.is_absolute() and not start.exists():  # a run started elsewhere: its path from the run's folders
        start = next((q / start for q in args.run.resolve().parents if (q / start).exists()), start)
    policy, pre, _ = load_policy(start, device="cpu")
    buffers = Buffers.from_json(read_json(d / "buffers.json"))
    window = args.uncond_window if args.uncond_window is not None else settings.get("uncond_window")
    accepted, preferred = buffers.unconditional(window), list(buffers.preferred)
    dirs = {it: args.run / f"iter_{it:03d}" / "rollouts" for it in buffers.iterations()}
    features = EpisodeFeatures(policy, pre, dirs)
    saved = read_json(d / "weights.json")
    if saved and not saved.get("skipped") and not args.refit:
        module, report = load_weights(d, saved), saved["report"]
    else:
        kw = {name: v for name, v in (("regions", args.regions), ("null_draws", args.null_draws),
                                                  ("t_floor", args.t_floor))
              if v is not None}
        ws = WeightsSettings(learned=True, **kw)
        from lerobot_prefpi.steering.buffers import EpisodeRef

        ranked = [EpisodeRef(it, e) for it in sorted({r.iteration for r in buffers.accumulated})
                  for e in read_json(args.run / f"iter_{it:03d}" / "selection.json")["preferred"]]
        from lerobot_prefpi.steering.rollout import finished_episodes

        failed = [EpisodeRef(it, e) for it in sorted({r.iteration for r in buffers.accumulated})
                  for e in finished_episodes(args.run / f"iter_{it:03d}" / "rollouts")
                  if e not in set(read_json(args.run / f"iter_{it:03d}" / "selection.json")["successful"])]
        fitted = [j for j in range(k) if (read_json(args.run / f"iter_{j:03d}" / "weights.json") or {}).get("config")]
        first = fitted[0] if fitted else None  # the regions the run fit first, kept as the driver keeps them
        regions = None if first is None or args.regions else load_weights(
            args.run / f"iter_{first:03d}", read_json(args.run / f"iter_{first:03d}" / "weights.json"))
        module, report = fit_iteration_weights(features, accepted, preferred, buffers.accumulated, ws, seed=ws.seed + k,
                                               action_dim=int(policy.config.output_features["action"].shape[0]),
                                               ranked=ranked, failed=failed, regions_from=regions)
    print(f"t_low {report['t_low']}; per region: episodes [preferred, others], D+'s t and m per action dimension")
    for c, (sides, t, w) in enumerate(zip(report["episodes_per_region"], report["t"], report["weights"], strict=True)):
        print(f"  region {c:2d} {str(sides):>9} t " + " ".join(f"{v:5.1f}" for v in t) + "  m "
              + " ".join(f"{v:4.2f}" for v in w))
    for name, refs in (("D+", preferred), ("accepted", accepted)):
        m = frame_weights(module, features, refs)
        rows = {ph: [] for ph in range(len(PHASES))}
        for r in refs:
            ph = phases_of(args.run / f"iter_{r.iteration:03d}" / "rollouts", r.episode)
            for i in range(len(PHASES)):
                if (ph == i).any():
                    rows[i].append(m[r][torch.from_numpy(ph == i)])
        print(f"\n{name} ({len(refs)} episodes): mean m per action dimension")
        for i, ph in enumerate(PHASES):
            if rows[i]:
                v = torch.cat(rows[i]).mean(0)
                frames = sum(len(t) for t in rows[i])
                print(f"  {ph:9s} " + " ".join(f"{float(x):5.2f}" for x in v) + f"   ({frames} frames)")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
