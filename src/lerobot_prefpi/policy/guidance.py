"""Classifier-free guidance as small objects, one guider per combination rule, with its well-known variants.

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
How a chunk is sampled apart from the combination (the join hold across chunks) is the sampler's
(``policy/sampler.py``), not a guider's.

Variants (``--policy.guidance.type=``), one guider each, the combination formulas taken from diffusers'
``diffusers.guiders`` (pinned in pyproject: its API is marked experimental), not re-derived:

- ``cfg`` (:class:`CFGGuider`): the formula above (Ho & Salimans 2022, "Classifier-Free Diffusion Guidance").
- ``apg`` (:class:`APGGuider`): adaptive projected guidance (Sadat et al. 2024, "Eliminating Oversaturation and
  Artifacts of High Guidance Scales in Diffusion Models"): the guidance term ``pred_cond -
  pred_uncond`` is capped to an L2 norm (``norm_threshold``, per sample over the action chunk) and
  its component parallel to ``pred_cond`` is scaled by ``eta``; optional reverse ``momentum``.
  ``diffusers.guiders.adaptive_projected_guidance.normalized_guidance``.
- ``cfg_zero_star`` (:class:`CFGZeroStarGuider`): CFG-Zero* (Fan et al. 2025): the unconditional prediction is
  rescaled by its projection coefficient onto the conditional one before guiding, and the first
  ``zero_init_steps`` steps predict zero. ``diffusers.guiders.classifier_free_zero_star_guidance``.

A step whose effective ``w`` is 1 (or 0) needs one branch only: :meth:`ClassifierFreeGuidance.branches` tells
the caller, which then skips the other network pass (``cfg``/``apg``; CFG-Zero*'s rescale needs
both). The two branches are batched: callers stack ``[uncond; cond]`` along the batch dimension
(``2B``), run the network once, and hand the ``(2B, ...)`` output to :meth:`combine_batched`.

The guiders share one base, :class:`ClassifierFreeGuidance` (as diffusers' guiders share ``BaseGuidance``): the
interval and schedule, the guidance weights (an :class:`EntryWeights`), which branches a step needs, and
``combine`` / ``combine_batched``. A subclass overrides its rule, ``_rule(pred_uncond, pred_cond, w)``, and where
needed the hooks ``needs_both``, ``zero_step`` and ``restart``. :func:`make_guider` builds the guider registered
for a config's type (``@guides(ConfigClass)``):

    guider = make_guider(APGConfig(scale=5.0))  # an APGGuider
    pred = guider.combine_batched(unet_out, step, num_steps)  # unet_out = net([uncond; cond]), (2B, ...)
"""

from __future__ import annotations

import abc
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
# CFGConfig fields an older version had that moved, same name, to another section of the policy config (and of the
# driver's settings): a saved config or a resumed run's settings that hold one in guidance read as holding it there
MOVED_GUIDANCE_FIELDS = {"join_hold": "sampler"}


