"""Loading the starting policy, saving/loading iteration checkpoints (with processors)."""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import shutil
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors

from lerobot_prefpi.io import atomic_replace_dir
from lerobot_prefpi.policy.guidance import GuidanceConfig
from lerobot_prefpi.policy.sampler import SamplerConfig

logger = logging.getLogger(__name__)


def load_policy(path: str | Path, *, device: str | None = None, guidance: GuidanceConfig | None = None,
                sampler: SamplerConfig | None = None, condition_path: str = "embedding",
                config: PreTrainedConfig | None = None):
    """A ``PrefPIPolicy`` and its processors from a checkpoint dir.

    ``path`` may hold a ``prefpi`` checkpoint or a plain LeRobot one of a backbone type
    (``diffusion``, ``pi05``...): the latter is wrapped (same weights, new condition embedding,
    ``condition_path``). The processors (normalisation stats) are the checkpoint's own.
    ``config``: the checkpoint's config as the command line changed it (``--policy.*`` on top of
    ``--policy.path``, e.g. ``--policy.backbone.n_action_steps=5``); default: as saved.
    ``guidance`` and ``sampler`` (copies of them) replace the checkpoint's.
    """
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    path = Path(path)
    cfg = config if config is not None else read_config(path)
    if isinstance(cfg, PrefPIConfig):
        if device:
            cfg.device = device
        cfg.sync_backbone()
        with contextlib.redirect_stdout(io.StringIO()):  # LeRobot prints "Loading weights from local directory"
            policy = PrefPIPolicy.from_pretrained(path, config=cfg)
    else:
        kw = {"device": device} if device else {}
        if config is not None:  # the plain checkpoint's config with the command line's changes
            kw["backbone"] = config
        policy = PrefPIPolicy.from_backbone_pretrained(path, condition_path=condition_path, **kw)
    if guidance is not None:
        set_guidance(policy, guidance)
    if sampler is not None:
        set_sampler(policy, sampler)
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    return policy.eval(), pre, post


def set_guidance(policy, guidance: GuidanceConfig) -> None:
    """Sample with (a copy of) ``guidance`` from the next action chunk on."""
    policy.set_guidance(copy.deepcopy(guidance))


def set_sampler(policy, sampler: SamplerConfig) -> None:
    """Sample chunks with (a copy of) ``sampler``'s options from the next action chunk on."""
    policy.set_sampler(copy.deepcopy(sampler))


def save_checkpoint(policy, preprocessor, postprocessor, final_dir: Path) -> None:
    """Write ``pretrained_model/`` (config, weights, processors) atomically."""
    final_dir = Path(final_dir)
    tmp = final_dir.with_name(f".{final_dir.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    preprocessor.save_pretrained(tmp)
    postprocessor.save_pretrained(tmp)
    atomic_replace_dir(tmp, final_dir)
