"""Classifier-free guidance as one small reusable object, with its well-known variants.

    pred = pred_uncond + w (pred_cond - pred_uncond)                       (type "cfg", the paper's)

applied to the denoiser output at every sampling step: the noise ``epsilon`` for DDPM/DDIM
(diffusion backbone), the velocity for flow matching (pi0 / pi0.5 / SmolVLA backbones).
``w = 0`` is the unconditional policy, ``w = 1`` the preference-conditioned one (the imitator of
the preferred data), ``w > 1`` extrapolates towards the preference.

Every variant has the same three knobs over the sampling trajectory (step ``i`` of ``n``,
progress ``p = i / n``, 0 = the first, pure-noise step):

- the **interval** ``[start, stop)``: guidance applies only there; outside it the conditional
  prediction is used alone (``w = 1``), as in diffusers and Kynkäänniemi et al. 2024, "Applying
  Guidance in a Limited Interval Improves Sample and Distribution Quality in Diffusion Models";
- the **schedule** of ``w`` over the interval (``f = (p - start) / (stop - start)``):
  ``constant`` = w; ``linear_decay`` = 1 + (w - 1)(1 - f); ``cosine_decay`` =
  1 + (w - 1)(1 + cos(pi f)) / 2; ``linear_rise`` = 1 + (w - 1) f (Wang et al. 2024, "Analysis of
  Classifier-Free Guidance Weight Schedulers");
- ``enabled``: False samples the conditional branch alone at every step (same as ``w = 1``).

And one over the state and the action's dimensions, per sample of the batch: the learned **guidance weights**
m(s, d) in [0, 1] (``PrefPIConfig.guidance_weights``, ``policy/guidance_weights.py``, diffusion backbone), handed to
:meth:`ClassifierFreeGuidance.weigh` once per chunk: each entry is sampled with ``w(s, d) = 1 + (w - 1) m``.
And one across action chunks, the **join hold** (``join_hold``, diffusion backbone): each new chunk's first entries
are held to the previous chunk's plan for the same time steps (inpainting in the predicted clean chunk, at every
denoising step), so whatever guidance does to one chunk, the next one starts where it left off.

Variants (``--policy.guidance.type=``), the combination formulas taken from diffusers'
``diffusers.guiders`` (pinned in pyproject: its API is marked experimental), not re-derived:

- ``cfg``: the formula above (Ho & Salimans 2022, "Classifier-Free Diffusion Guidance").
- ``apg``: adaptive projected guidance (Sadat et al. 2024, "Eliminating Oversaturation and
  Artifacts of High Guidance Scales in Diffusion Models"): the guidance term ``pred_cond -
  pred_uncond`` is capped to an L2 norm (``norm_threshold``, per sample over the action chunk) and
  its component parallel to ``pred_cond`` is scaled by ``eta``; optional reverse ``momentum``.
  ``diffusers.guiders.adaptive_projected_guidance.normalized_guidance``.
- ``cfg_zero_star``: CFG-Zero* (Fan et al. 2025): the unconditional prediction is rescaled by its
  projection coefficient onto the conditional one before guiding, and the first
  ``zero_init_steps`` steps predict zero. ``diffusers.guiders.classifier_free_zero_star_guidance``.

A step whose effective ``w`` is 1 (or 0) needs one branch only: :meth:`ClassifierFreeGuidance.branches` tells
the caller, which then skips the other network pass (``cfg``/``apg``; CFG-Zero*'s rescale needs
both). The two branches are batched: callers stack ``[uncond; cond]`` along the batch dimension
(``2B``), run the network once, and hand the ``(2B, ...)`` output to :meth:`combine_batched`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import draccus
import torch
from torch import Tensor

SCHEDULES = ("constant", "linear_decay", "cosine_decay", "linear_rise")
# CFGConfig fields an older version had, with their defaults there (measured without a gain, removed): a saved
# config or a resumed run's settings that hold one of them at that default read as without it
# (the state gate, the near zone, unguided_dims and gate_off_scale: hand-set regions, replaced by the learned guidance
# weights, policy/guidance_weights.py)
REMOVED_GUIDANCE_FIELDS = {"smooth_degree": None, "smooth_from": 0.0, "carry_after_stop": False,
                           "gate_dim": None, "gate_below": None, "gate_off_scale": 1.0, "unguided_dims": None,
                           "near_feature": "observation.environment_state", "near_dims": None, "near_within": None,
                           "near_units": None}


class GuidanceConfig(draccus.ChoiceRegistry):
    """Choice registry of guidance variants: ``--policy.guidance.type=cfg|apg|cfg_zero_star``.

    Configs saved before the registry existed (no ``type``) load as ``cfg``.
    """

    @classmethod
    def default_choice_name(cls) -> str | None:
        return "cfg"


@GuidanceConfig.register_subclass("cfg")
@dataclass
class CFGConfig(GuidanceConfig):
    """Classifier-free guidance settings (shared by every variant).

    Attributes:
        scale: w >= 0. 0 = unconditional branch only, 1 = conditional branch only.
        start: fraction of the sampling trajectory (0 = first, pure-noise step) where guidance
            starts being applied, in [0, 1).
        stop: fraction where it stops, in (start, 1]. Outside [start, stop) the conditional
            branch alone is used.
        schedule: how w varies over [start, stop): one of ``SCHEDULES`` (module docstring).
        enabled: False samples the conditional branch alone at every step (same as scale = 1).
        join_hold: diffusion backbone, ``select_action``: the first this many entries of each new action chunk
            are held to what the previous chunk planned for the same time steps, with weights falling linearly
            from 1 (entry 0: the action just executed) to ``1 / join_hold``, in the predicted clean chunk at
            every denoising step (inpainting, as in real-time chunking); so guidance cannot make consecutive
            chunks jump where they meet. 0 = off (LeRobot's sampling). Not a combination of the branches: it
            applies whatever the type and w.
    """

    scale: float = 5.0  # w >= 0: 0 = unconditional, 1 = conditional, > 1 extrapolates (paper: 5)
    start: float = 0.0  # guidance applies from this fraction of the denoising steps (0 = first)
    stop: float = 1.0  # ... up to this fraction; outside [start, stop) the conditional branch alone
    schedule: str = "constant"  # w over [start, stop): constant | linear_decay | cosine_decay | linear_rise
    enabled: bool = True  # false: the conditional branch alone (= scale 1)
    join_hold: int = 0  # diffusion: hold a new chunk's first join_hold entries to the previous chunk's plan; 0 = off

    def __post_init__(self) -> None:
        if isinstance(self.scale, bool) or not isinstance(self.scale, (int, float)) or not math.isfinite(self.scale):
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
        if self.schedule not in SCHEDULES:
            raise ValueError(f"`guidance.schedule` must be one of {SCHEDULES}, got {self.schedule!r}.")
        hold = self.join_hold
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise ValueError(f"`guidance.join_hold` must be a number of chunk entries >= 0 (0 = off; 1 = the join "
                             f"itself), got {hold!r}.")


@GuidanceConfig.register_subclass("apg")
@dataclass
class APGConfig(CFGConfig):
    """Adaptive projected guidance (diffusers' ``AdaptiveProjectedGuidance`` parameters).

    Attributes:
        norm_threshold: cap on the L2 norm of the guidance term per sample (over the whole action
            chunk); 0 = no cap (diffusers: ``adaptive_projected_guidance_rescale``).
        eta: weight of the guidance term's component parallel to the conditional prediction
            (0 = drop it, the paper's choice; 1 = keep it: APG is then CFG with a norm cap).
        momentum: reverse momentum over the steps (the paper uses -0.5); None = off
            (diffusers: ``adaptive_projected_guidance_momentum``).
    """

    norm_threshold: float = 1.0  # cap on the guidance term's L2 norm per sample; 0 = no cap
    eta: float = 0.0  # weight of its part parallel to the conditional prediction (0 = drop it)
    momentum: float | None = None  # reverse momentum over the steps (paper: -0.5); null = off

    def __post_init__(self) -> None:
        super().__post_init__()
        if not math.isfinite(self.norm_threshold) or self.norm_threshold < 0:
            raise ValueError(f"`guidance.norm_threshold` must be >= 0 (0 = no cap), got {self.norm_threshold}.")
        if not math.isfinite(self.eta) or self.eta < 0:
            raise ValueError(f"`guidance.eta` must be a finite number >= 0, got {self.eta}.")
        if self.momentum is not None and not (-1.0 < self.momentum < 1.0):
            raise ValueError(f"`guidance.momentum` must be in (-1, 1) or null, got {self.momentum}.")


@GuidanceConfig.register_subclass("cfg_zero_star")
@dataclass
class CFGZeroStarConfig(CFGConfig):
    """CFG-Zero* (diffusers' ``ClassifierFreeZeroStarGuidance`` parameters).

    Attributes:
        zero_init_steps: the first this many sampling steps predict zero (meant for flow
            matching's velocity; 0 = off).
    """

    zero_init_steps: int = 0  # the first this many steps predict zero (flow matching); 0 = off

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.zero_init_steps < 0:
            raise ValueError(f"`guidance.zero_init_steps` must be >= 0, got {self.zero_init_steps}.")


class ClassifierFreeGuidance:
    """Combines the conditional and unconditional denoiser outputs of one sampling trajectory.

    Args:
        config: a :class:`GuidanceConfig` choice (read at every call, so changing
            ``config.scale`` on a loaded policy takes effect at the next action chunk).

    Calls come step by step, ``step = 0 .. num_steps - 1``; APG's momentum restarts at step 0.
    """

    def __init__(self, config: GuidanceConfig):
        self.config = config
        self._momentum = None
        self._weights: Tensor | None = None  # (B, D) in [0, 1]: this chunk's where-to-guide weights (weigh)
        self._guided_any = self._guided_all = True  # whether any entry of the chunk is guided / all at the full w

    def observe(self, state: Tensor | None = None, batch: dict[str, Tensor] | None = None) -> None:
        """A new chunk begins: the previous chunk's guidance weights are forgotten (:meth:`weigh` gives this
        chunk's). The chunk's observation (``observation.state``, the batch) is not read."""
        self._weights, self._guided_any, self._guided_all = None, True, True

    def weigh(self, weights: Tensor | None) -> None:
        """This chunk's where-to-guide weights m, (B, D) in [0, 1] per sample and action dimension (the learned
        guidance weights, ``policy/guidance_weights.py``): each entry is sampled with ``w(s, d) = 1 + (w - 1) m``
        (m = 0: the conditional branch alone). None: no weights (every entry at w)."""
        if weights is None:
            self._weights, self._guided_any, self._guided_all = None, True, True
            return
        if weights.ndim != 2:
            raise ValueError(f"guidance weights must be (batch, action_dim), got shape {tuple(weights.shape)}.")
        m = weights.clamp(0.0, 1.0)
        self._weights = m
        self._guided_any, self._guided_all = bool((m > 0).any()), bool((m == 1).all())

    def effective_scale(self, step: int, num_steps: int) -> float:
        """w at this step: the scale on its schedule inside [start, stop), else 1."""
        cfg = self.config
        progress = step / num_steps
        if not cfg.enabled or not (cfg.start <= progress < cfg.stop):
            return 1.0
        w = float(cfg.scale)
        f = (progress - cfg.start) / (cfg.stop - cfg.start)  # in [0, 1)
        if cfg.schedule == "linear_decay":
            return 1.0 + (w - 1.0) * (1.0 - f)
        if cfg.schedule == "cosine_decay":
            return 1.0 + (w - 1.0) * 0.5 * (1.0 + math.cos(math.pi * f))
        if cfg.schedule == "linear_rise":
            return 1.0 + (w - 1.0) * f
        return w

    def branches(self, step: int, num_steps: int) -> tuple[bool, bool]:
        """Which branches this step needs: (uncond, cond)."""
        if self._zero_step(step):  # the guided entries predict zero, the others (m < 1) take the conditional branch
            return False, True
        scale = self.effective_scale(step, num_steps)
        scales = [scale] if self._guided_any else []  # the w of each group of entries in the batch
        if not self._guided_all:
            scales.append(1.0)  # the entries weighted below 1 mix in the conditional branch (w = 1)
        if isinstance(self.config, CFGZeroStarConfig) and self._guided_any and scale != 1.0:
            return True, True  # the rescale of pred_uncond needs pred_cond even at w = 0
        return any(s != 1.0 for s in scales), any(s != 0.0 for s in scales)

    def uses(self, num_steps: int) -> tuple[bool, bool]:
        """Whether any of ``num_steps`` steps needs the (uncond, cond) branch."""
        per_step = [self.branches(k, num_steps) for k in range(num_steps)]
        return any(u for u, _ in per_step), any(c for _, c in per_step)

    def combine(self, pred_uncond: Tensor | None, pred_cond: Tensor | None, step: int, num_steps: int) -> Tensor:
        """The guided prediction, (B, ...), from the two branches' (B, ...) predictions.

        A branch that :meth:`branches` said is not needed may be None (it is not read). With guidance weights
        (:meth:`weigh`), each entry is ``pred_cond + m (guided - pred_cond)``.
        """
        if step == 0:
            self._momentum = None  # APG's momentum restarts with each trajectory
        if self._weights is None:
            return self._combine(pred_uncond, pred_cond, step, num_steps)
        if not self._guided_any:
            return pred_cond  # nobody guided: the conditional branch alone (branches() asked for it only)
        return self._weighted(self._combine(pred_uncond, pred_cond, step, num_steps), pred_cond)

    def _weighted(self, guided: Tensor, left_out: Tensor) -> Tensor:
        """``left_out + m (guided - left_out)`` with this chunk's weights m (B, D) over the prediction (B, ..., D)."""
        m = self._weights
        if m.shape[0] != guided.shape[0] or m.shape[1] != guided.shape[-1]:
            raise ValueError(f"the guidance weights have shape {tuple(m.shape)}, the prediction {tuple(guided.shape)}: "
                             f"they need one weight per sample and action dimension.")
        if self._guided_all:
            return guided
        m = m.to(guided.device, guided.dtype).view(m.shape[0], *(1,) * (guided.ndim - 2), m.shape[1])
        return left_out + m * (guided - left_out)

    def _combine(self, pred_uncond: Tensor | None, pred_cond: Tensor | None, step: int, num_steps: int) -> Tensor:
        cfg = self.config
        if self._zero_step(step):
            return torch.zeros_like(pred_cond)
        scale = self.effective_scale(step, num_steps)
        if isinstance(cfg, CFGZeroStarConfig):
            if scale == 1.0:
                return pred_cond
            from diffusers.guiders.classifier_free_zero_star_guidance import cfg_zero_star_scale

            alpha = cfg_zero_star_scale(pred_cond.flatten(1), pred_uncond.flatten(1))
            pred_uncond = pred_uncond * alpha.view(-1, *(1,) * (pred_cond.ndim - 1))
            return pred_uncond + scale * (pred_cond - pred_uncond)
        if scale == 1.0:
            return pred_cond
        if scale == 0.0:
            return pred_uncond
        if isinstance(cfg, APGConfig):
            from diffusers.guiders.adaptive_projected_guidance import MomentumBuffer, normalized_guidance

            if cfg.momentum is not None and self._momentum is None:
                self._momentum = MomentumBuffer(cfg.momentum)
            return normalized_guidance(pred_cond, pred_uncond, scale, self._momentum, cfg.eta,
                                       cfg.norm_threshold, use_original_formulation=False)
        return pred_uncond + scale * (pred_cond - pred_uncond)

    def combine_batched(self, pred: Tensor, step: int, num_steps: int) -> Tensor:
        """``pred`` is ``[uncond; cond]`` stacked on dim 0, shape (2B, ...); returns (B, ...)."""
        pred_uncond, pred_cond = pred.chunk(2, dim=0)
        return self.combine(pred_uncond, pred_cond, step, num_steps)

    def _zero_step(self, step: int) -> bool:
        cfg = self.config
        return isinstance(cfg, CFGZeroStarConfig) and cfg.enabled and step < cfg.zero_init_steps
