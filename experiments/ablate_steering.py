"""The steering ablation of 2026-12-15 to 2026-12-18: each change to the recipe alone, and combined, on fixed seeds.

Every arm is one `lerobot-prefpi-steer` run of the README main job's steering stage (the main
job's base policy, 3 iterations x 30 rollouts ranked by the height scorer, then 30 rollouts of the
final policy) with the same env seeds and training seed. "before" is the recipe as it was
(rollouts cut at their first success, plain CFG at w = 5, the box of the demos' actions, the
embedding condition path, 300 fine-tune steps at batch 64 and lr 3e-5, the per-branch 0.4 : 1 mix);
"post_success" adds the post-success frames alone. That one is a data fix (the release was missing
from every rollout), so every other arm adds its one change to "post_success", and "combined"
takes the changes that helped (`--arm combined=...`).

    .venv/bin/python experiments/ablate_steering.py                      # every arm
    .venv/bin/python experiments/ablate_steering.py --arms before post_success
    .venv/bin/python experiments/ablate_steering.py --list

Each arm runs in `--out/<arm>/` and resumes where it stopped (the driver's own --resume); finished
arms are read back, so a rerun only runs what is missing. `ablation.json` and the printed table
hold, per arm, success and the carry height over successful and over all rollouts (a failure counts
its own height: 0 if the cube was never grasped), for every iteration and for the final policy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BEFORE = ["--post_success_steps=0", "--guidance.type=cfg", "--guidance.scale=5"]
# name -> the driver options that replace / extend BEFORE's
POST = ["--post_success_steps=10"]
HOLD = [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0"]  # the main job's fine-tune held near pi_0
ARMS: dict[str, list[str]] = {
    "before": [],
    "post_success": POST,
    "guidance_stop05": [*POST, "--guidance.stop=0.5"],
    "guidance_w8_stop05": [*POST, "--guidance.scale=8", "--guidance.stop=0.5"],
    "guidance_w8": [*POST, "--guidance.scale=8"],
    "guidance_w2": [*POST, "--guidance.scale=2"],
    "guidance_start03": [*POST, "--guidance.start=0.3"],
    "guidance_apg": [*POST, "--guidance.type=apg", "--guidance.norm_threshold=1.0", "--guidance.eta=0.0"],
    "action_margin": [*POST, "--action_margin=0.1"],
    "condition_mlp": [*POST, "--condition_path=mlp"],
    "mix_episode": [*POST, "--mix=episode"],
    "paper_budget": [*POST, "--train.steps=3000", "--train.batch_size=12", "--train.lr=5e-5"],
    "ft_steps1000": [*POST, "--train.steps=1000"],
    # the deployed weights are the EMA of the fine-tune's (shadow <- 0.995 shadow + 0.005 w per step)
    "ema995": [*POST, "--train.ema_decay=0.995"],
    # both branches held near pi_0: + 1.0 x the squared difference of their noise predictions
    "reference1": [*POST, "--train.reference_weight=1.0"],
    "ema998": [*POST, "--train.ema_decay=0.998"],
    "ema995_ref1": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0"],
    "ref1_w8": [*POST, "--train.reference_weight=1.0", "--guidance.scale=8"],
    "ema995_ref1_w8": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=8"],
    "ema995_ref1_w12": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=12"],
    # a weaker hold on pi_0
    "ref03_w8": [*POST, "--train.reference_weight=0.3", "--guidance.scale=8"],
    # each fine-tune held to its start pi_k instead of pi_0 (a trust region per iteration)
    "ref1prev_w8": [*POST, "--train.reference_weight=1.0", "--train.reference=previous", "--guidance.scale=8"],
    "ema995_ref1prev_w8": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0",
                           "--train.reference=previous", "--guidance.scale=8"],
    # the hold with the observation-dependent condition path
    "ref1_w8_mlp": [*POST, "--train.reference_weight=1.0", "--guidance.scale=8", "--condition_path=mlp"],
    "ema995_ref1_w8_mlp": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=8",
                           "--condition_path=mlp"],
    # the main job's settings with more room or a stronger selection (2026-12-18)
    "ema995_ref1_w8_margin01": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=8",
                                "--action_margin=0.1"],
    # D+ holds only the latest iteration's preferred rollouts (12 = 0.4 x 30), not the last ~3.5 iterations'
    "ema995_ref1_w8_buf12": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=8",
                             "--buffer_size=12"],
    "ema995_ref1_w8_top02": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=8",
                             "--top_fraction=0.2"],
    # the two that steered furthest, combined
    "ema995_ref1_w8_mlp_margin01": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0",
                                    "--guidance.scale=8", "--condition_path=mlp", "--action_margin=0.1"],
    # projected guidance (APG, w = 8, the guidance term's norm capped at 1, its parallel part dropped) with the hold
    "ema995_ref1_apg8": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.type=apg",
                         "--guidance.scale=8", "--guidance.norm_threshold=1.0", "--guidance.eta=0.0"],
    # guidance on the first half of the denoising steps only, with a larger w for it
    "ema995_ref1_w12_stop05": [*POST, "--train.ema_decay=0.995", "--train.reference_weight=1.0", "--guidance.scale=12",
                               "--guidance.stop=0.5"],
    # 2026-12-18: a longer fine-tune without the hold
    "ft1000_w8": [*POST, "--train.steps=1000", "--guidance.scale=8"],
    "ft1000_w12": [*POST, "--train.steps=1000", "--guidance.scale=12"],
    # the hold with a larger w, warm-started or each fine-tune from pi_0 (--train.init=start)
    "ema995_ref1_w16": [*HOLD, "--guidance.scale=16"],
    "ema995_ref1_w16_init0": [*HOLD, "--guidance.scale=16", "--train.init=start"],
    "ema995_ref1_w16_init0_margin01": [*HOLD, "--guidance.scale=16", "--train.init=start", "--action_margin=0.1"],
}


def steer_cmd(policy: str, out: Path, extra: list[str], args) -> list[str]:
    base = [f"--policy.path={policy}", "--env.type=prefpi_widowx", "--env.obs_type=state",
            f"--env.scene_randomization={args.scene}", "--env.mirror_scene=false", "--preference.type=height",
            f"--iterations={args.iterations}", f"--rollouts={args.rollouts}", f"--n_envs={args.n_envs}",
            "--train.steps=300", "--train.batch_size=64", "--train.lr=3e-5", f"--train.seed={args.seed}",
            f"--seed={1000 + 7919 * args.seed}", f"--eval_rollouts={args.rollouts}", "--progress=false",
            *BEFORE]
    # later options win: draccus keeps the last value of a repeated flag
    return [str(Path(sys.executable).parent / "lerobot-prefpi-steer"), *base, *extra, f"--output_dir={out}",
            f"--resume={str((out / 'state.json').is_file()).lower()}"]


def bench_env() -> dict:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1",
           "WANDB_MODE": "disabled"}
    menagerie = ROOT.parent / "shared" / "menagerie"
    if "MENAGERIE_ROOT" not in env and (menagerie / "trossen_wx250s").is_dir():
        env["MENAGERIE_ROOT"] = str(menagerie)
    return env


def row(history: list[dict], metric: str) -> dict:
    per = [{"success": h["success_rate"], "all": h["metrics"][metric]["mean"],
            "successful": h["metrics_successful"][metric]["mean"]} for h in history]
    return {"iterations": per, "final": per[-1], "base": per[0]}


def arm_result(out: Path, extra: list[str], args) -> dict:
    history = json.loads((out / "summary.json").read_text())["history"]
    return {"options": extra, **row(history, args.metric),
            "final_rollouts": final_rollouts(out / f"iter_{len(history) - 1:03d}", args.metric, args.demos_highest)}


def final_rollouts(iter_dir: Path, metric: str, demos_highest: float) -> dict:
    """The final policy's failures by kind, and its successful rollouts above the demos' highest carry.

    never grasped: the fingers never held the cube; holding: grasped at the last frame (never let go);
    released: let go of it off the plate (dropped or misplaced)."""
    eps = [json.loads(p.read_text()) for p in sorted((iter_dir / "rollouts").glob("ep_*.json"))]
    fails = [e for e in eps if not e["success"]]
    never = sum(e["metrics"].get("grasp_fraction", 0.0) == 0.0 for e in fails)
    holding = sum(bool((e["trajectory"].get("grasped") or [False])[-1]) for e in fails
                  if e["metrics"].get("grasp_fraction", 0.0) > 0.0)
    ok = [e["metrics"][metric] for e in eps if e["success"]]
    return {"rollouts": len(eps), "never_grasped": never, "holding": holding,
            "released": len(fails) - never - holding, "successful_above_demos": sum(v > demos_highest for v in ok),
            "highest_successful": max(ok, default=float("nan"))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=str(ROOT / "outputs/widowx_height/base/checkpoints/last/pretrained_model"))
    p.add_argument("--arms", nargs="+", default=None, choices=list(ARMS),
                   help="built-in arms to run (default: all of them, or none when --arm is given)")
    p.add_argument("--arm", action="append", default=[], metavar="NAME=OPTIONS",
                   help="an extra arm: a name and its driver options, e.g. 'combined=--post_success_steps=10 ...'")
    p.add_argument("--list", action="store_true", help="print the arms and exit")
    p.add_argument("--table-only", action="store_true",
                   help="print the table of the arms already finished under --out; run and write nothing")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rollouts", type=int, default=30)
    p.add_argument("--n-envs", type=int, default=6)
    p.add_argument("--scene", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-seed", type=int, default=None,
                   help="each arm with --train.seed=T as arm `<name>_tsT` (the same base, env seeds and rollout "
                        "noise at pi_0: how far one recipe's fine-tunes spread)")
    p.add_argument("--metric", default="max_height_grasped")
    p.add_argument("--demos-highest", type=float, default=0.14,
                   help="the demonstrations' highest carry [m] (the main job's arcs peak at 6-14 cm)")
    p.add_argument("--out", type=Path, default=ROOT / "outputs/ablation")
    args = p.parse_args()
    chosen = args.arms if args.arms is not None else ([] if args.arm else list(ARMS))
    arms = {name: ARMS[name] for name in chosen}
    for spec in args.arm:
        name, _, options = spec.partition("=")
        arms[name] = options.split()
    if args.train_seed is not None:
        arms = {f"{name}_ts{args.train_seed}": [*extra, f"--train.seed={args.train_seed}"]
                for name, extra in arms.items()}
    if args.list:
        for name, extra in arms.items():
            print(f"{name:22s} {' '.join(BEFORE)} {' '.join(extra)}")
        return
    if not Path(args.policy, "model.safetensors").is_file():
        sys.exit(f"no base policy at {args.policy}: run `bash examples/widowx_height.sh` first, or pass --policy")
    results_path = args.out / "ablation.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    if args.table_only:
        done = {name: extra for name, extra in arms.items() if (args.out / name / "summary.json").is_file()}
        print(table({name: arm_result(args.out / name, extra, args) for name, extra in done.items()},
                    args.demos_highest))
        return
    for name, extra in arms.items():
        out = args.out / name
        if not (out / "summary.json").is_file():
            cmd = steer_cmd(args.policy, out, extra, args)
            print(" ".join(cmd), flush=True)
            out.mkdir(parents=True, exist_ok=True)
            with open(out / "driver.log", "a") as log:
                subprocess.run(cmd, check=True, env=bench_env(), stdout=log, stderr=subprocess.STDOUT)
        results[name] = arm_result(out, extra, args)
        args.out.mkdir(parents=True, exist_ok=True)
        results_path.write_text(json.dumps(results, indent=2))
        print(table(results, args.demos_highest), flush=True)


def table(results: dict, demos_highest: float = 0.14) -> str:
    lines = ["| arm | base success | base carry (succ. / all) | final success | final carry, successful | "
             "final carry, all | per iteration: success, carry succ. | final failures: never grasped / "
             f"holding / released | final successful above {100 * demos_highest:.0f} cm (highest) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        b, f = r["base"], r["final"]
        its = "; ".join(f"{100 * it['success']:.0f}% {100 * it['successful']:.1f}" for it in r["iterations"])
        fr = r.get("final_rollouts")
        modes = f"{fr['never_grasped']} / {fr['holding']} / {fr['released']}" if fr else "-"
        above = f"{fr['successful_above_demos']} ({100 * fr['highest_successful']:.1f} cm)" if fr else "-"
        lines.append(f"| {name} | {100 * b['success']:.0f}% | {100 * b['successful']:.1f} / {100 * b['all']:.1f} cm | "
                     f"{100 * f['success']:.0f}% | {100 * f['successful']:.1f} cm | {100 * f['all']:.1f} cm | {its} | "
                     f"{modes} | {above} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
