"""How many `lerobot-train` steps the main job's base policy needs: success vs steps and batch.

For each configuration (steps x batch size x UNet widths) this trains the README main job's base
diffusion policy with LeRobot's own `lerobot-train` on the main job's demos (same arguments as
`examples/widowx_height.sh`, timed), then rolls it out on fixed env seeds and records success and
carry height. Each finished configuration is appended to `results.json` at once; a rerun skips what
is there (train and evaluation separately), so a killed run resumes.

    bash examples/widowx_height.sh            # (or just its demos stage) makes outputs/widowx_height/demos
    .venv/bin/python benchmarks/base_learning_curve.py --configs 1500x64 2000x32 4000x64
    .venv/bin/python benchmarks/base_learning_curve.py --configs 2000x32x32,64,128 --rollouts 30

A configuration is STEPSxBATCH[xDOWN_DIMS]; DOWN_DIMS defaults to the job's 64,128,256.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def train_args(demos: Path, out: Path, steps: int, batch: int, dims: str, num_workers: int) -> list[str]:
    """`lerobot-train` arguments of the main job's base stage (examples/widowx_height.sh)."""
    return [
        "--policy.type=diffusion", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--dataset.repo_id=local/widowx_height_demos", f"--dataset.root={demos}",
        "--policy.horizon=16", "--policy.n_action_steps=4", "--policy.n_obs_steps=2", f"--policy.down_dims=[{dims}]",
        "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10",
        ('--policy.normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", '
         '"ACTION": "MIN_MAX", "ENV": "MIN_MAX"}'),
        "--policy.optimizer_lr=1e-3", f"--policy.scheduler_warmup_steps={min(200, steps // 10)}",
        f"--batch_size={batch}", f"--steps={steps}", f"--save_freq={steps}", f"--log_freq={max(50, steps // 10)}",
        f"--num_workers={num_workers}", f"--output_dir={out}",
    ]


def evaluate(checkpoint: Path, rollouts: int, n_envs: int, seed: int, scene: float) -> dict:
    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.steering.checkpoints import load_policy
    from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
    from lerobot_prefpi.steering.targets import closing_all, make_target

    policy, pre, post = load_policy(checkpoint, device="cpu", guidance=CFGConfig(scale=1.0))  # one branch = plain
    cfg = WidowXEnvConfig(obs_type="state", scene_randomization=scene, mirror_scene=False)
    with closing_all([make_target(cfg) for _ in range(n_envs)]) as targets, tempfile.TemporaryDirectory() as tmp:
        runner = PolicyRunner(policy, pre, post, targets[0].task)
        recs = rollout_episodes(targets, runner, rollouts, Path(tmp), seed=seed, max_steps=cfg.episode_length,
                                reset_act=runner.reset, progress=False)
    succ = np.array([bool(r.success) for r in recs])
    h = np.array([r.metrics["max_height_grasped"] for r in recs])
    return {"success_rate": float(succ.mean()), "height_mean": float(h.mean()),
            "height_mean_successful": float(h[succ].mean()) if succ.any() else float("nan"),
            "episode_length_mean": float(np.mean([r.length for r in recs]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["1000x64", "2000x64", "4000x64"])
    p.add_argument("--demos", type=Path, default=ROOT / "outputs/widowx_height/demos")
    p.add_argument("--rollouts", type=int, default=30)
    p.add_argument("--n-envs", type=int, default=6)
    p.add_argument("--seed", type=int, default=5000, help="env seeds seed..seed+rollouts-1, the same for every config")
    p.add_argument("--scene", type=float, default=0.2)
    p.add_argument("--num-workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1,
                   help="OMP_NUM_THREADS for lerobot-train (its main process; the loader workers take the other cores)")
    p.add_argument("--out", type=Path, default=ROOT / "outputs/base_learning_curve")
    args = p.parse_args()
    if not (args.demos / "meta/info.json").is_file():
        sys.exit(f"no demos at {args.demos}: run `bash examples/widowx_height.sh` (its first stage) first")
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1",
           "WANDB_MODE": "disabled", "OMP_NUM_THREADS": str(args.threads)}
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for spec in args.configs:
        steps, batch, *rest = spec.split("x")
        dims = rest[0] if rest else "64,128,256"
        tag = f"s{steps}_b{batch}_d{dims.replace(',', '-')}"
        run = args.out / tag
        ckpt = run / "checkpoints/last/pretrained_model"
        row = results.get(tag, {"steps": int(steps), "batch_size": int(batch), "down_dims": dims,
                                "num_workers": args.num_workers, "threads": args.threads})
        if not (ckpt / "model.safetensors").is_file():
            subprocess.run(["rm", "-rf", str(run)], check=True)
            cmd = [str(Path(sys.executable).parent / "lerobot-train"),
                   *train_args(args.demos, run, int(steps), int(batch), dims, args.num_workers)]
            t0 = time.perf_counter()
            args.out.mkdir(parents=True, exist_ok=True)
            with open(args.out / f"{tag}.log", "w") as log:
                subprocess.run(cmd, check=True, env=env, stdout=log, stderr=subprocess.STDOUT)
            row["train_s"] = round(time.perf_counter() - t0, 1)
            row.pop("eval", None)
        if "eval" not in row:
            t0 = time.perf_counter()
            row["eval"] = evaluate(ckpt, args.rollouts, args.n_envs, args.seed, args.scene)
            row["eval_s"] = round(time.perf_counter() - t0, 1)
        results[tag] = row
        results_path.write_text(json.dumps(results, indent=2))
        e = row["eval"]
        print(f"{tag:28s} train {row.get('train_s', float('nan')):7.1f} s  success {100 * e['success_rate']:5.1f}%  "
              f"carry {100 * e['height_mean']:.1f} cm (successful {100 * e['height_mean_successful']:.1f} cm)",
              flush=True)


if __name__ == "__main__":
    main()
