"""Guided vs unguided action-chunk latency of a small pi0.5 (LeRobot's architecture), on CPU.

Three ways to sample one chunk, measured side by side (interleaved, same weights, same noise):

  unguided   w = 1: one prompt, LeRobot's own sampling (one prefix pass, one expert call per step)
  guided     w = 5: PrefPI's batched guidance (one 2B prefix pass with the images encoded once,
             one 2B expert call per step)
  two-pass   w = 5 the naive way: two LeRobot prefix passes, two expert calls per step

    .venv/bin/python benchmarks/bench_flow_guidance.py                      # tiny (test) size
    .venv/bin/python benchmarks/bench_flow_guidance.py --size small --reps 10
    .venv/bin/python benchmarks/bench_flow_guidance.py --threads 2 --batch 4

Random weights, no Hub access (a local tiny tokenizer). Sizes: ``tiny`` is the test model
(``VLMSizeConfig()``: width 32, 2 layers); ``small`` is 8x wider and 4 layers deep with the
paper's chunk (50 actions, 10 flow steps) and a 200-token prompt, closer to the real cost
structure (prefix pass vs. expert steps). Full-size timings need a GPU (see docs/flow_backbones.md).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.common import flow_matching
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi.policy.backbones import flow
from lerobot_prefpi.policy.backbones.tiny_vla import build_tiny_tokenizer, tiny_prefpi_config
from lerobot_prefpi.policy.condition_prompt import branch_keys
from lerobot_prefpi.policy.guidance import CFGConfig, ClassifierFreeGuidance
from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors
from lerobot_prefpi.policy.vlm_size import VLMSizeConfig

SIZES = {
    "tiny": dict(vlm=VLMSizeConfig(), image=32, chunk=4, steps=3, tokens=48),
    "small": dict(vlm=VLMSizeConfig(width=256, mlp_dim=1024, expert_width=128, expert_mlp_dim=512, depth=4,
                                    head_dim=32, vision_width=128, vision_mlp_dim=512, vision_depth=2,
                                    vision_heads=4, patch_size=8),
                  image=64, chunk=50, steps=10, tokens=200),
}


def build(size: str, tokenizer_dir: Path, batch: int):
    s = SIZES[size]
    inp = {"observation.state": PolicyFeature(FeatureType.STATE, (8,)),
           "observation.images.cam": PolicyFeature(FeatureType.VISUAL, (3, s["image"], s["image"]))}
    out = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    cfg = tiny_prefpi_config("pi05", tokenizer_dir=tokenizer_dir, vlm_size=s["vlm"], input_features=inp,
                             output_features=out, guidance=CFGConfig(scale=5.0),
                             backbone_overrides=dict(image_resolution=(s["image"], s["image"]), chunk_size=s["chunk"],
                                                     n_action_steps=s["chunk"], num_inference_steps=s["steps"],
                                                     tokenizer_max_length=s["tokens"]))
    policy = PrefPIPolicy(cfg).eval()
    with flow.sized_paligemma(flow.modeling_pi05, cfg.backbone, cfg.vlm_size):
        plain = PI05Policy(cfg.backbone).eval()
    plain.load_state_dict(policy.backbone.state_dict())
    stats = {"observation.state": {"q01": -torch.ones(8), "q99": torch.ones(8)},
             "action": {"q01": -torch.ones(7), "q99": torch.ones(7)}}
    pre, _ = make_prefpi_pre_post_processors(cfg, dataset_stats=stats)
    obs = pre({"observation.state": torch.rand(batch, 8) * 2 - 1,
               "observation.images.cam": torch.rand(batch, 3, s["image"], s["image"]),
               "task": ["pick up the cube"] * batch})
    noise = torch.randn(batch, s["chunk"], cfg.backbone.max_action_dim)
    return policy, plain, obs, noise


def two_pass(plain: PI05Policy, obs: dict, noise: torch.Tensor, guidance: ClassifierFreeGuidance) -> torch.Tensor:
    """Naive guidance: LeRobot's prefix pass and velocity function once per prompt, combined per step."""
    module = sys.modules[type(plain.model).__module__]
    velocities = []
    for branch in ("uncond", "cond"):
        tokens, mask = branch_keys(branch)
        captured = {}

        def capture(denoise_fn, x, num_steps, **_):
            captured["fn"] = denoise_fn  # LeRobot's velocity function for this prompt (its prefix pass ran)
            return x

        with mock.patch.object(module, "euler_integrate", capture):
            prompt = {OBS_LANGUAGE_TOKENS: obs[tokens], OBS_LANGUAGE_ATTENTION_MASK: obs[mask]}
            plain.predict_action_chunk({**obs, **prompt}, noise=noise)
        velocities.append(captured["fn"])
    n = plain.config.num_inference_steps
    v_u, v_c = velocities
    with torch.no_grad():
        return flow_matching.euler_integrate(
            lambda x, t: guidance.combine(v_u(x, t), v_c(x, t), round((1 - float(t[0])) * n), n), noise, n)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="tiny")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        policy, plain, obs, noise = build(args.size, build_tiny_tokenizer(Path(tmp) / "tok"), args.batch)
    guidance = policy.guidance

    def unguided():
        policy.config.guidance.scale = 1.0
        return policy.predict_action_chunk(obs, noise=noise)

    def guided():
        policy.config.guidance.scale = 5.0
        return policy.predict_action_chunk(obs, noise=noise)

    def naive():
        policy.config.guidance.scale = 5.0
        return two_pass(plain, obs, noise, guidance)

    modes = {"unguided (w=1)": unguided, "guided (w=5, batched)": guided, "two-pass (w=5, naive)": naive}
    times = {name: [] for name in modes}
    for rep in range(args.warmup + args.reps):
        for name, fn in modes.items():  # interleaved: drifts in machine load hit all modes alike
            t0 = time.perf_counter()
            fn()
            if rep >= args.warmup:
                times[name].append(time.perf_counter() - t0)
    # The batched and naive results agree (the tests check it to 1e-5); report the deviation.
    deviation = (guided()[..., :7] - naive()[..., :7]).abs().max().item()

    n_params = sum(p.numel() for p in policy.parameters())
    cfg = policy.config.backbone
    print(f"pi0.5 '{args.size}' ({n_params / 1e6:.1f}M params incl. the 257k-entry vocab), batch {args.batch}, "
          f"chunk {cfg.chunk_size}, {cfg.num_inference_steps} steps, {cfg.tokenizer_max_length} prompt tokens, "
          f"{args.threads} CPU thread(s), {args.reps} reps")
    base = statistics.median(times["unguided (w=1)"])
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"  {name:24s} median {1e3 * med:8.2f} ms   p10 {1e3 * sorted(ts)[len(ts) // 10]:8.2f} ms   "
              f"x{med / base:.2f} of unguided")
    print(f"  max |guided - two-pass| = {deviation:.1e}")


if __name__ == "__main__":
    main()