def move_guidance_fields(saved: dict) -> dict:
    """``saved`` (a policy config, or the driver's settings, as a dict) with the guidance fields that moved
    (``MOVED_GUIDANCE_FIELDS``) in their new section, where that section does not set them itself."""
    guidance = saved.get("guidance")
    if not isinstance(guidance, dict) or not set(guidance) & set(MOVED_GUIDANCE_FIELDS):
        return saved
    out = dict(saved)
    out["guidance"] = {k: v for k, v in guidance.items() if k not in MOVED_GUIDANCE_FIELDS}
    for name, section in MOVED_GUIDANCE_FIELDS.items():
        if name in guidance:
            out[section] = {name: guidance[name], **(out.get(section) or {})}
    return out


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
    """

    scale: float = 5.0  # w >= 0: 0 = unconditional, 1 = conditional, > 1 extrapolates (paper: 5)
    start: float = 0.0  # guidance applies from this fraction of the denoising steps (0 = first)
    stop: float = 1.0  # ... up to this fraction; outside [start, stop) the conditional branch alone
    schedule: str = "constant"  # w over [start, stop): constant | linear_decay | cosine_decay | linear_rise
    enabled: bool = True  # false: the conditional branch alone (= scale 1)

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


@dataclass(frozen=True)
class EntryWeights:
    """One chunk's where-to-guide weights: m (B, D) in [0, 1] per sample and action dimension, or None (every
    entry at the full w); ``guided_any`` / ``guided_all``: whether some entry has m > 0 / every entry m = 1 (read
    once per chunk, so the steps do not synchronise with the device to ask)."""

    m: Tensor | None = None
    guided_any: bool = True
    guided_all: bool = True

    @classmethod
    def of(cls, weights: Tensor | None) -> EntryWeights:
        """``weights`` (B, D), clamped to [0, 1]; None: no weights."""
        if weights is None:
            return cls()
        if weights.ndim != 2:
            raise ValueError(f"guidance weights must be (batch, action_dim), got shape {tuple(weights.shape)}.")
        m = weights.clamp(0.0, 1.0)
        return cls(m, bool((m > 0).any()), bool((m == 1).all()))

    def apply(self, guided: Tensor, left_out: Tensor) -> Tensor:
        """``left_out + m (guided - left_out)`` over the prediction (B, ..., D); ``guided`` itself without weights."""
        m = self.m
        if m is None:
            return guided
        if m.shape[0] != guided.shape[0] or m.shape[1] != guided.shape[-1]:
            raise ValueError(f"the guidance weights have shape {tuple(m.shape)}, the prediction {tuple(guided.shape)}: "
                             f"they need one weight per sample and action dimension.")
        if self.guided_all:
            return guided
        m = m.to(guided.device, guided.dtype).view(m.shape[0], *(1,) * (guided.ndim - 2), m.shape[1])
        return left_out + m * (guided - left_out)


class ClassifierFreeGuidance(abc.ABC):
    """The shared base of the guiders: combines the conditional and unconditional denoiser outputs of one sampling
    trajectory by a rule (:meth:`_rule`, one subclass per guidance type), with what every rule shares: the
    interval and schedule of w (:meth:`effective_scale`), the where-to-guide weights (:meth:`weigh`), which
    branches a step needs (:meth:`branches`) and the batched call (:meth:`combine_batched`).

    Args:
        config: a :class:`GuidanceConfig` choice (read at every call, so changing ``config.scale`` on a loaded
            policy takes effect at the next action chunk). Build a guider with :func:`make_guider`, which picks
            the subclass for the config's type.

    Calls come step by step, ``step = 0 .. num_steps - 1``; per-trajectory state (APG's momentum) restarts at
    step 0.
    """

    # True: the rule reads both branches at every w != 1, w = 0 included (CFG-Zero*'s rescale of pred_uncond
    # reads pred_cond); False: w = 0 is the unconditional branch alone
    needs_both: bool = False

    def __init__(self, config: GuidanceConfig):
        self.config = config
        self.weights = EntryWeights()
        self.restart()

    @abc.abstractmethod
    def _rule(self, pred_uncond: Tensor, pred_cond: Tensor, scale: float) -> Tensor:
        """The guided prediction (B, ...) from both branches' (B, ...) at a w that is not 1 (nor 0 unless
        :attr:`needs_both`)."""

    def zero_step(self, step: int) -> bool:
        """Whether this step predicts zero whatever the branches say (CFG-Zero*'s first steps)."""
        return False

    def restart(self) -> None:
        """A new trajectory begins: per-trajectory state is dropped (none here)."""

    def observe(self) -> None:
        """A new chunk begins: the previous chunk's guidance weights are forgotten (:meth:`weigh` gives this
        chunk's), as ``weigh(None)``."""
        self.weigh(None)

    def weigh(self, weights: Tensor | None) -> None:
        """This chunk's where-to-guide weights m, (B, D) in [0, 1] per sample and action dimension (the learned
        guidance weights, ``policy/guidance_weights.py``): each entry is sampled with ``w(s, d) = 1 + (w - 1) m``
        (m = 0: the conditional branch alone). None: no weights (every entry at w)."""
        self.weights = EntryWeights.of(weights)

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
        if self.zero_step(step):  # the guided entries predict zero, the others (m < 1) take the conditional branch
            return False, True
        scale = self.effective_scale(step, num_steps)
        weights = self.weights
        scales = [scale] if weights.guided_any else []  # the w of each group of entries in the batch
        if not weights.guided_all:
            scales.append(1.0)  # the entries weighted below 1 mix in the conditional branch (w = 1)
        if self.needs_both and weights.guided_any and scale != 1.0:
            return True, True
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
            self.restart()
        if not self.weights.guided_any:
            return pred_cond  # nobody guided: the conditional branch alone (branches() asked for it only)
        return self.weights.apply(self._guided(pred_uncond, pred_cond, step, num_steps), pred_cond)

    def combine_batched(self, pred: Tensor, step: int, num_steps: int) -> Tensor:
        """``pred`` is ``[uncond; cond]`` stacked on dim 0, shape (2B, ...); returns (B, ...)."""
        pred_uncond, pred_cond = pred.chunk(2, dim=0)
        return self.combine(pred_uncond, pred_cond, step, num_steps)

    def _guided(self, pred_uncond: Tensor | None, pred_cond: Tensor | None, step: int, num_steps: int) -> Tensor:
        """Every entry at this step's w: zero on a zero step, a branch alone at w = 1 (and w = 0), else the rule."""
        if self.zero_step(step):
            return torch.zeros_like(pred_cond)
        scale = self.effective_scale(step, num_steps)
        if scale == 1.0:
            return pred_cond
        if scale == 0.0 and not self.needs_both:
            return pred_uncond
        return self._rule(pred_uncond, pred_cond, scale)


# The guider of each guidance config type (exactly that type), filled by @guides; make_guider reads it.
GUIDERS: dict[type[GuidanceConfig], type[ClassifierFreeGuidance]] = {}


def guides(config_cls: type[GuidanceConfig]):
    """Class decorator: the decorated guider is the one :func:`make_guider` builds for ``config_cls``."""

    def register(guider_cls: type[ClassifierFreeGuidance]) -> type[ClassifierFreeGuidance]:
        GUIDERS[config_cls] = guider_cls
        return guider_cls

    return register


def make_guider(config: GuidanceConfig) -> ClassifierFreeGuidance:
    """The guider for ``config``'s type (``cfg``: :class:`CFGGuider`, ``apg``: :class:`APGGuider`,
    ``cfg_zero_star``: :class:`CFGZeroStarGuider`)."""
    guider_cls = GUIDERS.get(type(config))
    if guider_cls is None:
        raise ValueError(f"no guider for the guidance config {type(config).__name__}; the guiders known are for "
                         f"{sorted(c.__name__ for c in GUIDERS)}. Register one with @guides({type(config).__name__}) "
                         f"on a ClassifierFreeGuidance subclass.")
    return guider_cls(config)


@guides(CFGConfig)
class CFGGuider(ClassifierFreeGuidance):
    """``pred_uncond + w (pred_cond - pred_uncond)`` (Ho & Salimans 2022)."""

    def _rule(self, pred_uncond: Tensor, pred_cond: Tensor, scale: float) -> Tensor:
        return pred_uncond + scale * (pred_cond - pred_uncond)


@guides(APGConfig)
class APGGuider(ClassifierFreeGuidance):
    """Adaptive projected guidance (Sadat et al. 2024): diffusers'
    ``guiders.adaptive_projected_guidance.normalized_guidance``, with its ``MomentumBuffer`` per trajectory."""

    config: APGConfig

    def restart(self) -> None:
        self._momentum = None  # the MomentumBuffer, made at the trajectory's first guided step

    def _rule(self, pred_uncond: Tensor, pred_cond: Tensor, scale: float) -> Tensor:
        from diffusers.guiders.adaptive_projected_guidance import MomentumBuffer, normalized_guidance

        cfg = self.config
        if cfg.momentum is not None and self._momentum is None:
            self._momentum = MomentumBuffer(cfg.momentum)
        return normalized_guidance(pred_cond, pred_uncond, scale, self._momentum, cfg.eta, cfg.norm_threshold,
                                   use_original_formulation=False)


@guides(CFGZeroStarConfig)
class CFGZeroStarGuider(CFGGuider):
    """CFG-Zero* (Fan et al. 2025): ``pred_uncond`` rescaled by diffusers'
    ``guiders.classifier_free_zero_star_guidance.cfg_zero_star_scale`` (its projection coefficient onto
    ``pred_cond``, per sample) before the CFG formula; the first ``zero_init_steps`` steps predict zero."""

    config: CFGZeroStarConfig
    needs_both = True  # the rescale reads pred_cond, at w = 0 too

    def zero_step(self, step: int) -> bool:
        cfg = self.config
        return cfg.enabled and step < cfg.zero_init_steps

    def _rule(self, pred_uncond: Tensor, pred_cond: Tensor, scale: float) -> Tensor:
        from diffusers.guiders.classifier_free_zero_star_guidance import cfg_zero_star_scale

        alpha = cfg_zero_star_scale(pred_cond.flatten(1), pred_uncond.flatten(1))
        return super()._rule(pred_uncond * alpha.view(-1, *(1,) * (pred_cond.ndim - 1)), pred_cond, scale)
