"""The main job's base training (`lerobot-train`, examples/configs/widowx_base.yaml): time per step by loader workers.

    .venv/bin/python benchmarks/bench_base_train.py --demos outputs/widowx_height/demos            # 0, 1, 2 workers
    .venv/bin/python benchmarks/bench_base_train.py --demos DIR --workers 0 2 --steps 400 --repeats 2

Runs LeRobot's own `lerobot-train` with the recipe file for --steps steps at each --workers value (interleaved over
--repeats), reads the per-step time from its `updt_s` / `data_s` log (the mean over the logged intervals after the
first), and prints each setting's steps/s and its ratio to the recipe's own `num_workers`, side by side in one run.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "examples/configs/widowx_base.yaml"


def recipe_workers() -> int:
    match = re.search(r"^num_workers:\s*(\d+)", RECIPE.read_text(), re.M)
    return int(match.group(1)) if match else 4


def one_run(demos: Path, workers: int, steps: int) -> dict[str, float]:
    """One `lerobot-train` run: wall time and the mean logged update / data times per step [s]."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(ROOT / ".venv/bin/lerobot-train"), f"--config_path={RECIPE}", f"--dataset.root={demos}",
               f"--output_dir={Path(tmp) / 'out'}", f"--steps={steps}", f"--save_freq={steps}",
               f"--log_freq={max(steps // 8, 1)}", f"--num_workers={workers}", "--save_checkpoint=false"]
        env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"lerobot-train failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    log = proc.stdout + proc.stderr
    updt = [float(x) for x in re.findall(r"updt_s:([0-9.]+)", log)][1:]
    data = [float(x) for x in re.findall(r"data_s:([0-9.]+)", log)][1:]
    if not updt:
        sys.exit("lerobot-train logged no updt_s: lower --steps' log interval or raise --steps")
    return {"wall": wall, "updt": statistics.mean(updt), "data": statistics.mean(data)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", type=Path, default=ROOT / "outputs/widowx_height/demos")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args()
    if not (args.demos / "meta" / "info.json").is_file():
        sys.exit(f"no demos dataset at --demos={args.demos} (bash examples/widowx_height.sh makes it)")
    runs: dict[int, list[dict[str, float]]] = {w: [] for w in args.workers}
    for _ in range(args.repeats):
        for w in args.workers:
            runs[w].append(one_run(args.demos, w, args.steps))
            r = runs[w][-1]
            print(f"workers {w}: {args.steps} steps in {r['wall']:.1f} s (update {r['updt'] * 1e3:.1f} ms, "
                  f"data {r['data'] * 1e3:.1f} ms per step)", flush=True)
    ref = recipe_workers()
    per_step = {w: statistics.median(r["updt"] + r["data"] for r in rs) for w, rs in runs.items()}
    print(f"\n== steps/s (median over {args.repeats} run(s); the recipe has num_workers {ref}) ==")
    for w, t in per_step.items():
        ratio = f"  x{per_step[ref] / t:.2f} vs {ref} workers" if ref in per_step else ""
        print(f"workers {w}: {1 / t:6.2f} steps/s  (update {statistics.median(r['updt'] for r in runs[w]) * 1e3:.1f} ms"
              f", data {statistics.median(r['data'] for r in runs[w]) * 1e3:.1f} ms){ratio}")


if __name__ == "__main__":
    main()
