"""pi0.5 fine-tune memory: the full fine-tune vs the paper's LoRA preset, fp32 vs bf16.

Part 1, full size (LeRobot's PaliGemma gemma_2b + gemma_300m expert + SigLIP so400m), built on the
meta device (no memory, no weights): trainable parameters, and the bytes of the weights, the
gradients and AdamW's two moments (torch keeps them in the parameter's dtype), plus an estimate of
the activations kept for the backward pass per sample (Korthikanti et al. 2022, "Reducing
Activation Recomputation in Large Transformer Models": s·h·(34 + 5·a·s/h) bytes per layer in 16-bit
for a sequence of s tokens, width h, a heads; doubled in fp32; with gradient checkpointing only each
layer's input, 2·s·h bytes in 16-bit).

Part 2, measured on this CPU: one fine-tune step (forward, backward, AdamW) of the tiny and the
~170 M "small" pi0.5 of benchmarks/bench_flow_guidance.py, each setting in a fresh process: median
step time and the process's peak resident memory.

    .venv/bin/python benchmarks/bench_peft_memory.py            # both parts
    .venv/bin/python benchmarks/bench_peft_memory.py --part 1
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
GB = 1024**3
SETTINGS = {"full fp32": dict(lora=False, bf16=False), "full bf16": dict(lora=False, bf16=True),
            "preset fp32": dict(lora=True, bf16=False), "preset bf16": dict(lora=True, bf16=True)}


def full_size_model(lora: bool, bf16: bool):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    from lerobot_prefpi.policy.backbones.flow import GuidedPI05Model
    from lerobot_prefpi.policy.guidance import CFGConfig, make_guider
    from lerobot_prefpi.policy.lora import paper_lora_config

    config = PI05Config(device="cpu", dtype="float32",
                        input_features={"observation.images.base": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
                                        "observation.state": PolicyFeature(FeatureType.STATE, (8,))},
                        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))})
    with torch.device("meta"):
        model = GuidedPI05Model(config, guidance=make_guider(CFGConfig()))
        if bf16:
            model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
        if lora:
            from peft import get_peft_model

            for p in model.parameters():
                p.requires_grad_(False)
            model = get_peft_model(model, paper_lora_config("pi05"))
    return model


def activation_bytes(bf16: bool, checkpointing: bool, images: int = 3, text: int = 200, chunk: int = 50) -> float:
    """Per sample: SigLIP over each image, the Gemma-2B prefix, the expert over the action chunk."""
    towers = [  # (layers, tokens, width, heads)
        (27, 256, 1152, 16) for _ in range(images)] + [(18, 256 * images + text, 2048, 8), (18, chunk, 1024, 8)]
    per = 0.0
    for layers, s, h, a in towers:
        full = s * h * (34 + 5 * a * s / h)
        per += layers * (2 * s * h if checkpointing else full)
    return per * (1 if bf16 else 2)


def part1() -> list[dict]:
    from lerobot_prefpi.policy.lora import count_parameters

    rows = []
    for name, s in SETTINGS.items():
        model = full_size_model(**s)
        weights = sum(p.numel() * p.element_size() for n, p in model.named_parameters() if ".original_module." not in n)
        train = [p for p in model.parameters() if p.requires_grad]
        grads = sum(p.numel() * p.element_size() for p in train)
        count = count_parameters(model)
        rows.append({"setting": name, "trainable": count.trainable, "total": count.total, "weights_gb": weights / GB,
                     "grads_gb": grads / GB, "adam_gb": 2 * grads / GB,
                     "act_per_sample_gb": activation_bytes(s["bf16"], False) / GB,
                     "act_per_sample_ckpt_gb": activation_bytes(s["bf16"], True) / GB})
    print("== full-size pi0.5 (meta device), bytes in GiB; activations per sample (3 cameras, 200 prompt tokens, "
          "chunk 50), at batch 12 in brackets ==")
    print(f"{'setting':12s} {'trainable':>15s} {'weights':>8s} {'grads':>7s} {'AdamW':>7s} {'sum':>7s} "
          f"{'act/sample (x12)':>18s} {'ckpt (x12)':>14s}")
    for r in rows:
        static = r["weights_gb"] + r["grads_gb"] + r["adam_gb"]
        print(f"{r['setting']:12s} {r['trainable']:>15,d} {r['weights_gb']:8.2f} {r['grads_gb']:7.2f} "
              f"{r['adam_gb']:7.2f} "
              f"{static:7.2f} {r['act_per_sample_gb']:7.2f} ({12 * r['act_per_sample_gb']:6.1f}) "
              f"{r['act_per_sample_ckpt_gb']:5.2f} ({12 * r['act_per_sample_ckpt_gb']:5.1f})")
    return rows


def one_setting(size: str, lora: bool, bf16: bool, batch: int, steps: int) -> dict:
    """(in a fresh process) median fine-tune step time [s] and peak RSS [GiB] of one setting."""
    import tempfile

    from bench_flow_guidance import build
    from lerobot_prefpi.policy.backbones.tiny_vla import build_tiny_tokenizer
    from lerobot_prefpi.policy.lora import apply_paper_lora, count_parameters

    torch.set_num_threads(2)
    policy, _, obs, _ = build(size, build_tiny_tokenizer(Path(tempfile.mkdtemp()) / "tok"), batch)
    chunk, action_dim = policy.config.backbone.chunk_size, 7
    model = apply_paper_lora(policy, bf16=bf16) if lora else policy
    if bf16 and not lora:
        policy.backbone.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    model.train()
    batch_in = {**obs, "action": torch.rand(batch, chunk, action_dim), "task": ["pick up the cube"] * batch,
                "action_is_pad": torch.zeros(batch, chunk, dtype=torch.bool)}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        loss, _ = model(batch_in)
        loss.backward()
        opt.step()
        opt.zero_grad()
        times.append(time.perf_counter() - t0)
    return {"size": size, "lora": lora, "bf16": bf16, "batch": batch, "params": count_parameters(model).total,
            "trainable": count_parameters(model).trainable, "step_s": statistics.median(times[1:] or times),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GB}


def part2(batch: int, steps: int) -> list[dict]:
    rows = []
    for size in ("tiny", "small"):
        for name, s in SETTINGS.items():
            code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                    "from bench_peft_memory import one_setting; "
                    f"print('RESULT', json.dumps(one_setting({size!r}, {s['lora']}, {s['bf16']}, {batch}, {steps})))")
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            row = json.loads(out.split("RESULT", 1)[1])
            row["setting"] = name
            rows.append(row)
            print(f"{size:6s} {name:12s} params {row['params']:>12,d} trainable {row['trainable']:>12,d} "
                  f"step {row['step_s']:7.3f} s  peak RSS {row['peak_rss_gb']:5.2f} GiB", flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", type=int, choices=(1, 2), default=None)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--out", type=Path, default=Path("outputs/bench_peft_memory.json"))
    args = p.parse_args()
    result = {}
    if args.part in (None, 1):
        result["full_size"] = part1()
    if args.part in (None, 2):
        print(f"== one fine-tune step on this CPU (batch {args.batch}, median of {args.steps - 1}), "
              "a fresh process each ==")
        result["measured"] = part2(args.batch, args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
