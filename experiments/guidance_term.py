"""Where the two branches disagree: the guidance term ``pred_cond - pred_uncond`` by phase of the episode.

    .venv/bin/python experiments/guidance_term.py --policy outputs/widowx_height/steer/iter_002/pretrained_model \
        --variant cfg:scale=8 --rollouts 12

Rolls a prefpi checkpoint out on the WidowX sim with the given guidance and records, at every
sampling step of every action chunk, the guidance term g = pred_cond - pred_uncond (the noise
prediction's for the diffusion backbone), (H, A) per sample. Each chunk is assigned the phase of
the env step that asked for it: ``approach`` (before the fingers first hold the cube), ``carry``
(holding it), ``after`` (let go). The preference (a higher carry) is in the carry only: the
demonstrations' and the rollouts' approaches do not depend on the carry height. A guidance term
that steers the carry alone is near zero in the approach; one that is the same in both phases
shifts the whole trajectory, the grasp and the place included.

Printed per phase and outcome: mean |g| per sampling step, the signed mean per action dimension
(last three steps), and, over the last three steps, the cosine between the approach's and the
carry's mean g (H x A) and the ratio of their norms (1 and 1: a phase-independent offset).
Rollouts are kept under ``--out`` (the same env seeds and noise as ``guidance_variants.py --seed``);
``guidance_term.json`` holds the numbers. The measurement re-runs the rollouts (the terms are not
stored with them).

``--by-height`` adds the carry's profile over the cube's height at the env step that asked for the
chunk (its lowest point above the table, as the metric; 2 cm bins): chunks, mean |g|, and the
component of g along the carry's mean g over the last steps (how far the term still pushes the way
it pushes on average). A term learned from the rollouts' D+ and D_acc exists where they have
frames: above the highest preferred carry it may fade, which bounds how far a larger w can
extrapolate.

What the data would have: ``--data RUN`` (no rollouts) prints, for each iteration of a finished
steering run, the mean action of D+ minus that of D_acc per phase and dimension, in the policy's
normalised units (the checkpoint trained on that selection gives the units).

    .venv/bin/python experiments/guidance_term.py --data outputs/widowx_height/steer
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from guidance_variants import parse_variant, widowx_process_env  # noqa: E402

PHASES = ("approach", "carry", "after")


def phase_of(grasped: np.ndarray, t: int) -> str:
    """``approach`` before the first grasped frame, ``carry`` while grasped, ``after`` once let go."""
    if not grasped.any() or t < int(np.argmax(grasped)):
        return "approach"
    return "carry" if grasped[min(t, len(grasped) - 1)] else "after"


def summarize(samples: list[dict], last_steps: int) -> dict:
    """Per phase x outcome: |g| by sampling step, signed mean per dimension; approach vs carry."""
    out: dict = {}
    for phase in PHASES:
        for ok in (True, False):
            sel = [s for s in samples if s["phase"] == phase and s["success"] == ok]
            if not sel:
                continue
            by_step = defaultdict(list)
            for s in sel:
                by_step[s["step"]].append(float(np.abs(s["g"]).mean()))
            n_steps = max(by_step) + 1
            late = np.stack([s["g"] for s in sel if s["step"] >= n_steps - last_steps])  # (N, H, A)
            out[f"{phase}/{'success' if ok else 'failure'}"] = {
                "chunks": len(sel) // n_steps, "abs_by_step": [float(np.mean(by_step[k])) for k in sorted(by_step)],
                "signed_per_dim": late.mean(axis=(0, 1)).tolist(),
                "abs_per_dim": np.abs(late).mean(axis=(0, 1)).tolist(),
                "mean_late": late.mean(axis=0)}
    a = [v["mean_late"] for k, v in out.items() if k.startswith("approach/")]
    c = [v["mean_late"] for k, v in out.items() if k.startswith("carry/")]
    if a and c:
        ga, gc = np.mean(a, axis=0).ravel(), np.mean(c, axis=0).ravel()
        out["approach_vs_carry"] = {"cosine": float(ga @ gc / (np.linalg.norm(ga) * np.linalg.norm(gc) + 1e-12)),
                                    "norm_ratio": float(np.linalg.norm(ga) / (np.linalg.norm(gc) + 1e-12))}
    for v in out.values():
        v.pop("mean_late", None)
    return out


def height_profile(samples: list[dict], last_steps: int, bin_m: float = 0.02) -> list[dict]:
    """The carry's samples (with ``"height"`` [m], the cube's at the chunk's env step) in bins of
    ``bin_m``: per bin ``chunks``, ``abs`` (mean |g|) and ``along`` (mean of g's projection on the
    unit vector of the carry's mean g, all bins together), over the last ``last_steps`` sampling steps."""
    carry = [s for s in samples if s["phase"] == "carry"]
    if not carry:
        return []
    n_steps = max(s["step"] for s in carry) + 1
    late = [s for s in carry if s["step"] >= n_steps - last_steps]
    direction = np.mean([s["g"] for s in late], axis=0).ravel()
    direction = direction / (np.linalg.norm(direction) + 1e-12)
    bins: dict[int, list] = defaultdict(list)
    for s in late:
        bins[int(np.floor(s["height"] / bin_m))].append(s["g"])
    return [{"from": k * bin_m, "to": (k + 1) * bin_m, "chunks": len(v) // last_steps,
             "abs": float(np.mean([np.abs(g).mean() for g in v])),
             "along": float(np.mean([g.ravel() @ direction for g in v]))} for k, v in sorted(bins.items())]


def data_difference(run: Path) -> None:
    """Per iteration of ``run``: mean action of D+ minus D_acc's, approach and carry, normalised units."""
    from safetensors.numpy import load_file

    for sel in sorted(run.glob("iter_*/buffers.json")):
        it_dir = sel.parent
        stats = next((it_dir / "pretrained_model").glob("policy_preprocessor_step_*_normalizer_processor.safetensors"),
                     None)
        if stats is None:
            continue
        st = load_file(str(stats))
        low, high = st["action.min"], st["action.max"]
        buffers = json.loads(sel.read_text())

        def phase_means(refs):
            by_phase = {"approach": [], "carry": []}
            for it, ep in refs:
                frames = np.load(run / f"iter_{it:03d}" / "rollouts" / f"ep_{ep:04d}.npz")["action"]
                grasped = np.asarray(json.loads((run / f"iter_{it:03d}" / "rollouts" / f"ep_{ep:04d}.json")
                                                .read_text())["trajectory"]["grasped"], dtype=bool)
                actions = 2 * (frames - low) / np.maximum(high - low, 1e-8) - 1
                for t in range(min(len(actions), len(grasped))):
                    phase = phase_of(grasped, t)
                    if phase in by_phase:
                        by_phase[phase].append(actions[t])
            return {k: np.mean(v, axis=0) for k, v in by_phase.items() if v}

        plus, acc = phase_means(buffers["preferred"]), phase_means(buffers["accumulated"])
        for phase in ("approach", "carry"):
            if phase in plus and phase in acc:
                print(f"{it_dir.name} D+ ({len(buffers['preferred'])}) - D_acc ({len(buffers['accumulated'])}) "
                      f"{phase:8s} " + " ".join(f"{x:+.3f}" for x in plus[phase] - acc[phase]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", type=Path, default=None, help="a prefpi checkpoint (pretrained_model/)")
    p.add_argument("--data", type=Path, default=None, help="a finished steering run: D+ - D_acc per phase, no rollouts")
    p.add_argument("--variant", default="cfg:scale=8", help="guidance while rolling out (guidance_variants.py's form)")
    p.add_argument("--rollouts", type=int, default=12)
    p.add_argument("--n-envs", type=int, default=6)
    p.add_argument("--seed", type=int, default=5000)
    p.add_argument("--scene", type=float, default=0.2)
    p.add_argument("--last-steps", type=int, default=3,
                   help="sampling steps (the last ones) for the per-dimension means")
    p.add_argument("--out", type=Path, default=None, help="default: <policy>/../guidance_term/<variant>")
    p.add_argument("--by-height", action="store_true", help="also the carry's guidance term by the cube's height")
    args = p.parse_args()
    if args.data is not None:
        return data_difference(args.data)
    widowx_process_env()
    if args.policy is None or not (args.policy / "model.safetensors").is_file():
        sys.exit(f"no checkpoint at {args.policy}")

    import lerobot_prefpi  # noqa: F401
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance
    from lerobot_prefpi.steering.checkpoints import load_policy, set_guidance
    from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
    from lerobot_prefpi.steering.targets import closing_all, make_target

    guidance = parse_variant(args.variant)
    out = args.out or args.policy.parent / "guidance_term" / args.variant.replace(":", "_").replace(",", "_")
    if any(out.glob("ep_*.json")):
        sys.exit(f"{out} holds rollouts already: the guidance terms are recorded while rolling out; "
                 "give a new --out or remove it")
    policy, pre, post = load_policy(args.policy, device="cpu")
    set_guidance(policy, guidance)
    terms: list[tuple[int, np.ndarray]] = []  # (sampling step, g (B, H, A)) per two-branch combine
    combine = ClassifierFreeGuidance.combine

    def recording_combine(self, pred_uncond, pred_cond, step, num_steps):
        if pred_uncond is not None and pred_cond is not None:
            terms.append((step, (pred_cond - pred_uncond).detach().cpu().numpy()))
        return combine(self, pred_uncond, pred_cond, step, num_steps)

    ClassifierFreeGuidance.combine = recording_combine
    env_cfg = WidowXEnvConfig(obs_type="state", scene_randomization=args.scene, mirror_scene=False)
    chunks: list[tuple[int, int, int, int]] = []  # (batch, env step, first term, end term)
    clock = {"t": 0, "batch": -1}
    with closing_all([make_target(env_cfg) for _ in range(args.n_envs)]) as targets:
        runner = PolicyRunner(policy, pre, post, targets[0].task)

        def act(raw):
            first = len(terms)
            actions = runner(raw)
            if len(terms) > first:
                chunks.append((clock["batch"], clock["t"], first, len(terms)))
            clock["t"] += 1
            return actions

        def reset():
            runner.reset()
            clock["t"], clock["batch"] = 0, clock["batch"] + 1

        recs = rollout_episodes(targets, act, args.rollouts, out, seed=args.seed, max_steps=env_cfg.episode_length,
                                reset_act=reset, progress=False)
    ClassifierFreeGuidance.combine = combine
    if not chunks:
        sys.exit(f"{args.variant} never needed both branches: no guidance term to record")
    samples = []
    for batch, t, first, end in chunks:
        for j in range(args.n_envs):
            ep = batch * args.n_envs + j
            if ep >= len(recs) or t >= recs[ep].length:
                continue  # no such episode in a short last batch, or it had ended
            phase = phase_of(np.asarray(recs[ep].trajectory["grasped"], dtype=bool), t)
            height = float(recs[ep].trajectory["cube_height"][t])  # the cube's lowest point, as max_height_grasped
            for step, g in terms[first:end]:
                samples.append({"phase": phase, "success": bool(recs[ep].success), "step": step, "g": g[j],
                                "height": height})
    result = summarize(samples, args.last_steps)
    profile = height_profile(samples, args.last_steps) if args.by_height else None
    success = float(np.mean([bool(r.success) for r in recs]))
    (out / "guidance_term.json").write_text(json.dumps({"checkpoint": str(args.policy), "variant": args.variant,
                                                        "seed": args.seed, "success_rate": success,
                                                        "phases": result, "carry_by_height": profile}, indent=2))
    print(f"{args.policy}  {args.variant}  {len(recs)} rollouts, success {100 * success:.0f}%")
    for key, v in result.items():
        if key == "approach_vs_carry":
            continue
        print(f"{key:18s} chunks {v['chunks']:4d}  |g| by step " + " ".join(f"{x:.3f}" for x in v["abs_by_step"])
              + "  signed per dim " + " ".join(f"{x:+.3f}" for x in v["signed_per_dim"]))
    if "approach_vs_carry" in result:
        r = result["approach_vs_carry"]
        print(f"approach vs carry, mean g over the last {args.last_steps} steps: cosine {r['cosine']:.2f}, "
              f"norm ratio {r['norm_ratio']:.2f}")
    for b in profile or []:
        print(f"carry, cube at {100 * b['from']:4.0f}-{100 * b['to']:2.0f} cm: chunks {b['chunks']:4d}  "
              f"|g| {b['abs']:.3f}  along the carry's mean g {b['along']:+.3f}")


if __name__ == "__main__":
    main()
