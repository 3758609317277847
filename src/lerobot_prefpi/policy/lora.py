"""The paper's LoRA fine-tuning preset for the pi0 / pi0.5 backbones, through peft.

    Gemma-2B VLM     LoRA rank 16, alpha 16 on attention q/k/v/o and MLP gate/up/down
    action expert    LoRA rank 32, alpha 32 on the same projections
    fully trained    SigLIP vision tower + multi-modal projector, action in/out projections,
                     time (pi0.5) / action-time (pi0) MLPs, pi0's state projection
    frozen           everything else: embeddings, norms, pi0.5's adaRMS modulation, LM heads
    compute          bfloat16 (LeRobot's ``dtype="bfloat16"``: Gemma weights in bf16, SigLIP
                     and norms kept in fp32 by LeRobot; LoRA weights fp32, peft's default)

Provenance: openpi's LoRA Gemma variants (``gemma_2b_lora``: rank 16 / alpha 16,
``gemma_300m_lora``: rank 32 / alpha 32, LoRA on the attention and FFN einsums) and its LoRA
freeze filter (the LLM frozen except LoRA; SigLIP and the action projections trained), which
the PrefPI paper uses for pi0.5.

Use it from Python::

    from lerobot_prefpi.policy.lora import apply_paper_lora, count_parameters
    peft_policy = apply_paper_lora(policy)          # a PrefPIPolicy (or LeRobot PI0/PI05Policy)
    print(count_parameters(peft_policy))

or through LeRobot's own PEFT flag (``PrefPIPolicy`` returns this preset as its PEFT defaults;
add ``--policy.backbone.dtype=bfloat16`` for the bf16 compute)::

    lerobot-train --policy.path=... --peft.method_type=LORA ...

The counts for a full-size pi0.5 (random weights, built on the meta device)::

    python -m lerobot_prefpi.policy.lora [--backbone pi05|pi0]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from torch import nn

# LeRobot's module names (modeling_pi0 / modeling_pi05), matched anywhere below the model root.
_PROJECTIONS = r"(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
VLM_LAYERS = r"paligemma_with_expert\.paligemma\.model\.language_model\.layers\.\d+\."
EXPERT_LAYERS = r"paligemma_with_expert\.gemma_expert\.model\.layers\.\d+\."
FULLY_TRAINED = {
    "pi05": ["vision_tower", "multi_modal_projector", "action_in_proj", "action_out_proj",
             "time_mlp_in", "time_mlp_out"],
    "pi0": ["vision_tower", "multi_modal_projector", "action_in_proj", "action_out_proj", "state_proj",
            "action_time_mlp_in", "action_time_mlp_out"],
}


@dataclass(frozen=True)
class LoRASpec:
    rank: int
    alpha: int


PAPER_VLM_LORA = LoRASpec(rank=16, alpha=16)
PAPER_EXPERT_LORA = LoRASpec(rank=32, alpha=32)


@dataclass(frozen=True)
class ParamCount:
    """Parameters of a model under a PEFT preset (LoRA weights included, peft's frozen copies not)."""

    trainable: int
    total: int

    @property
    def fraction(self) -> float:
        return self.trainable / self.total

    def __str__(self) -> str:
        return f"{self.trainable:,} trainable of {self.total:,} ({100 * self.fraction:.2f}%)"


def _check_backbone(backbone_type: str) -> None:
    if backbone_type not in FULLY_TRAINED:
        raise ValueError(
            f"the paper's LoRA preset is defined for the pi0 / pi05 backbones, got {backbone_type!r}; for SmolVLA "
            "pass LeRobot's own --peft.target_modules."
        )


def paper_lora_targets(backbone_type: str = "pi05") -> dict[str, Any]:
    """``peft.LoraConfig`` keyword arguments of the preset (also LeRobot's PEFT defaults for prefpi)."""
    _check_backbone(backbone_type)
    return {
        "target_modules": rf".*({VLM_LAYERS}|{EXPERT_LAYERS}){_PROJECTIONS}",
        "r": PAPER_VLM_LORA.rank,
        "lora_alpha": PAPER_VLM_LORA.alpha,
        # peft matches these keys against the end of each module name.
        "rank_pattern": {rf"{EXPERT_LAYERS}{_PROJECTIONS}": PAPER_EXPERT_LORA.rank},
        "alpha_pattern": {rf"{EXPERT_LAYERS}{_PROJECTIONS}": PAPER_EXPERT_LORA.alpha},
        "modules_to_save": list(FULLY_TRAINED[backbone_type]),
    }


def paper_lora_config(backbone_type: str = "pi05"):
    """The preset as a ``peft.LoraConfig``."""
    from lerobot.utils.import_utils import require_package

    require_package("peft", extra="peft")
    from peft import LoraConfig

    return LoraConfig(**paper_lora_targets(backbone_type))


def _backbone_config(policy: nn.Module):
    """The LeRobot config of ``policy``'s backbone: a PrefPIPolicy's ``config.backbone``, a plain LeRobot
    PI0/PI05 policy's (or model's) ``config``."""
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig

    config = policy.config
    return config.backbone if isinstance(config, PrefPIConfig) else config


def _paligemma_with_expert(policy: nn.Module) -> nn.Module:
    for module in policy.modules():
        if hasattr(module, "to_bfloat16_for_selected_params"):
            return module
    raise ValueError(f"{type(policy).__name__} has no LeRobot PaliGemmaWithExpertModel (not a pi0/pi05 policy).")


def apply_paper_lora(policy: nn.Module, *, bf16: bool = True):
    """Freeze ``policy`` and wrap it with the paper's LoRA preset; returns the ``peft.PeftModel``.

    ``bf16`` casts the PaliGemma + expert weights with LeRobot's own
    ``to_bfloat16_for_selected_params("bfloat16")`` (what ``dtype="bfloat16"`` does at build
    time) and records ``dtype="bfloat16"`` in the backbone config, so checkpoints rebuild in bf16.
    """
    from peft import get_peft_model

    backbone_config = _backbone_config(policy)
    config = paper_lora_config(backbone_config.type)
    if bf16:
        _paligemma_with_expert(policy).to_bfloat16_for_selected_params("bfloat16")
        backbone_config.dtype = "bfloat16"
    for p in policy.parameters():
        p.requires_grad_(False)
    return get_peft_model(policy, config)


def count_parameters(model: nn.Module) -> ParamCount:
    """Trainable / total parameters (peft's frozen originals beside ``modules_to_save`` copies not counted)."""
    trainable = total = 0
    for name, p in model.named_parameters():
        if ".original_module." in name:
            continue
        total += p.numel()
        trainable += p.numel() if p.requires_grad else 0
    return ParamCount(trainable=trainable, total=total)


def full_size_report(backbone_type: str = "pi05") -> tuple[ParamCount, ParamCount]:
    """(preset, plain model) counts for a full-size LeRobot pi0 / pi0.5, built on the meta device.

    Random (meta) weights: only the shapes matter. The model is LeRobot's ``PI0Pytorch`` /
    ``PI05Pytorch`` at its default sizes (PaliGemma gemma_2b + gemma_300m expert + SigLIP so400m).
    """
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    from lerobot_prefpi.policy.backbones.flow import GuidedPI0Model, GuidedPI05Model
    from lerobot_prefpi.policy.guidance import CFGConfig, make_guider

    _check_backbone(backbone_type)
    config_cls, model_cls = (PI05Config, GuidedPI05Model) if backbone_type == "pi05" else (PI0Config, GuidedPI0Model)
    config = config_cls(
        device="cpu", dtype="bfloat16",
        input_features={"observation.images.base": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (8,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    guidance = make_guider(CFGConfig())
    with torch.device("meta"):
        model = model_cls(config, guidance=guidance)
        plain = count_parameters(model)
        for p in model.parameters():
            p.requires_grad_(False)
        from peft import get_peft_model

        peft_model = get_peft_model(model, paper_lora_config(backbone_type))
    return count_parameters(peft_model), ParamCount(trainable=plain.total, total=plain.total)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Trainable parameters of the paper's LoRA preset, full size.")
    parser.add_argument("--backbone", choices=sorted(FULLY_TRAINED), default="pi05")
    args = parser.parse_args(argv)
    preset, plain = full_size_report(args.backbone)
    print(f"{args.backbone} full size: {plain.total:,} parameters")
    print(f"paper LoRA preset (VLM r{PAPER_VLM_LORA.rank}/a{PAPER_VLM_LORA.alpha}, expert "
          f"r{PAPER_EXPERT_LORA.rank}/a{PAPER_EXPERT_LORA.alpha}, SigLIP + action/time projections trained): {preset}")


if __name__ == "__main__":
    main()
