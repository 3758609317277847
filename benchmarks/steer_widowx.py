"""The headline experiment in simulation: PrefPI vs IFBC vs DPO from one base policy, one recipe.

Demonstrations with transport heights spread around 10 cm -> one base diffusion policy (the README's main job
makes both: `bash examples/widowx_height.sh`) -> for each method and seed, K iterations of N rollouts ranked by
the same scripted scorer, every run reading the recipe file (examples/configs/widowx_steer.yaml: the baselines
take it with their --method and no guidance weights, so they get every regulariser it has) -> a table and an
overlay plot of the metric and the success rate per iteration, methods side by side. The runs' env seeds
come from a named set: tuning (every choice of the recipe was made on these) or evaluation (disjoint; the
reported numbers).

    # paper scale (3 x 50 labels), height preference, three seeds, the evaluation seeds:
    .venv/bin/python benchmarks/steer_widowx.py --iterations 3 --rollouts 50 --seeds 0 1 2 --seed-set evaluation
    # the speed preference (completion time, faster preferred):
    .venv/bin/python benchmarks/steer_widowx.py --preference time --metric completion_time
    # farther left (the signed lateral displacement; its goal is a shift, not a ratio):
    .venv/bin/python benchmarks/steer_widowx.py --preference direction --metric lateral_displacement_signed \
        --goal-shift 0.04 --methods prefpi
    # small and quick:
    .venv/bin/python benchmarks/steer_widowx.py --iterations 2 --rollouts 20 --ft-steps 200 --methods prefpi ifbc
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# Env seeds of run seed s (iteration k's episode i then uses env seed + 100000 k + i): every choice of the recipe is
# tuned on the tuning set, every reported number comes from the evaluation set, which no tuning used. Both stay
# far apart (< 10 iterations x 1000 rollouts of one never reach another's).
SEED_SETS = {"tuning": 1000, "evaluation": 2_000_000}
SEED_STRIDE = 7919


def env_seed(seed_set: str, seed: int) -> int:
    """The first env seed of run seed ``seed`` in ``seed_set``."""
    return SEED_SETS[seed_set] + SEED_STRIDE * seed


def episode_seeds(seed_set: str, seeds, iterations: int, rollouts: int) -> set[int]:
    """Every env seed the runs of ``seeds`` in ``seed_set`` use (the final evaluation's included)."""
    return {env_seed(seed_set, s) + 100_000 * k + i
            for s in seeds for k in range(iterations + 1) for i in range(rollouts)}


# what a baseline run changes in the PrefPI recipe: its method, and no guidance weights (it deploys w = 0)
BASELINE_OVERRIDES = ("--weights.learned=false", "--train.reference_learned=false")
# and what DSRL and FDPP change beyond that: no reference penalty (DSRL trains no policy weights, FDPP has its own KL
# term toward pi_0), and both learn from the reward model fit to the rankings
METHOD_OVERRIDES = {"dsrl": ("--train.reference_weight=0", "--reward_model.fit=true"),
                    "fdpp": ("--train.reference_weight=0", "--reward_model.fit=true")}


def run_command(args, method: str, seed: int, out: Path) -> list[str]:
    """The driver command of one (method, seed) run: the recipe file, the run's seeds and sizes, and the options
    given on this script's command line (the others stay the recipe's)."""
    given = {"scene": "--env.scene_randomization", "n_envs": "--n_envs", "ft_steps": "--train.steps",
             "batch_size": "--train.batch_size", "lr": "--train.lr", "w": "--guidance.scale"}
    return [str(Path(sys.executable).parent / "lerobot-prefpi-steer"), f"--config_path={args.recipe}",
            f"--policy.path={args.policy}", f"--preference.type={args.preference}", f"--method={method}",
            f"--iterations={args.iterations}", f"--rollouts={args.rollouts}",
            f"--eval_rollouts={args.eval_rollouts or args.rollouts}", "--eval_base=true",
            f"--train.seed={seed}", f"--seed={env_seed(args.seed_set, seed)}",
            *(f"{flag}={getattr(args, name)}" for name, flag in given.items() if getattr(args, name) is not None),
            *(["--env.mirror_scene=true"] if args.mirror else []),
            *(["--preference.lower=true"] if args.lower_is_better else []),
            *(BASELINE_OVERRIDES if method != "prefpi" else ()), *METHOD_OVERRIDES.get(method, ()),
            *args.extra, *(args.prefpi_extra if method == "prefpi" else []),
            f"--output_dir={out}", "--progress=false", f"--resume={str((out / 'state.json').is_file()).lower()}"]


def run_method(args, method: str, seed: int, out: Path) -> list[dict]:
    if not (out / "summary.json").is_file():
        cmd = run_command(args, method, seed, out)
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, env=args.env, stdout=subprocess.DEVNULL)
    return json.loads((out / "summary.json").read_text())["history"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=str(ROOT / "outputs/widowx_height/base/checkpoints/last/pretrained_model"))
    p.add_argument("--methods", nargs="+", default=["prefpi", "ifbc", "dpo"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--seed-set", choices=sorted(SEED_SETS), default="tuning",
                   help="which env seeds the runs use: tuning (every choice is made on these: 1000 + 7919 s) or "
                        "evaluation (the reported numbers: 2000000 + 7919 s; runs under <out>/<tag>_eval)")
    p.add_argument("--preference", default="height")
    p.add_argument("--metric", default="max_height_grasped")
    p.add_argument("--lower-is-better", action="store_true",
                   help="prefer lower values of --metric: every run gets --preference.lower=true (the inverted "
                        "control of the height preference; implied by --preference time), its runs go to "
                        "<out>/<preference>_lower_K.._N..")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rollouts", type=int, default=50)
    p.add_argument("--eval-rollouts", type=int, default=0, help="rollouts of the final policy (default: --rollouts)")
    p.add_argument("--recipe", type=Path, default=ROOT / "examples/configs/widowx_steer.yaml",
                   help="the steering recipe every run reads (--config_path); the options below override it")
    p.add_argument("--n-envs", type=int, default=None)
    p.add_argument("--scene", type=float, default=None, help="--env.scene_randomization (default: the recipe's)")
    p.add_argument("--mirror", action="store_true", help="--env.mirror_scene=true (default: the recipe's)")
    p.add_argument("--ft-steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--w", type=float, default=None, help="--guidance.scale (default: the recipe's)")
    p.add_argument("--extra", action="append", default=[], metavar="OPTION",
                   help="one more lerobot-prefpi-steer option for every run (repeatable), "
                        "e.g. --extra=--guidance.type=apg")
    p.add_argument("--prefpi-extra", action="append", default=[], metavar="OPTION",
                   help="one more lerobot-prefpi-steer option for the PrefPI runs only (repeatable): options the "
                        "driver refuses for the baselines, e.g. --prefpi-extra=--weights.regions=8")
    p.add_argument("--out", type=Path, default=ROOT / "outputs/headline")
    p.add_argument("--demos", type=Path, default=ROOT / "outputs/widowx_height/demos",
                   help="the base policy's demonstrations (a LeRobot dataset dir): their highest --metric, read from "
                        "its episodes' prefpi/metric/<metric> column, is what the final rollouts are counted against")
    p.add_argument("--demos-highest", type=float, default=None,
                   help="the demonstrations' highest value of --metric, when --demos does not record it")
    p.add_argument("--goal-shift", type=float, default=None,
                   help="the goal is a shift of the metric by at least this much the preferred way from the base on "
                        "the same scenes (e.g. 0.04 m for the signed lateral displacement of --preference direction)")
    p.add_argument("--table-only", action="store_true",
                   help="tables of the runs already finished under --out (others left out); run nothing")
    args = p.parse_args()
    if not args.table_only and not Path(args.policy, "model.safetensors").is_file():
        sys.exit(f"no base policy at {args.policy}: run `bash examples/widowx_height.sh` first, or pass --policy")
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
    menagerie = ROOT.parent / "shared" / "menagerie"
    if "MENAGERIE_ROOT" not in env and (menagerie / "trossen_wx250s").is_dir():
        env["MENAGERIE_ROOT"] = str(menagerie)
    args.env = env
    inverted = "_lower" if args.lower_is_better and args.preference != "time" else ""
    held_out = "_eval" if args.seed_set == "evaluation" else ""
    tag = f"{args.preference}{inverted}_K{args.iterations}_N{args.rollouts}{held_out}"
    results: dict[str, list[list[dict]]] = {}
    for method in args.methods:
        dirs = [args.out / tag / f"{method}_seed{s}" for s in args.seeds]
        if args.table_only:
            dirs = [d for d in dirs if (d / "summary.json").is_file()]
            if dirs:
                print(f"{method}: {len(dirs)} finished run(s): {', '.join(d.name for d in dirs)}")
            else:
                continue
        results[method] = [run_method(args, method, s, d) for s, d in
                           zip([int(d.name.rsplit("seed", 1)[1]) for d in dirs], dirs, strict=True)]

    m = args.metric
    views = (("metrics", "", "all rollouts"), ("metrics_successful", "_successful", "successful rollouts"))
    summary = {method: {"success": np.mean([[h["success_rate"] for h in run] for run in runs], axis=0).tolist(),
                        "success_std": np.std([[h["success_rate"] for h in run] for run in runs], axis=0).tolist(),
                        "seeds": len(runs)}
               for method, runs in results.items()}
    for key, suffix, label in views:
        print(f"\n== {tag}: {m}, mean over {label} (± std over seeds), and success per policy ==")
        print(f"{'method':>8} " + " ".join(f"{'pi_' + str(k):>24}" for k in range(args.iterations + 1))
              + f" {'ratio vs base':>14}")
        for method, runs in results.items():
            vals = np.array([[h[key][m]["mean"] for h in run] for run in runs])  # (seeds, K + 1)
            succ, succ_sd = summary[method]["success"], summary[method]["success_std"]
            cells = [f"{vals[:, k].mean():7.4f}±{vals[:, k].std():.3f} {100 * succ[k]:3.0f}±{100 * succ_sd[k]:.0f}%"
                     for k in range(vals.shape[1])]
            ratio = vals[:, -1].mean() / vals[:, 0].mean() if vals[:, 0].mean() else float("nan")
            versus = (f"shift {vals[:, -1].mean() - vals[:, 0].mean():+.4f}" if signed_metric(m, vals[:, 0].mean())
                      else f"{ratio:.2f}")
            print(f"{method:>8} " + " ".join(f"{c:>24}" for c in cells) + f" {versus:>14}")
            summary[method].update({f"metric_mean{suffix}": vals.mean(0).tolist(),
                                    f"metric_std{suffix}": vals.std(0).tolist(),
                                    f"ratio_last_vs_first{suffix}": float(ratio)})
    print(f"(column pi_k = rollouts of pi_k: pi_0 is the shared base policy, pi_{args.iterations} the final policy "
          "evaluated after the last iteration; ratio = final / base)")
    for method, runs in results.items():
        # --extra=--eval_base=true: the base re-rolled on the final evaluation's env seeds (the same scenes)
        same = [base_on_final_scenes(d) for d in _run_dirs(args, tag, method, runs)]
        if not same or any(b is None for b in same):
            continue
        parts = []
        for key, suffix, label in views:
            b = np.array([x[key][m]["mean"] for x in same])
            f = np.array([run[-1][key][m]["mean"] for run in runs])
            ratio = float(f.mean() / b.mean()) if b.mean() else float("nan")
            summary[method].update({f"base_same_scenes_mean{suffix}": float(b.mean()),
                                    f"ratio_same_scenes{suffix}": ratio,
                                    f"shift_same_scenes{suffix}": float(f.mean() - b.mean())})
            versus = f"shift {f.mean() - b.mean():+.4f}" if signed_metric(m, b.mean()) else f"{ratio:.2f}x"
            parts.append(f"{label} {b.mean():.4f} -> {f.mean():.4f} ({versus})")
        summary[method]["base_same_scenes_success"] = float(np.mean([x["success_rate"] for x in same]))
        print(f"{method}: the base on the final evaluation's scenes (--eval_base), {m}: " + "; ".join(parts)
              + f"; base success there {100 * summary[method]['base_same_scenes_success']:.0f}%")
    print("environment interactions per run (training iterations; the final evaluation and the base's not counted):")
    for method, runs in results.items():
        counts = [interactions(run) for run in runs]
        summary[method]["interactions"] = counts[0] if len(set(map(str, counts))) == 1 else counts
        c = counts[0]
        print(f"  {method:>8}: {c['labelled_rollouts']} labelled rollouts"
              + (f" + {c['online_rollouts']} online rollouts ({c['online_steps']} steps), unlabelled"
                 if c["online_rollouts"] else ""))
    sign = -1.0 if args.lower_is_better or args.preference == "time" else 1.0
    if "prefpi" in summary and "ifbc" in summary:
        for _, suffix, label in views:
            a_, b_ = (shift_of(summary[meth], suffix) for meth in ("prefpi", "ifbc"))
            pa, pb = sign * a_, sign * b_  # shifts in the preferred direction
            ratio = (f"prefpi / ifbc = {pa / pb:.2f}" if pa > 0 and pb > 0 else
                     "no ratio: " + " and ".join(f"{n} did not move it the preferred way"
                                                 for n, v in (("prefpi", pa), ("ifbc", pb)) if v <= 0))
            print(f"shift final - base over {label}: prefpi {a_:+.4f}, ifbc {b_:+.4f} "
                  f"(preferred: {'lower' if sign < 0 else 'higher'}), {ratio}")
    if args.demos_highest is None:
        args.demos_highest = demos_highest(args.demos, m)
    for method, runs in results.items() if args.demos_highest is not None else ():
        # the final policies against the demonstrations' highest value
        finals = [final_values(d, m) for d in _run_dirs(args, tag, method, runs)]
        above = [sum(v > args.demos_highest for v in f) for f in finals]
        n_ok = [len(f) for f in finals]
        summary[method]["final_successful_above_demos"] = above
        print(f"{method}: final policy's successful rollouts above the demos' highest {m} ({args.demos_highest:g}): "
              + ", ".join(f"{a}/{n}" for a, n in zip(above, n_ok, strict=True))
              + f" per seed; highest {max((max(f) for f in finals if f), default=float('nan')):.4f}")
    if "prefpi" in summary and args.goal_shift is not None:
        shift_goal(summary, args.goal_shift, sign, m)
    elif "prefpi" in summary and sign > 0:
        goals(summary, args)
    elif "prefpi" in summary:
        control(summary)
    (args.out / tag).mkdir(parents=True, exist_ok=True)
    summary["protocol"] = {"seed_set": args.seed_set, "seeds": args.seeds,
                           "env_seeds": {s: env_seed(args.seed_set, s) for s in args.seeds},
                           "demos_highest": args.demos_highest}
    (args.out / tag / "headline.json").write_text(json.dumps(summary, indent=2))
    _plot({k: v for k, v in summary.items() if k != "protocol"}, m, args.out / tag / "headline.png")
    print(f"wrote {args.out / tag / 'headline.json'} and headline.png")


def interactions(history: list[dict]) -> dict[str, int]:
    """A run's environment interactions over its training iterations: the labelled (ranked) rollouts, and FDPP's
    online (unlabelled) rollouts with their steps."""
    train = [h for h in history if not h.get("evaluation")]
    online = [h.get("fdpp") or {} for h in train]
    return {"labelled_rollouts": int(sum(h.get("rollouts", 0) for h in train)),
            "online_rollouts": int(sum(o.get("online_rollouts") or 0 for o in online)),
            "online_steps": int(sum(o.get("online_steps") or 0 for o in online))}


def signed_metric(metric: str, base_mean: float) -> bool:
    """Whether the metric is compared by its shift (it takes signs, or its base is 0) rather than a ratio."""
    return "signed" in metric or not base_mean


def shift_of(s: dict, suffix: str) -> float:
    """A method's final - base: against the base on the same scenes where --eval_base ran, else its iteration 0."""
    if f"shift_same_scenes{suffix}" in s:
        return s[f"shift_same_scenes{suffix}"]
    return s[f"metric_mean{suffix}"][-1] - s[f"metric_mean{suffix}"][0]


def shift_goal(summary: dict, goal: float, sign: float, metric: str) -> None:
    """A shift goal: PrefPI's final policy moves the metric >= ``goal`` the preferred way, at >= 90% success."""
    pre = summary["prefpi"]
    print(f"\n== goal: prefpi moves {metric} by >= {goal:g} {'down' if sign < 0 else 'up'} from the base, "
          ">= 90% success ==")
    for suffix, label in (("", "all rollouts"), ("_successful", "successful rollouts")):
        shift = shift_of(pre, suffix)
        print(f"  over {label}: shift {shift:+.4f} (goal: {'met' if sign * shift >= goal else 'missed'})")
    succ = pre["success"][-1]
    print(f"  final success {100 * succ:.0f}% (goal >= 90%: {'met' if succ >= 0.9 else 'missed'})")


def demos_highest(demos: Path, metric: str) -> float | None:
    """The highest ``metric`` over the demonstrations at ``demos`` (their ``prefpi/metric/<metric>`` episode
    column, which lerobot-prefpi-demos writes); None, with one line saying why, when there is none."""
    import pandas as pd

    files = sorted((Path(demos) / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        print(f"(no demonstrations at --demos {demos}: the final rollouts are not counted against them)")
        return None
    column = f"prefpi/metric/{metric}"
    frames = [pd.read_parquet(f) for f in files]
    if not all(column in f.columns for f in frames):
        print(f"(the demonstrations at {demos} do not record {column}: re-record them with lerobot-prefpi-demos, "
              "or pass --demos-highest)")
        return None
    return float(max(f[column].max() for f in frames))


def _run_dirs(args, tag: str, method: str, runs: list) -> list[Path]:
    dirs = [args.out / tag / f"{method}_seed{s}" for s in args.seeds]
    return [d for d in dirs if (d / "summary.json").is_file()][:len(runs)]


def base_on_final_scenes(run_dir: Path) -> dict | None:
    """The run's ``base_on_final_scenes`` (the driver's ``--eval_base``), or None."""
    return json.loads((run_dir / "summary.json").read_text()).get("base_on_final_scenes")


def final_values(run_dir: Path, metric: str) -> list[float]:
    """The metric of each successful rollout of the run's last iteration (the final policy)."""
    last = max(run_dir.glob("iter_*"), key=lambda p: p.name)
    eps = [json.loads(p.read_text()) for p in sorted((last / "rollouts").glob("ep_*.json"))]
    return [e["metrics"][metric] for e in eps if e["success"]]


def goals(summary: dict, args) -> None:
    """The headline's goal, each part met or missed and by how much (higher preferred)."""
    pre = summary["prefpi"]
    print("\n== goal: prefpi >= 2.0x the base with >= 90% success at the final policy; shift >= 1.5x ifbc's "
          "and larger than dpo's ==")
    for suffix, label in (("", "all rollouts"), ("_successful", "successful rollouts")):
        base, final = pre[f"metric_mean{suffix}"][0], pre[f"metric_mean{suffix}"][-1]
        parts = [f"ratio {final / base:.2f} (goal 2.0: {'met' if final >= 2 * base else 'missed'})" if base else
                 f"no ratio: the base's mean is 0 (shift {final - base:+.4f}; goal 2.0: missed)"]
        if f"ratio_same_scenes{suffix}" in pre:
            same = pre[f"ratio_same_scenes{suffix}"]
            parts.append(f"on the same scenes {same:.2f} (goal 2.0: {'met' if same >= 2 else 'missed'})")
        shift = shift_of(pre, suffix)
        for other, factor in (("ifbc", 1.5), ("dpo", 1.0)):
            if other in summary:
                oshift = shift_of(summary[other], suffix)
                ok = shift > 0 and (shift >= factor * oshift if factor > 1 else shift > oshift)
                parts.append(f"shift {shift:+.4f} vs {other} {oshift:+.4f} "
                             f"(goal {'>= 1.5x' if factor > 1 else '>'}: {'met' if ok else 'missed'})")
        print(f"  over {label}: " + "; ".join(parts))
    succ = pre["success"][-1]
    print(f"  final success {100 * succ:.0f}% ± {100 * pre['success_std'][-1]:.0f} over {pre['seeds']} seed(s) "
          f"(goal >= 90%: {'met' if succ >= 0.9 else 'missed'})")


def control(summary: dict) -> list[bool]:
    """The inverted control (lower preferred): did each method's final policy go down from the base, over all
    rollouts and over successful ones (on the same scenes where --eval_base ran)? Prints a line per method and
    returns, for PrefPI, [all rollouts went down, successful rollouts went down]."""
    print("\n== control: lower preferred, the final policy should be below the base ==")
    verdict = []
    for method, s in summary.items():
        parts = []
        for suffix, label in (("", "all rollouts"), ("_successful", "successful rollouts")):
            ratio = s.get(f"ratio_same_scenes{suffix}", s.get(f"ratio_last_vs_first{suffix}", float("nan")))
            down = bool(ratio < 1.0)
            parts.append(f"{label} {ratio:.2f}x ({'down: met' if down else 'not down: missed'})")
            if method == "prefpi":
                verdict.append(down)
        print(f"  {method}: " + "; ".join(parts) + f"; final success {100 * s['success'][-1]:.0f}%")
    return verdict


def _plot(summary: dict, metric: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for method, s in summary.items():
        ks = range(len(s["metric_mean"]))
        line = a.errorbar(ks, s["metric_mean"], yerr=s["metric_std"], marker="o", capsize=3, label=f"{method} (all)")
        a.plot(ks, s["metric_mean_successful"], marker="s", ls="--", color=line[0].get_color(),
               label=f"{method} (successful)")
        b.plot(ks, [100 * v for v in s["success"]], marker="o", label=method)
    a.set(xlabel="iteration", ylabel=metric, title=f"{metric} per iteration")
    b.set(xlabel="iteration", ylabel="success [%]", ylim=(0, 105), title="success rate")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
