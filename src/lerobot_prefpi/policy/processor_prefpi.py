"""`make_prefpi_pre_post_processors`: the backbone's own LeRobot processor pipelines.

The preference condition travels in the ``task`` string (which LeRobot's pipelines keep as
complementary data), so the diffusion backbone needs no extra step: its pipeline (rename, add
batch dim, device, normalise / unnormalise) is LeRobot's default one, built from the backbone
config. Flow backbones (pi0 / pi0.5 / SmolVLA) use their own tokenizer pipelines; see
``backbones/flow.py`` for how the ``[cfg]`` prompt reaches the tokenizer.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig


def make_prefpi_pre_post_processors(
    config: PrefPIConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Pre/post-processors for a PrefPI policy: those of its backbone, with PrefPI's additions."""
    config.sync_backbone()
    if config.is_flow:
        from lerobot_prefpi.policy.backbones.flow import make_flow_pre_post_processors

        return make_flow_pre_post_processors(config, dataset_stats=dataset_stats, dataset_meta=dataset_meta)
    return make_pre_post_processors(config.backbone, dataset_stats=dataset_stats, dataset_meta=dataset_meta)
