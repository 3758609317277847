"""Classifier-free guidance as one small reusable object.

    pred = pred_uncond + scale * (pred_cond - pred_uncond)

applied to the denoiser output at every sampling step: the noise ``epsilon`` for DDPM/DDIM
(diffusion backbone), the velocity for flow matching (pi0 / pi0.5 / SmolVLA backbones).
``scale = 0`` is the unconditional policy, ``scale = 1`` the preference-conditioned one (the
imitator of the preferred data), ``scale > 1`` extrapolates towards the preference.

Provenance: Ho & Salimans, "Classifier-Free Diffusion Guidance" (2022); the object shape
(scale + active window given as fractions of the sampling trajectory, skipping the redundant
branch) follows diffusers' ``ClassifierFreeGuidance`` (``src/diffusers/guiders``). Outside the
window the conditional prediction is used alone, as in diffusers.

The two branches are batched: callers stack ``[uncond; cond]`` along the batch dimension
(``2B``), run the network once, and hand the ``(2B, ...)`` output to :meth:`combine`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class GuidanceConfig:
    """Classifier-free guidance settings.

    Attributes:
        scale: w >= 0. 0 = unconditional branch only, 1 = conditional branch only.
        start: fraction of the sampling trajectory (0 = first, pure-noise step) where guidance
            starts being applied, in [0, 1).
        stop: fraction where it stops, in (start, 1]. Outside [start, stop) the conditional
            branch alone is used.
        enabled: False samples the conditional branch alone at every step (same as scale = 1).
    """

    scale: float = 5.0
    start: float = 0.0
    stop: float = 1.0
    enabled: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.scale, (int, float)) or not torch.isfinite(torch.tensor(float(self.scale))):
            raise ValueError(f"`guidance.scale` must be a finite number >= 0, got {self.scale!r}.")
        if self.scale < 0:
            raise ValueError(
                f"`guidance.scale` must be >= 0 (0 = unconditional, 1 = conditional, >1 = extrapolate "
                f"towards the preference), got {self.scale}."
            )
        if not (0.0 <= self.start < 1.0):
            raise ValueError(f"`guidance.start` must be in [0, 1), got {self.start}.")
        if not (self.start < self.stop <= 1.0):
            raise ValueError(f"`guidance.stop` must be in (guidance.start={self.start}, 1], got {self.stop}.")


class ClassifierFreeGuidance:
    """Combines the conditional and unconditional denoiser outputs.

    Args:
        config: the :class:`GuidanceConfig` (read at every call, so changing ``config.scale`` on a
            loaded policy takes effect immediately).
    """

    def __init__(self, config: GuidanceConfig):
        self.config = config

    def branches(self, progress: float) -> tuple[bool, bool]:
        """Which branches a step at ``progress`` (0 = first step, 1 = end) needs: (uncond, cond)."""
        scale = self.effective_scale(progress)
        return scale != 1.0, scale != 0.0

    def effective_scale(self, progress: float) -> float:
        cfg = self.config
        if not cfg.enabled or not (cfg.start <= progress < cfg.stop):
            return 1.0
        return float(cfg.scale)

    @property
    def is_batched(self) -> bool:
        """True when some step of the trajectory needs both branches (so callers build both)."""
        cfg = self.config
        return cfg.enabled and cfg.scale not in (0.0, 1.0)

    def combine(self, pred_uncond: Tensor, pred_cond: Tensor, progress: float = 0.0) -> Tensor:
        """``pred_uncond + w (pred_cond - pred_uncond)``; shapes (B, ...) each, result (B, ...)."""
        scale = self.effective_scale(progress)
        if scale == 1.0:
            return pred_cond
        if scale == 0.0:
            return pred_uncond
        return pred_uncond + scale * (pred_cond - pred_uncond)

    def combine_batched(self, pred: Tensor, progress: float = 0.0) -> Tensor:
        """``pred`` is ``[uncond; cond]`` stacked on dim 0, shape (2B, ...); returns (B, ...)."""
        pred_uncond, pred_cond = pred.chunk(2, dim=0)
        return self.combine(pred_uncond, pred_cond, progress)
