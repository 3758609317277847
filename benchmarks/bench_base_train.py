"""The main job's base training (examples/configs/widowx_base.yaml): LeRobot's `lerobot-train` against
`lerobot-prefpi-train` (the same trainer, a camera-free dataset served from memory), by loader workers and torch
threads, side by side in one run.

    .venv/bin/python benchmarks/bench_base_train.py --demos outputs/widowx_height/demos
    .venv/bin/python benchmarks/bench_base_train.py --demos DIR --settings lerobot-train:2:1 lerobot-prefpi-train:0:2 \
        --steps 400 --repeats 2

Each setting is COMMAND:WORKERS:THREADS (``--num_workers``, ``OMP_NUM_THREADS``). Every run trains --steps steps
from the recipe file; the settings are interleaved over --repeats. Printed per setting: the wall time of the
whole command (start-up and the dataset's read included), the steps/s of the training loop (from lerobot-train's
``updt_s`` / ``data_s`` log: the mean over the logged intervals after the first), the 4000-step base's estimated
wall time, and each ratio to the first setting.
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
COMMANDS = ("lerobot-train", "lerobot-prefpi-train")
DEFAULT_SETTINGS = ["lerobot-train:2:1", "lerobot-train:0:1", "lerobot-prefpi-train:0:1", "lerobot-prefpi-train:0:2",
                    "lerobot-prefpi-train:1:1"]


def parse_setting(text: str) -> tuple[str, int, int]:
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in COMMANDS or not parts[1].isdigit() or not parts[2].isdigit() \
            or int(parts[2]) < 1:
        raise argparse.ArgumentTypeError(f"--settings: expected COMMAND:WORKERS:THREADS with COMMAND one of "
                                         f"{', '.join(COMMANDS)}, WORKERS >= 0 and THREADS >= 1; got {text!r}")
    return parts[0], int(parts[1]), int(parts[2])


def recipe_steps() -> int:
    match = re.search(r"^steps:\s*(\d+)", RECIPE.read_text(), re.M)
    return int(match.group(1)) if match else 4000


def one_run(demos: Path, setting: tuple[str, int, int], steps: int) -> dict[str, float]:
    """One training run: wall time, the mean logged update / data times per step [s], the dataset read [s]."""
    command, workers, threads = setting
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(ROOT / ".venv/bin" / command), f"--config_path={RECIPE}", f"--dataset.root={demos}",
               f"--output_dir={Path(tmp) / 'out'}", f"--steps={steps}", f"--save_freq={steps}",
               f"--log_freq={max(steps // 8, 1)}", f"--num_workers={workers}", "--save_checkpoint=false"]
        env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(threads)}
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"{command} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    log = proc.stdout + proc.stderr
    updt = [float(x) for x in re.findall(r"updt_s:([0-9.]+)", log)][1:]
    data = [float(x) for x in re.findall(r"data_s:([0-9.]+)", log)][1:]
    read = re.search(r"served from memory: .* read in ([0-9.]+) s", log)
    if not updt:
        sys.exit(f"{command} logged no updt_s: raise --steps")
    return {"wall": wall, "updt": statistics.mean(updt), "data": statistics.mean(data),
            "read": float(read.group(1)) if read else 0.0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", type=Path, default=ROOT / "outputs/widowx_height/demos")
    p.add_argument("--settings", type=parse_setting, nargs="+", default=[parse_setting(s) for s in DEFAULT_SETTINGS])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args()
    if not (args.demos / "meta" / "info.json").is_file():
        sys.exit(f"no demos dataset at --demos={args.demos} (bash examples/widowx_height.sh makes it)")
    runs: dict[tuple, list[dict[str, float]]] = {s: [] for s in args.settings}
    name = {s: f"{s[0]:<20} workers {s[1]} threads {s[2]}" for s in args.settings}
    for _ in range(args.repeats):
        for s in args.settings:
            runs[s].append(r := one_run(args.demos, s, args.steps))
            print(f"{name[s]}: {args.steps} steps, {r['wall']:.1f} s wall (dataset read {r['read']:.1f} s; update "
                  f"{r['updt'] * 1e3:.1f} ms, data {r['data'] * 1e3:.1f} ms per step)", flush=True)
    full = recipe_steps()
    med = {s: {k: statistics.median(r[k] for r in rs) for k in ("wall", "updt", "data", "read")}
           for s, rs in runs.items()}
    first = args.settings[0]
    per_step = {s: m["updt"] + m["data"] for s, m in med.items()}
    # the recipe's base: the loop's time per step over `full` steps, plus this run's time outside the loop
    estimate = {s: m["wall"] - args.steps * per_step[s] + full * per_step[s] for s, m in med.items()}
    print(f"\n== median over {args.repeats} run(s); ratios to {name[first].strip()} ==")
    for s, m in med.items():
        print(f"{name[s]}: {1 / per_step[s]:6.2f} steps/s (x{per_step[first] / per_step[s]:.2f}; update "
              f"{m['updt'] * 1e3:.1f} ms, data {m['data'] * 1e3:.1f} ms), the {full}-step base ~{estimate[s]:.0f} s "
              f"(x{estimate[first] / estimate[s]:.2f})")


if __name__ == "__main__":
    main()
