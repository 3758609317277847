"""Controls for one PrefPI fine-tune: which rollouts train which branch, at which lr, and how the
result behaves at several guidance scales (the checks behind docs/experiments.md, 2026-12-15: why the guided
direction ignored the preference).

Takes one finished iteration of a steering run (its rollouts dataset, ``selection.json``), fine-tunes
the base policy on it with the driver's own ``finetune`` (same sampler, optimizer, scheduler) and
rolls the result out at each w on fixed env seeds:

    # D+ = the run's preferred rollouts, lr 1e-5, evaluated with the linear and the binary gripper
    .venv/bin/python experiments/finetune_controls.py --run outputs/control_lower --lr 1e-5 --gripper linear
    # the same data with D+ = the highest successful rollouts instead (the mirror image)
    .venv/bin/python experiments/finetune_controls.py --run outputs/control_lower --lr 1e-5 --cond high
    # uncond branch only, on D_acc (or on the base's own demos: --data demos)
    .venv/bin/python experiments/finetune_controls.py --run outputs/control_lower --ratio inf --scales 0
    # evaluate a saved checkpoint without training
    .venv/bin/python experiments/finetune_controls.py --checkpoint outputs/controls/x/ckpt --gripper binary

The table behind that entry used iteration 0 of the control run made before the fixes (lower
preferred, linear gripper, lr 1e-4): ``lerobot-prefpi-steer ... --preference.type=height
--preference.lower=true --env.binary_gripper=false --train.lr=1e-4 --output_dir=outputs/control_lower``
(the inverted height control of that date, with those two flags).

Prints success and the mean carry height over successful rollouts per w; writes
``<out>/<name>/results.json`` and the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "outputs/widowx_height/base/checkpoints/last/pretrained_model"
DEMOS = ROOT / "outputs/widowx_height/demos"


def branches(run_iter: Path, cond: str) -> tuple[list[int], list[int], dict[int, float]]:
    """(uncond episodes, cond episodes, height per successful episode) of one iteration."""
    sel = json.loads((run_iter / "selection.json").read_text())
    succ = sel["successful"]
    height = {e: json.loads((run_iter / f"rollouts/ep_{e:04d}.json").read_text())["metrics"]["max_height_grasped"]
              for e in succ}
    n = len(sel["preferred"])
    if cond == "preferred":
        chosen = sel["preferred"]
    elif cond == "random":
        chosen = random.Random(0).sample(succ, n)
    elif cond == "high":
        chosen = sorted(succ, key=lambda e: -height[e])[:n]
    else:  # low
        chosen = sorted(succ, key=lambda e: height[e])[:n]
    return succ, chosen, height


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, default=ROOT / "outputs/control_lower", help="a steering run's output_dir")
    p.add_argument("--iteration", type=int, default=0)
    p.add_argument("--base", type=Path, default=BASE)
    p.add_argument("--checkpoint", type=Path, default=None, help="evaluate this checkpoint, no fine-tune")
    p.add_argument("--cond", choices=["preferred", "random", "high", "low"], default="preferred")
    p.add_argument("--data", choices=["rollouts", "demos"], default="rollouts",
                   help="demos: fine-tune the uncond branch on the base's demos instead")
    p.add_argument("--with-demos", action="store_true", help="add the demos to the uncond branch (D_acc)")
    p.add_argument("--ratio", type=float, default=0.4, help="uncond : cond episode ratio; inf = uncond only")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-5)
    p.add_argument("--betas", type=float, nargs=2, default=(0.9, 0.95))
    p.add_argument("--gripper", choices=["binary", "linear"], default="binary", help="env gripper at evaluation")
    p.add_argument("--scales", type=float, nargs="+", default=[0.0, 1.0, 5.0])
    p.add_argument("--rollouts", type=int, default=30)
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--name", default=None)
    p.add_argument("--out", type=Path, default=ROOT / "outputs/controls")
    args = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    menagerie = ROOT.parent / "shared" / "menagerie"
    if "MENAGERIE_ROOT" not in os.environ and (menagerie / "trossen_wx250s").is_dir():
        os.environ["MENAGERIE_ROOT"] = str(menagerie)

    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.steering.buffers import EpisodeRef
    from lerobot_prefpi.steering.checkpoints import load_policy, save_checkpoint
    from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
    from lerobot_prefpi.steering.settings import TrainSettings
    from lerobot_prefpi.steering.targets import make_target
    from lerobot_prefpi.steering.train import BranchedEpisodes, finetune

    name = args.name or (f"eval_{args.checkpoint.parent.name}" if args.checkpoint else
                         f"{args.data}_{args.cond}_lr{args.lr:g}_r{args.ratio:g}"
                         + ("_demos" if args.with_demos else ""))
    out = args.out / name
    policy, pre, post = load_policy(args.checkpoint or args.base, device="cpu")
    if args.checkpoint is None:
        it_dir = args.run / f"iter_{args.iteration:03d}"
        succ, chosen, height = branches(it_dir, args.cond)
        root = it_dir / "dataset"
        delta = resolve_delta_timestamps(policy.config, LeRobotDataset("local/controls", root=root).meta)
        if args.data == "demos":
            datasets = {0: LeRobotDataset("local/controls", root=DEMOS, delta_timestamps=delta)}
            uncond, cond = [EpisodeRef(0, e) for e in range(datasets[0].meta.total_episodes)], []
        else:
            datasets = {args.iteration: LeRobotDataset("local/controls", root=root, delta_timestamps=delta)}
            uncond = [EpisodeRef(args.iteration, e) for e in succ]
            cond = [] if math.isinf(args.ratio) else [EpisodeRef(args.iteration, e) for e in chosen]
            print(f"D_acc: {len(uncond)} episodes, mean height {np.mean(list(height.values())):.4f} m; "
                  f"cond ({args.cond}): {len(cond)}, mean height {np.mean([height[e] for e in chosen]):.4f} m")
        if args.with_demos:
            datasets[-1] = LeRobotDataset("local/controls", root=DEMOS, delta_timestamps=delta)
            uncond += [EpisodeRef(-1, e) for e in range(datasets[-1].meta.total_episodes)]
        episodes = BranchedEpisodes(datasets, policy.config.condition_token)
        t0 = time.perf_counter()
        res = finetune(policy, pre, episodes, uncond, cond,
                       TrainSettings(steps=args.steps, batch_size=args.batch_size, lr=args.lr, betas=tuple(args.betas)),
                       uncond_ratio=0.0 if math.isinf(args.ratio) else args.ratio, progress=False)
        print(f"fine-tune {time.perf_counter() - t0:.0f} s, loss {res.final_loss:.4f}, "
              f"cond share {res.cond_fraction:.3f}")
        save_checkpoint(policy, pre, post, out / "ckpt")
    env = WidowXEnvConfig(obs_type="state", scene_randomization=0.2, mirror_scene=False,
                          binary_gripper=args.gripper == "binary")
    targets = [make_target(env) for _ in range(6)]
    runner = PolicyRunner(policy, pre, post, targets[0].task)
    results = {}
    for w in args.scales:
        policy.config.guidance.scale = float(w)
        recs = rollout_episodes(targets, runner, args.rollouts, out / f"{args.gripper}_w{w:g}", seed=args.seed,
                                max_steps=150, reset_act=runner.reset, progress=False)
        ok = [bool(r.success) for r in recs]
        h = [r.metrics["max_height_grasped"] for r, s in zip(recs, ok, strict=True) if s]
        results[w] = {"success": float(np.mean(ok)), "height_successful": float(np.mean(h)) if h else math.nan}
        print(f"{name} gripper={args.gripper} w={w:g}: success {100 * np.mean(ok):.0f}%, "
              f"height over successful {100 * results[w]['height_successful']:.1f} cm")
    for t in targets:
        t.close()
    (out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                  "results": results}, indent=1))


if __name__ == "__main__":
    main()
