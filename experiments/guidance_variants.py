"""Guidance variants side by side on one checkpoint, the same env seeds for every row.

Each variant is ``TYPE[:key=value,...]`` with the fields of ``--policy.guidance.*`` (policy/guidance.py):

    .venv/bin/python experiments/guidance_variants.py --policy outputs/widowx_height/steer/iter_002/pretrained_model \
        --variants cfg:scale=0 cfg:scale=1 cfg:scale=5 cfg:scale=5,stop=0.5 cfg:scale=8,schedule=linear_decay \
        apg:scale=5,norm_threshold=1,eta=0 cfg_zero_star:scale=5 --rollouts 30

No retraining: the checkpoint's weights, its processors, its action bounds; only the guidance
object changes. Three diagnostics patch the sampling in-process (not policy options; each adds a
suffix to the variant's name):

- ``--guided-dims 1,2,3,4,5,6``: guidance on these action dimensions only, the conditional branch
  alone (w = 1) on the others;
- ``--gate-gripper-below 0.9``: guidance only for the samples whose observed gripper opening (the
  WidowX state's last entry, 1 = open) is below the value, i.e. while the fingers are closed; the
  conditional branch alone elsewhere; with ``--gate-cube-above 0.06`` also only while the observed
  cube's height (the environment state's third entry) is above that [m] (the high part of the carry);
  with ``--gate-plate-beyond 0.08`` also only while the cube is farther than that [m] from the plate
  horizontally (the environment state's entries 0-1 against 7-8): off over the plate, for the place;
- ``--box-margin 0.3``: the sampler's clip box widened to ``[-1 - m, 1 + m]`` in every dimension.

Rollouts are kept per variant under ``--out`` (a rerun reuses them: resumable);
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
    items, depth, start = [], 0, 0  # split at the commas outside brackets: a list value is one item
    for i, ch in enumerate(rest):
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            items.append(rest[start:i])
            start = i + 1
    items.append(rest[start:])
    for item in filter(None, items):
        key, _, value = item.partition("=")
        fields[key] = json.loads(value) if value not in ("", None) and value[0] in "-0123456789[{tn" else value
    return draccus.decode(GuidanceConfig, fields)


def variant_dir(spec: str) -> str:
    """A folder name for a variant's rollouts: the spec with its separators replaced, long ones (lists) cut and
    made unique by a hash."""
    import hashlib

    name = spec.replace(":", "_").replace(",", "_").replace("|", "_").replace("[", "").replace("]", "")
    return name if len(name) <= 120 else f"{name[:100]}_{hashlib.sha1(spec.encode()).hexdigest()[:10]}"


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


def guidance_gate(agent_pos, environment_state, gripper_below: float, cube_above: float | None = None,
                  plate_beyond: float | None = None) -> np.ndarray:
    """Which samples of a WidowX batch ``--gate-*`` guides, (B,) bool: the observed gripper opening
    (``agent_pos`` (B, 7), last entry) below ``gripper_below``, and where given the cube
    (``environment_state`` (B, 10): cube xyz, quaternion, plate xyz) above ``cube_above`` [m] and
    farther than ``plate_beyond`` [m] from the plate in the horizontal plane."""
    agent_pos, env = np.asarray(agent_pos), np.asarray(environment_state)
    gate = agent_pos[:, -1] < gripper_below
    if cube_above is not None:
        gate &= env[:, 2] > cube_above
    if plate_beyond is not None:
        gate &= np.linalg.norm(env[:, 0:2] - env[:, 7:9], axis=1) > plate_beyond
    return gate


def patch_sampling(policy, guided_dims: str | None, gate_below: float | None, box_margin: float | None,
                   cube_above: float | None = None, plate_beyond: float | None = None,
                   place_branch: str | None = None) -> str:
    """The module docstring's diagnostics, patched into this process; returns the variants' name suffix.

    ``place_branch`` ("cond" / "uncond", with ``gate_below`` and ``plate_beyond``): instead of the gate
    above, only the samples whose fingers are closed and whose cube is within ``plate_beyond`` of the
    plate change: they take that branch alone; every other sample keeps the policy's own guidance
    (its guidance weights included)."""
    import torch

    from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance
    from lerobot_prefpi.steering.rollout import PolicyRunner

    suffix = ""
    if box_margin is not None:
        diffusion = policy.backbone.diffusion
        dim = policy.config.output_features["action"].shape[0]
        diffusion.action_bounds = torch.tensor([[-1.0 - box_margin, 1.0 + box_margin]] * dim)
        diffusion.noise_scheduler.register_to_config(clip_sample=False)
        suffix += f"|box_margin={box_margin}"
    if guided_dims is None and gate_below is None:
        return suffix
    dims = None if guided_dims is None else [int(d) for d in guided_dims.split(",")]
    gate: dict = {"open": None}  # per sample of the current chunk: True = guide
    if gate_below is not None:
        call = PolicyRunner.__call__

        def gated_call(self, raw_batch):
            if place_branch is None:
                gate["open"] = torch.from_numpy(guidance_gate(raw_batch["agent_pos"], raw_batch["environment_state"],
                                                              gate_below, cube_above, plate_beyond))
            else:  # the place: fingers closed and the cube within plate_beyond of the plate
                closed = np.asarray(raw_batch["agent_pos"])[:, -1] < gate_below
                far = guidance_gate(raw_batch["agent_pos"], raw_batch["environment_state"], np.inf, None, plate_beyond)
                gate["place"] = torch.from_numpy(closed & ~far)
            return call(self, raw_batch)

        PolicyRunner.__call__ = gated_call
        suffix += f"|gripper_below={gate_below}" + ("" if cube_above is None else f"|cube_above={cube_above}")
        suffix += "" if plate_beyond is None else f"|plate_beyond={plate_beyond}"
        suffix += "" if place_branch is None else f"|place={place_branch}"
    if dims is not None:
        suffix += f"|dims={guided_dims}"
    combine = ClassifierFreeGuidance.combine

    def masked_combine(self, pred_uncond, pred_cond, step, num_steps):
        guided = combine(self, pred_uncond, pred_cond, step, num_steps)
        if pred_cond is None:
            return guided
        place = gate.get("place")
        if place is not None:
            if place.shape[0] != guided.shape[0] or pred_uncond is None:
                return guided
            return torch.where(place.view(-1, 1, 1), pred_cond if place_branch == "cond" else pred_uncond, guided)
        keep = torch.ones(guided.shape[0], 1, guided.shape[-1], dtype=torch.bool)
        if dims is not None:
            keep[..., [d for d in range(guided.shape[-1]) if d not in dims]] = False
        if gate["open"] is not None and gate["open"].shape[0] == guided.shape[0]:
            keep = keep & gate["open"].view(-1, 1, 1)
        return torch.where(keep, guided, pred_cond)

    ClassifierFreeGuidance.combine = masked_combine
    return suffix


def add_gate_arguments(p: argparse.ArgumentParser) -> None:
    """The sampling diagnostics' ``--guided-dims`` and ``--gate-*`` flags (module docstring)."""
    p.add_argument("--guided-dims", default=None, help="diagnostic: guide these action dimensions only, e.g. 1,2,3")
    p.add_argument("--gate-gripper-below", type=float, default=None,
                   help="diagnostic: guide only while the observed gripper opening is below this")
    p.add_argument("--gate-cube-above", type=float, default=None,
                   help="diagnostic, with --gate-gripper-below: guide only while the observed cube is above this [m]")
    p.add_argument("--gate-plate-beyond", type=float, default=None,
                   help="diagnostic, with --gate-gripper-below: guide only while the cube is farther than this from "
                        "the plate horizontally [m]")
    p.add_argument("--place-branch", choices=("cond", "uncond"), default=None,
                   help="diagnostic, with --gate-gripper-below and --gate-plate-beyond: only the samples with the "
                        "fingers closed and the cube within that distance of the plate change, to this branch alone")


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
    add_gate_arguments(p)
    p.add_argument("--box-margin", type=float, default=None, help="diagnostic: widen the sampler's box by this")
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
    if (args.gate_cube_above is not None or args.gate_plate_beyond is not None) and args.gate_gripper_below is None:
        sys.exit("--gate-cube-above and --gate-plate-beyond go with --gate-gripper-below "
                 "(the gate is: fingers closed, and the cube above / away from the plate)")
    policy, pre, post = load_policy(args.policy, device="cpu")
    if args.place_branch is not None and (args.gate_gripper_below is None or args.gate_plate_beyond is None):
        sys.exit("--place-branch goes with --gate-gripper-below and --gate-plate-beyond (the place: fingers closed, "
                 "the cube within that distance of the plate)")
    suffix = patch_sampling(policy, args.guided_dims, args.gate_gripper_below, args.box_margin, args.gate_cube_above,
                            args.gate_plate_beyond, args.place_branch)
    env_cfg = WidowXEnvConfig(obs_type="state", scene_randomization=args.scene, mirror_scene=False)
    with closing_all([make_target(env_cfg) for _ in range(args.n_envs)]) as targets:
        for name, guidance in variants.items():
            set_guidance(policy, guidance)
            spec = name + suffix
            results[spec] = rollout_stats(targets, policy, pre, post, args.rollouts, out / variant_dir(spec), args.seed,
                                          env_cfg.episode_length, args.metric)
            out.mkdir(parents=True, exist_ok=True)
            results_path.write_text(json.dumps({"checkpoint": str(args.policy), "metric": args.metric,
                                                "seed": args.seed, "variants": results}, indent=2))
            r = results[spec]
            print(f"{spec:48s} success {100 * r['success_rate']:4.0f}%  {args.metric} all {r['mean']:.4f}  "
                  f"successful {r['mean_successful']:.4f}", flush=True)


if __name__ == "__main__":
    main()
