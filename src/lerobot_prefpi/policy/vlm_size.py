"""`VLMSizeConfig`: explicit sizes for the PaliGemma VLM + action expert of pi0 / pi0.5.

LeRobot 0.6.1 builds pi0 / pi0.5 from two named Gemma variants (``gemma_2b`` for the VLM,
``gemma_300m`` for the action expert) and a fixed SigLIP-so400m vision tower; no config field
makes them smaller, and ``paligemma_variant="gemma_300m"`` does not build (the vision projection
is hard-coded to 2048 wide). ``PrefPIConfig.vlm_size`` builds the *same LeRobot classes* with
these sizes instead — a debug / CPU-test model in the spirit of openpi's ``"dummy"`` Gemma
variant. ``None`` (the default) keeps LeRobot's sizes.

    lerobot-train --policy.type=prefpi --policy.backbone.type=pi05 --policy.vlm_size={} \
        --policy.tokenizer_name=/path/to/tiny_tokenizer ...         # the defaults below

Plain module (no torch): imported by the configuration module, which must stay cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

# LeRobot's joint VLM/expert attention reshapes to `8 * head_dim` and both towers share one KV
# head (modeling_pi05.compute_layer_complete), so these are fixed.
NUM_HEADS = 8
NUM_KV_HEADS = 1


@dataclass
class VLMSizeConfig:
    """Sizes of the Gemma VLM, the Gemma action expert and the SigLIP vision tower.

    Full-size values (LeRobot's ``gemma_2b`` / ``gemma_300m`` / SigLIP so400m) in brackets.
    Both Gemma towers have 8 attention heads and 1 KV head, and share ``depth`` and
    ``head_dim`` (LeRobot runs them as one joint attention). The vocabulary stays PaliGemma's
    257,152 entries, so checkpoints keep their embedding shapes.

    Attributes:
        width: VLM hidden size [2048].
        mlp_dim: VLM MLP size [16384].
        expert_width: action-expert hidden size [1024].
        expert_mlp_dim: action-expert MLP size [4096].
        depth: layers of each Gemma tower [18].
        head_dim: attention head size of both towers [256].
        vision_width: SigLIP hidden size [1152].
        vision_mlp_dim: SigLIP MLP size [4304].
        vision_depth: SigLIP layers [27].
        vision_heads: SigLIP attention heads [16].
        patch_size: SigLIP patch size in pixels [14].
    """

    width: int = 32
    mlp_dim: int = 64
    expert_width: int = 16
    expert_mlp_dim: int = 32
    depth: int = 2
    head_dim: int = 8
    vision_width: int = 16
    vision_mlp_dim: int = 32
    vision_depth: int = 1
    vision_heads: int = 2
    patch_size: int = 8

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"`policy.vlm_size.{f.name}` must be a positive integer, got {value!r}.")
        if self.vision_width % self.vision_heads:
            raise ValueError(
                f"`policy.vlm_size.vision_width` ({self.vision_width}) must be divisible by "
                f"`policy.vlm_size.vision_heads` ({self.vision_heads})."
            )
