"""Guidance variants side by side on one checkpoint, the same env seeds for every row.

Each variant is ``TYPE[:key=value,...]`` with the fields of ``--policy.guidance.*`` (policy/guidance.py):

    .venv/bin/python benchmarks/guidance_variants.py --policy outputs/widowx_height/steer/iter_002/pretrained_model \
        --variants cfg:scale=0 cfg:scale=1 cfg:scale=5 cfg:scale=5,stop=0.5 cfg:scale=8,schedule=linear_decay \
        apg:scale=5,norm_threshold=1,eta=0 cfg_zero_star:scale=5 --rollouts 30

No retraining: the checkpoint's weights, its processors, its action bounds; only the guidance
object changes. Rollouts are kept per variant under ``--out`` (a rerun reuses them: resumable);
``variants.json`` holds success and the metric over successful and over all rollouts (a failure
counts its own value: 0 for a never-grasped cube's height).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def parse_variant(spec: str):
    """``"apg:scale=5,eta=0"`` -> an APGConfig (the same decoding as ``--policy.guidance.*``)."""
    import draccus

    from lerobot_prefpi.policy.guidance import GuidanceConfig

    kind, _, rest = spec.partition(":")
    fields: dict = {"type": kind}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        fields[key] = json.loads(value) if value not in ("", None) and value[0] in "-0123456789[{tn" else value
    return draccus.decode(GuidanceConfig, fields)


def widowx_process_env() -> None:
    """MuJoCo's offscreen backend and, offline, the shared Menagerie copy (unless already set)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    menagerie = ROOT.parent / "shared" / "menagerie"
    if "MENAGERIE_ROOT" not in os.environ and (menagerie / "trossen_wx250s").is_dir():
        os.environ["MENAGERIE_ROOT"] = str(menagerie)


def rollout_stats(targets, policy, pre, post, rollouts: int, out: Path, seed: int, max_steps: int,
                  metric: str) -> dict:
    """``rollouts`` episodes of ``policy`` into ``out`` (kept and reused), env seeds from ``seed``:
    success rate and ``metric``'s mean over all and over the successful rollouts."""
    from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes

    runner = PolicyRunner(policy, pre, post, targets[0].task)
    recs = rollout_episodes(targets, runner, rollouts, out, seed=seed, max_steps=max_steps,
                            reset_act=runner.reset, progress=False)
    ok = np.array([bool(r.success) for r in recs])
    v = np.array([r.metrics[metric] for r in recs])
    return {"success_rate": float(ok.mean()), "mean": float(v.mean()),
            "mean_successful": float(v[ok].mean()) if ok.any() else float("nan"), "rollouts": len(recs)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", type=Path, required=True, help="a prefpi checkpoint (pretrained_model/)")
    p.add_argument("--variants", nargs="+", required=True)
    p.add_argument("--rollouts", type=int, default=30)
    p.add_argument("--n-envs", type=int, default=6)
    p.add_argument("--seed", type=int, default=5000)
    p.add_argument("--scene", type=float, default=0.2)
    p.add_argument("--metric", default="max_height_grasped")
    p.add_argument("--out", type=Path, default=None, help="default: <policy>/../guidance_variants")
    args = p.parse_args()
    widowx_process_env()
    if not (args.policy / "model.safetensors").is_file():
        sys.exit(f"no checkpoint at {args.policy}")

    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.steering.checkpoints import load_policy, set_guidance
    from lerobot_prefpi.steering.targets import closing_all, make_target

    out = args.out or args.policy.parent / "guidance_variants"
    results_path = out / "variants.json"
    results = json.loads(results_path.read_text())["variants"] if results_path.is_file() else {}
    variants = {spec: parse_variant(spec) for spec in args.variants}  # bad specs fail before any rollout
    policy, pre, post = load_policy(args.policy, device="cpu")
    env_cfg = WidowXEnvConfig(obs_type="state", scene_randomization=args.scene, mirror_scene=False)
    with closing_all([make_target(env_cfg) for _ in range(args.n_envs)]) as targets:
        for spec, guidance in variants.items():
            set_guidance(policy, guidance)
            results[spec] = rollout_stats(targets, policy, pre, post, args.rollouts,
                                          out / spec.replace(":", "_").replace(",", "_"), args.seed,
                                          env_cfg.episode_length, args.metric)
            out.mkdir(parents=True, exist_ok=True)
            results_path.write_text(json.dumps({"checkpoint": str(args.policy), "metric": args.metric,
                                                "seed": args.seed, "variants": results}, indent=2))
            r = results[spec]
            print(f"{spec:48s} success {100 * r['success_rate']:4.0f}%  {args.metric} all {r['mean']:.4f}  "
                  f"successful {r['mean_successful']:.4f}", flush=True)


if __name__ == "__main__":
    main()
