"""PrefPI diffusion policy: guided vs unguided inference, PrefPI vs plain LeRobot training step.

Side by side in one run, same weights, same inputs, same thread count:
  1. `select_action` chunk latency with guidance w=5 (one batched 2B UNet call per step) vs
     w=1 (one branch, B) vs plain LeRobot `DiffusionPolicy` -> ratios.
  2. one training step (forward+backward+AdamW) of PrefPI vs plain LeRobot diffusion on the
     same batch -> ratio; and the steering driver's fine-tune step (PrefPI with the reference penalty's
     extra pass of the frozen starting policy and the EMA update), as the main job's recipe runs it.
  3. with ``--policy CKPT --rollouts DIR``: a steered checkpoint's chunk latency at its deployed (learned)
     guidance weights, on the observations of real rollouts (a chunk wherever one starts), against the same
     checkpoint unguided (w = 1) and guided everywhere (its weights removed), and the share of chunks whose
     weights are 0 for every dimension (they run one branch).

    .venv/bin/python benchmarks/bench_policy.py                       # CPU, 2 cameras at 96 px
    .venv/bin/python benchmarks/bench_policy.py --image-size 0        # state-only
    .venv/bin/python benchmarks/bench_policy.py --image-size 48 --cameras 1 --obs-steps 1 --no-env-state \
        --down-dims 32 64 128 --spatial-keypoints 32                  # the image job's policy (no object pose)
    .venv/bin/python benchmarks/bench_policy.py --device cuda --repeats 50
    .venv/bin/python benchmarks/bench_policy.py --policy outputs/widowx_height/steer/iter_003/pretrained_model \
        --rollouts outputs/widowx_height/steer/iter_004/rollouts

Prints a table; docs/results.md records the numbers with the command that gave them.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
from lerobot_prefpi.policy.guidance import CFGConfig
from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
from lerobot_prefpi.steering.train import ReferencePenalty, WeightEMA


def features(image_size: int, cameras: int, env_state: bool = True):
    inp = {"observation.state": PolicyFeature(FeatureType.STATE, (7,))}
    if env_state:
        inp["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (10,))
    for i in range(cameras if image_size else 0):
        inp[f"observation.images.cam{i}"] = PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))
    return inp, {"action": PolicyFeature(FeatureType.ACTION, (7,))}


def backbone(args, inp, out) -> DiffusionConfig:
    return DiffusionConfig(
        input_features=inp, output_features=out, device=args.device, horizon=16, n_action_steps=args.action_steps,
        n_obs_steps=args.obs_steps, down_dims=tuple(args.down_dims), num_inference_steps=args.inference_steps,
        noise_scheduler_type="DDIM", pretrained_backbone_weights=None, use_group_norm=True,
        crop_shape=None, spatial_softmax_num_keypoints=args.spatial_keypoints,
    )


def timed(fns: dict, repeats: int, warmup: int = 2) -> dict[str, float]:
    """Median seconds per call of each fn, measured interleaved (A B C A B C ...), so load
    from other processes hits every variant alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            samples[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in samples.items()}


