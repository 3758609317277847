"""Wall time of one PrefPI iteration on this machine, split by phase.

Runs the real driver (`lerobot-prefpi-steer`) for one iteration of the default state-based WidowX
configuration — N rollouts, the scripted height ranking, selection, the iteration dataset, the
fine-tune — and prints the per-phase times the driver records in `metrics.json`.

    # after the README's main job (uses its base policy):
    .venv/bin/python benchmarks/bench_steer_iteration.py
    # any policy, paper settings (50 rollouts, 3000 steps at batch 12):
    .venv/bin/python benchmarks/bench_steer_iteration.py --policy \
outputs/widowx_height/base/checkpoints/last/pretrained_model \
        --rollouts 50 --steps 3000 --batch-size 12

Goal: <= 6 minutes for 50 rollouts plus the fine-tune on a 2-core CPU (measured: docs/results.md, "Components").
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=str(ROOT / "outputs/widowx_height/base/checkpoints/last/pretrained_model"))
    p.add_argument("--rollouts", type=int, default=50)
    p.add_argument("--n-envs", type=int, default=10)
    p.add_argument("--scene", type=float, default=0.2, help="--env.scene_randomization (the main job's demos: 0.2)")
    p.add_argument("--mirror", action="store_true", help="--env.mirror_scene=true (the main job's demos: false)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=12)
    p.add_argument("--out", default=str(ROOT / "outputs/bench_steer_iteration"))
    p.add_argument("--mark-all-successful", action="store_true",
                   help="timing only: rank through a file source that marks every rollout successful, so the "
                        "fine-tune runs at full size even when the policy never succeeds")
    args = p.parse_args()
    if not Path(args.policy, "model.safetensors").is_file():
        sys.exit(f"no checkpoint at {args.policy}: run the README's main job first, or pass --policy")
    shutil.rmtree(args.out, ignore_errors=True)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
    menagerie = ROOT.parent / "shared" / "menagerie"
    if "MENAGERIE_ROOT" not in env and (menagerie / "trossen_wx250s").is_dir():
        env["MENAGERIE_ROOT"] = str(menagerie)
    cmd = [str(Path(sys.executable).parent / "lerobot-prefpi-steer"), f"--policy.path={args.policy}",
           "--env.type=prefpi_widowx", "--env.obs_type=state", f"--env.scene_randomization={args.scene}",
           f"--env.mirror_scene={str(args.mirror).lower()}", "--iterations=1",
           f"--rollouts={args.rollouts}", f"--n_envs={args.n_envs}", f"--train.steps={args.steps}",
           f"--train.batch_size={args.batch_size}", f"--output_dir={args.out}", "--progress=false"]
    if args.mark_all_successful:
        ranking = Path(args.out + "_ranking.json")
        ranking.write_text(json.dumps({"order": list(range(args.rollouts)),
                                       "success_overrides": {str(i): True for i in range(args.rollouts)}}))
        cmd += ["--preference.type=file", f"--preference.path={ranking}"]
    else:
        cmd += ["--preference.type=height"]
    print(" ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    total = time.perf_counter() - t0
    m = json.loads(Path(args.out, "iter_000", "metrics.json").read_text())
    print(f"\n== one iteration: {args.rollouts} rollouts ({args.n_envs} envs in lockstep), "
          f"{args.steps} fine-tune steps at batch {args.batch_size}, {os.cpu_count()} CPUs ==")
    for phase, s in m["timing_s"].items():
        print(f"{phase:>8}: {s:8.1f} s")
    inner = sum(m["timing_s"].values())
    print(f"{'sum':>8}: {inner:8.1f} s  ({inner / 60:.2f} min; goal <= 6 min)")
    print(f"{'process':>8}: {total:8.1f} s  (incl. start-up, imports, env creation)")
    print(f"success {100 * m['success_rate']:.0f}% (detector; --mark-all-successful overrides it for selection), "
          f"D_acc {m['buffers']['accumulated']}, D+ {m['buffers']['preferred']}")


if __name__ == "__main__":
    main()
