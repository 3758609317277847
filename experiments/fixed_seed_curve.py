"""Every policy of a finished steering run, pi_0 ... pi_K, rolled out on the same env seeds.

The driver's summary gives each iteration's rollouts on that iteration's own env seeds (episode i
of iteration k: ``seed + 100000 k + i``) and the final evaluation on the seeds of iteration K, so
two rows of it differ by their scenes as well as by their policies. This rolls out the starting
policy and every iteration's checkpoint on one seed set (default: the final evaluation's), each
with the guidance it was deployed with (pi_0: its one branch), and prints success and the metric
over successful and over all rollouts, with the ratio to pi_0 on those same scenes.

    .venv/bin/python experiments/fixed_seed_curve.py --run outputs/widowx_height/steer

Rollouts are kept under ``--out`` (default ``<run>/fixed_seed_curve``) and reused by a rerun
(resumable); ``curve.json`` holds the table. Rollout noise is seeded per block of ``--n-envs``
episodes, as in the driver, so with the driver's ``--n_envs`` the final policy's row repeats its
evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from guidance_variants import rollout_stats, widowx_process_env  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def run_settings(run: Path) -> dict:
    """The run's ``state.json``: its start policy and the settings recorded for resume."""
    state = json.loads((run / "state.json").read_text())
    return {"start_policy": state["start_policy"], **state.get("settings", {})}


def checkpoints(run: Path, start_policy: str) -> list[tuple[str, Path]]:
    """(name, checkpoint dir) for pi_0 ... pi_K: the start policy, then iteration k's ``pretrained_model``."""
    out = [("pi_0", Path(start_policy))]
    for d in sorted(run.glob("iter_[0-9][0-9][0-9]")):
        ckpt = d / "pretrained_model"
        if (ckpt / "model.safetensors").is_file():
            out.append((f"pi_{int(d.name[5:]) + 1}", ckpt))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a steering run's output_dir (state.json, iter_KKK/)")
    p.add_argument("--seed", type=int, default=None,
                   help="first env seed (default: the run's final evaluation's, seed + 100000 K)")
    p.add_argument("--rollouts", type=int, default=None, help="default: the run's rollouts per iteration")
    p.add_argument("--n-envs", type=int, default=6)
    p.add_argument("--scene", type=float, default=0.2)
    p.add_argument("--metric", default="max_height_grasped")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    widowx_process_env()
    if not (args.run / "state.json").is_file():
        sys.exit(f"`--run` {args.run}: no state.json (not a steering run's output_dir)")
    settings = run_settings(args.run)
    start = Path(settings["start_policy"])
    if not start.is_absolute() and not start.is_dir():
        start = ROOT / start  # recorded relative to where the driver ran (the repository, for the main job)
    ckpts = checkpoints(args.run, str(start))
    iterations = len(list(args.run.glob("iter_[0-9][0-9][0-9]")))
    seed = args.seed if args.seed is not None else int(settings.get("seed", 1000)) + 100000 * (iterations - 1)
    rollouts = args.rollouts or int(settings.get("rollouts", 30))
    out = args.out or args.run / "fixed_seed_curve"

    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.steering.checkpoints import load_policy, set_guidance
    from lerobot_prefpi.steering.targets import closing_all, make_target

    env_cfg = WidowXEnvConfig(obs_type="state", scene_randomization=args.scene, mirror_scene=False)
    rows: dict[str, dict] = {}
    with closing_all([make_target(env_cfg) for _ in range(args.n_envs)]) as targets:
        for name, ckpt in ckpts:
            if not (ckpt / "model.safetensors").is_file():
                sys.exit(f"{name}: no checkpoint at {ckpt}")
            policy, pre, post = load_policy(ckpt, device="cpu")
            if name == "pi_0":
                set_guidance(policy, CFGConfig(scale=1.0))  # the starting policy's one branch
            rows[name] = {"checkpoint": str(ckpt), **rollout_stats(targets, policy, pre, post, rollouts, out / name,
                                                                   seed, env_cfg.episode_length, args.metric)}
            out.mkdir(parents=True, exist_ok=True)
            (out / "curve.json").write_text(json.dumps({"run": str(args.run), "metric": args.metric, "seed": seed,
                                                        "rollouts": rollouts, "policies": rows}, indent=2))
            base = rows["pi_0"]
            r = rows[name]
            print(f"{name:6s} success {100 * r['success_rate']:4.0f}%  {args.metric} successful "
                  f"{r['mean_successful']:.4f} ({r['mean_successful'] / base['mean_successful']:.2f}x)  all "
                  f"{r['mean']:.4f} ({r['mean'] / base['mean']:.2f}x)", flush=True)


if __name__ == "__main__":
    main()