def steered(args) -> None:
    """Part 3: a steered checkpoint at its deployed guidance weights, on real rollouts' observations."""
    import glob

    import numpy as np

    from lerobot_prefpi.steering.action_range import normalizer
    from lerobot_prefpi.steering.checkpoints import load_policy

    policy, pre, _ = load_policy(args.policy, device=args.device)
    weights = policy.backbone.diffusion.guidance_weights
    if weights is None:
        raise SystemExit(f"{args.policy} has no learned guidance weights (steer with --weights.learned=true)")
    from lerobot.processor import TransitionKey, create_transition

    keys = [k for k in policy.config.input_features if not k.startswith("observation.image")]
    obs_offsets = np.asarray(policy.config.observation_delta_indices)
    every = policy.config.n_action_steps
    batches = []
    for path in sorted(glob.glob(f"{args.rollouts}/ep_*.npz"))[: args.episodes]:
        with np.load(path) as data:
            raw = {k: torch.from_numpy(data[k]).float() for k in keys}
        obs = normalizer(pre)(create_transition(observation=raw))[TransitionKey.OBSERVATION]
        n = len(next(iter(obs.values())))
        for t in range(0, n, every):  # where select_action samples a chunk
            rows = torch.from_numpy(np.clip(t + obs_offsets, 0, n - 1))
            batches.append({k: obs[k][rows][None].to(args.device) for k in keys})
    sizes = []
    hook = policy.backbone.diffusion.unet.register_forward_hook(lambda m, i, o: sizes.append(i[0].shape[0]))
    guidance = policy.config.guidance

    def run(variant):
        def go():
            guidance.enabled = variant != "unguided"
            policy.backbone.diffusion.guidance_weights = None if variant == "everywhere" else weights
            for b in batches:
                policy.predict_action_chunk(dict(b))
        return go

    try:
        sizes.clear()
        run("deployed")()
        one_branch = sum(s == 1 for s in sizes[:: policy.backbone.diffusion.num_inference_steps]) / len(batches)
        t = timed({v: run(v) for v in ("deployed", "unguided", "everywhere")}, args.repeats, warmup=1)
    finally:
        hook.remove()
        policy.backbone.diffusion.guidance_weights = weights
        guidance.enabled = True
    per = {v: t[v] / len(batches) for v in t}
    print(f"\n== {args.policy}: chunk latency on {len(batches)} chunks of {args.rollouts} (median over repeats) ==")
    print(f"unguided (w = 1, one branch)            {per['unguided'] * 1e3:8.2f} ms")
    ratio = per["deployed"] / per["unguided"]
    print(f"deployed weights (w(s, d) per chunk)    {per['deployed'] * 1e3:8.2f} ms   x{ratio:.2f}"
          f" vs unguided; {100 * one_branch:.0f}% of the chunks had m = 0 everywhere and ran one branch")
    print(f"guided everywhere (weights removed)     {per['everywhere'] * 1e3:8.2f} ms   "
          f"x{per['everywhere'] / per['unguided']:.2f} vs unguided")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--env-state", action=argparse.BooleanOptionalAction, default=True,
                   help="observation.environment_state among the inputs (--no-env-state: cameras and joints only)")
    p.add_argument("--obs-steps", type=int, default=2)
    p.add_argument("--action-steps", type=int, default=8)
    p.add_argument("--spatial-keypoints", type=int, default=32)
    p.add_argument("--down-dims", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--inference-steps", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--policy", default=None, help="part 3: a steered prefpi checkpoint with learned guidance weights")
    p.add_argument("--rollouts", default=None,
                   help="part 3: a rollouts dir (iter_KKK/rollouts) whose observations it reads")
    p.add_argument("--episodes", type=int, default=6, help="part 3: episodes of --rollouts to read")
    args = p.parse_args()
    if args.policy:
        if not args.rollouts:
            raise SystemExit("--policy needs --rollouts DIR (a steering run's iter_KKK/rollouts)")
        steered(args)
        return
    torch.manual_seed(0)
    inp, out = features(args.image_size, args.cameras, args.env_state)

    plain = DiffusionPolicy(backbone(args, inp, out)).to(args.device).eval()
    cfg = PrefPIConfig(backbone=backbone(args, inp, out), input_features=inp, output_features=out,
                       device=args.device, guidance=CFGConfig(scale=5.0))
    ours = PrefPIPolicy(cfg).to(args.device).eval()

    def obs(b=1):
        o = {k: torch.randn(b, *f.shape, device=args.device) for k, f in inp.items()}
        return o

    def chunk(policy, scale=None):
        def run():
            if scale is not None:
                cfg.guidance.scale = scale
            policy.reset()
            policy.select_action(obs())
        return run

    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {args.device}, "
          f"image {args.image_size}px x{args.cameras if args.image_size else 0}, down_dims {args.down_dims}, "
          f"{args.inference_steps} DDIM steps, inputs {sorted(inp)}, {args.obs_steps} observation step(s)")
    t = timed({"plain": chunk(plain), "single": chunk(ours, 1.0), "guided": chunk(ours, 5.0)}, args.repeats)
    t_plain, t_single, t_guided = t["plain"], t["single"], t["guided"]
    print("\n== action chunk latency (select_action on a fresh queue, median) ==")
    print(f"plain LeRobot diffusion      {t_plain * 1e3:8.1f} ms")
    print(f"prefpi w=1 (one branch)      {t_single * 1e3:8.1f} ms   x{t_single / t_plain:.2f} vs plain")
    print(f"prefpi w=5 (batched CFG)     {t_guided * 1e3:8.1f} ms   x{t_guided / t_single:.2f} vs unguided "
          f"(goal <= 1.3)")

    # --- training step on the same batch --------------------------------------------------
    b = args.batch_size
    batch = {k: torch.randn(b, args.obs_steps, *f.shape, device=args.device) for k, f in inp.items()}
    batch["action"] = torch.randn(b, 16, 7, device=args.device)
    batch["action_is_pad"] = torch.zeros(b, 16, dtype=torch.bool, device=args.device)
    batch["task"] = ["[cfg] pick the cube" if i % 3 else "pick the cube" for i in range(b)]

    def step_fn(policy):
        policy.train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-5)

        def run():
            torch.manual_seed(1)
            loss, _ = policy.forward(dict(batch))
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            opt.step()
            opt.zero_grad()
        return run

    def driver_step_fn(policy, reference):
        """The steering driver's step as the main job's recipe runs it: the loss, the reference penalty (one pass
        of the frozen starting policy, weight 10), AdamW, the EMA of the weights."""
        policy.train()
        params = [p for p in policy.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-5)
        penalty, ema = ReferencePenalty(policy, reference), WeightEMA(params, 0.995)

        def run():
            torch.manual_seed(1)
            loss, _ = policy.forward(dict(batch))
            loss = loss + 10.0 * penalty(batch)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            opt.zero_grad()
            ema.update()
        return run

    reference = PrefPIPolicy(cfg).to(args.device).eval().requires_grad_(False)
    driver = PrefPIPolicy(cfg).to(args.device)
    s = timed({"plain": step_fn(plain), "ours": step_fn(ours), "driver": driver_step_fn(driver, reference)},
              args.repeats)
    s_plain, s_ours, s_driver = s["plain"], s["ours"], s["driver"]
    print(f"\n== training step, batch {b} (forward+backward+AdamW, median) ==")
    print(f"plain LeRobot diffusion      {s_plain * 1e3:8.1f} ms")
    print(f"prefpi (two branches)        {s_ours * 1e3:8.1f} ms   x{s_ours / s_plain:.3f} vs plain (goal <= 1.05)")
    print(f"driver fine-tune step        {s_driver * 1e3:8.1f} ms   x{s_driver / s_plain:.3f} vs plain "
          f"(+ the reference penalty's pass of pi_0, the EMA)")
    n_plain = sum(p.numel() for p in plain.parameters())
    n_ours = sum(p.numel() for p in ours.parameters())
    print(f"\nparameters: plain {n_plain:,}  prefpi {n_ours:,}  (+{n_ours - n_plain:,})")


if __name__ == "__main__":
    main()
