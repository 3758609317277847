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

And one knob over the robot's state, per sample of the batch: the **state gate** (``gate_dim``,
``gate_below``) guides only the samples whose observed ``observation.state[gate_dim]`` is below
``gate_below`` when the chunk is sampled; the others use ``gate_off_scale`` at every step (default 1:
the conditional prediction alone; 0: the unconditional one). The threshold is in the policy's
normalised input units (what the model sees; the steering driver's ``--guidance_gate_below`` takes
the robot's units and converts it with the policy's own preprocessor). On the WidowX sim with the
gripper opening as the entry: guidance only while the fingers are closed, i.e. while carrying
(docs/experiments.md). And one over the action's dimensions: ``unguided_dims`` leaves
those entries of the action out of guidance at every step, with ``gate_off_scale``'s w (e.g. a
gripper command taken from one branch while the arm's joints are guided). And one over two observed
points: the **near zone** (``near_dims``, ``near_within``) leaves out of guidance, with ``gate_off_scale``'s
w, the samples whose two points — the first and the second half of ``near_dims``, entries of
``near_feature`` (default ``observation.environment_state``) — are within ``near_within`` of each other
(Euclidean, in the units ``near_units`` converts the normalised entries to; the driver's
``--guidance_near_within`` writes them from the policy's preprocessor, in the robot's units). On the WidowX
sim with the cube's and the plate's x, y (``[0, 1, 7, 8]``): no guidance over the plate, for the place.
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
REMOVED_GUIDANCE_FIELDS = {"smooth_degree": None, "smooth_from": 0.0, "carry_after_stop": False}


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
        gate_dim: the entry of ``observation.state`` the state gate reads (negative: from the end);
            None = no gate (every sample guided).
        gate_below: with ``gate_dim``: a sample is guided only while that entry, in the policy's
            normalised input units, is below this; the others use ``gate_off_scale``.
        gate_off_scale: with the gate: the w, >= 0, of the samples it leaves out, at every step
            (1 = the conditional branch alone, 0 = the unconditional one; the interval and schedule
            apply to the guided samples only; also the w of ``unguided_dims``). Without either it has no
            effect; the policy's and the driver's configs refuse it then.
        unguided_dims: action dimensions (the prediction's last axis) left out of guidance at every
            step and for every sample: they take ``gate_off_scale``'s w (default 1: the conditional
            branch). None = every dimension guided.
        near_feature: the observation feature the near zone reads (default the environment state).
        near_dims: 2k entries of ``near_feature``: the first k one point, the last k another (e.g. the
            WidowX's cube x, y and plate x, y: ``[0, 1, 7, 8]``); None = no near zone.
        near_within: with ``near_dims``: a sample whose two points are closer than this is left out of
            guidance (``gate_off_scale``'s w), whatever the state gate says.
        near_units: per entry of ``near_dims``, ``[scale, offset]`` taking the normalised entry to the
            unit ``near_within`` is in (``x = scale * n + offset``); None = the normalised units.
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
    gate_dim: int | None = None  # guide only samples whose observation.state[gate_dim] ...
    gate_below: float | None = None  # ... is below this (normalised units); the others: gate_off_scale
    gate_off_scale: float = 1.0  # w of the samples the gate leaves out (1 = conditional, 0 = unconditional)
    unguided_dims: list[int] | None = None  # action dims left out of guidance (they take gate_off_scale's w)
    near_feature: str = "observation.environment_state"  # the near zone reads this observation ...
    near_dims: list[int] | None = None  # ... 2k entries: two points; samples whose points are ...
    near_within: float | None = None  # ... closer than this are left out of guidance (gate_off_scale's w)
    near_units: list[list[float]] | None = None  # per near_dims entry [scale, offset] to near_within's unit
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
        if (self.gate_dim is None) != (self.gate_below is None):
            raise ValueError("`guidance.gate_dim` and `guidance.gate_below` go together (the state gate), got "
                             f"gate_dim={self.gate_dim!r}, gate_below={self.gate_below!r}.")
        if self.gate_dim is not None and (isinstance(self.gate_dim, bool) or not isinstance(self.gate_dim, int)):
            raise ValueError(f"`guidance.gate_dim` must be an integer index into observation.state, got {self.gate_dim!r}.")
        if self.gate_below is not None and not (isinstance(self.gate_below, (int, float)) and math.isfinite(self.gate_below)):
            raise ValueError(f"`guidance.gate_below` must be a finite number, got {self.gate_below!r}.")
        off = self.gate_off_scale
        if isinstance(off, bool) or not isinstance(off, (int, float)) or not math.isfinite(off) or off < 0:
            raise ValueError(f"`guidance.gate_off_scale` must be a finite number >= 0 (1 = the conditional branch, "
                             f"0 = the unconditional one), got {off!r}.")
        dims = self.unguided_dims
        if dims is not None and (not isinstance(dims, (list, tuple)) or not dims
                                 or any(isinstance(d, bool) or not isinstance(d, int) for d in dims)
                                 or len(set(dims)) != len(dims)):
            raise ValueError(f"`guidance.unguided_dims` must be a non-empty list of distinct action indices (or null), "
                             f"got {dims!r}.")
        self._check_near()
        hold = self.join_hold
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise ValueError(f"`guidance.join_hold` must be a number of chunk entries >= 0 (0 = off; 1 = the join "
                             f"itself), got {hold!r}.")

    def _check_near(self) -> None:
        dims, within, units = self.near_dims, self.near_within, self.near_units
        if (dims is None) != (within is None):
            raise ValueError("`guidance.near_dims` and `guidance.near_within` go together (the near zone), got "
                             f"near_dims={dims!r}, near_within={within!r}.")
        if dims is None:
            if units is not None:
                raise ValueError(f"`guidance.near_units` converts `guidance.near_dims`' entries; set near_dims / "
                                 f"near_within too, or leave it null (got {units!r}).")
            return
        check_near_zone(dims, within, self.near_feature, "guidance.near_dims", "guidance.near_within")
        if units is not None and (not isinstance(units, (list, tuple)) or len(units) != len(dims) or any(
                not isinstance(u, (list, tuple)) or len(u) != 2 or any(
                    isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in u)
                for u in units)):
            raise ValueError(f"`guidance.near_units` must hold one [scale, offset] pair of finite numbers per entry of "
                             f"guidance.near_dims ({len(dims)}), got {units!r}.")


def check_near_zone(dims, within, feature: str, dims_field: str, within_field: str, unit: str = "") -> None:
    """The near zone's two points and distance, as the policy's config and the driver's take them: ``dims``
    an even-length list of indices into ``feature``, ``within`` a finite distance > 0 (``unit`` says in what)."""
    if (not isinstance(dims, (list, tuple)) or not dims or len(dims) % 2
            or any(isinstance(d, bool) or not isinstance(d, int) for d in dims)):
        raise ValueError(f"`{dims_field}` must be an even-length list of indices into {feature} (the first half one "
                         f"point, the second another, e.g. [0, 1, 7, 8]: the WidowX's cube and plate x, y), got {dims!r}.")
    if isinstance(within, bool) or not isinstance(within, (int, float)) or not math.isfinite(within) or within <= 0:
        raise ValueError(f"`{within_field}` must be a finite distance > 0{unit}, got {within!r}.")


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
        self._gate: Tensor | None = None  # (B,) bool: the state gate of the chunk being sampled
        self._gate_any = self._gate_all = True  # whether any / all of its samples are guided (read once, in observe)
        self._weights: Tensor | None = None  # (B, D) in [0, 1]: this chunk's where-to-guide weights (weigh), gate folded in

    def observe(self, state: Tensor | None, batch: dict[str, Tensor] | None = None) -> Tensor | None:
        """Read the state gate from this chunk's ``observation.state`` (normalised), (B, D) or (B, T, D)
        (the last step is the current one), and the near zone from ``batch[near_feature]`` (the same
        shapes); returns the (B,) bool mask (True = guided), None without either."""
        cfg = self.config
        self._gate, self._gate_any, self._gate_all, self._weights = None, True, True, None
        gate = None
        if getattr(cfg, "gate_dim", None) is not None:
            if state is None:
                raise ValueError("`guidance.gate_dim` reads observation.state, which this policy's batch does not have; "
                                 "unset guidance.gate_dim / gate_below.")
            current = state[:, -1] if state.ndim == 3 else state  # (B, D)
            d = current.shape[-1]
            if not -d <= cfg.gate_dim < d:
                raise ValueError(f"`guidance.gate_dim` must index observation.state (size {d}), got {cfg.gate_dim}.")
            gate = current[:, cfg.gate_dim] < cfg.gate_below
        if getattr(cfg, "near_dims", None) is not None:
            far = ~self._near(batch)
            gate = far if gate is None else gate & far
        if gate is None:
            return None
        self._gate = gate
        self._gate_any, self._gate_all = bool(gate.any()), bool(gate.all())
        return gate

    def _near(self, batch: dict[str, Tensor] | None) -> Tensor:
        """(B,) bool: the samples whose two ``near_dims`` points are within ``near_within``."""
        cfg = self.config
        value = None if batch is None else batch.get(cfg.near_feature)
        if value is None:
            raise ValueError(f"`guidance.near_dims` reads {cfg.near_feature}, which this policy's batch does not have "
                             f"(it has: {sorted(batch or {})}); set guidance.near_feature or unset near_dims / near_within.")
        current = value[:, -1] if value.ndim == 3 else value  # (B, D)
        d = current.shape[-1]
        if not all(-d <= i < d for i in cfg.near_dims):
            raise ValueError(f"`guidance.near_dims` must index {cfg.near_feature} (size {d}), got {cfg.near_dims}.")
        x = current[:, list(cfg.near_dims)].float()  # (B, 2k)
        if cfg.near_units is not None:
            units = torch.tensor(cfg.near_units, dtype=x.dtype, device=x.device)  # (2k, 2)
            x = x * units[:, 0] + units[:, 1]
        k = x.shape[-1] // 2
        return torch.linalg.vector_norm(x[:, :k] - x[:, k:], dim=-1) < cfg.near_within

    def weigh(self, weights: Tensor | None) -> None:
        """This chunk's where-to-guide weights m, (B, D) in [0, 1] per sample and action dimension (the learned
        guidance weights, ``policy/guidance_weights.py``): each entry is sampled with ``off + m (w - off)``,
        ``off`` = ``gate_off_scale`` (default 1: ``w(s, d) = 1 + (w - 1) m``). The state gate, the near zone
        (read by :meth:`observe` before) and ``unguided_dims`` set their entries' m to 0. None: no weights."""
        if weights is None:
            self._weights = None
            if self._gate is not None:
                self._gate_any, self._gate_all = bool(self._gate.any()), bool(self._gate.all())
            return
        if weights.ndim != 2:
            raise ValueError(f"guidance weights must be (batch, action_dim), got shape {tuple(weights.shape)}.")
        m = weights.clamp(0.0, 1.0)
        if self._gate is not None:
            if self._gate.shape[0] != m.shape[0]:
                raise ValueError(f"the state gate was read for a batch of {self._gate.shape[0]}, the guidance weights "
                                 f"have {m.shape[0]}.")
            m = m * self._gate.to(m.device, m.dtype)[:, None]
        dims = self._unguided_dims()
        if dims:
            if not all(-m.shape[1] <= d < m.shape[1] for d in dims):
                raise ValueError(f"`guidance.unguided_dims` must index the action (size {m.shape[1]}), got {dims}.")
            m = m.clone()
            m[:, dims] = 0
        self._weights = m
        self._gate_any, self._gate_all = bool((m > 0).any()), bool((m == 1).all())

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
        if self._zero_step(step):  # the guided samples predict zero; one (cheap) pass keeps callers simple
            left_out = not self._gate_all or (self._weights is None and bool(self._unguided_dims()))
            return left_out and self._off_scale() != 1.0, True
        scale = self.effective_scale(step, num_steps)
        guided_any = self._gate_any
        scales = [scale] if guided_any else []  # the w of each group of samples in the batch
        if self._weights is not None:  # unguided_dims are folded into the weights
            if not self._gate_all:
                scales.append(self._off_scale())  # the entries weighted below 1 mix in gate_off_scale's w
        elif not self._gate_all or (guided_any and self._unguided_dims()):
            scales.append(self._off_scale())  # the samples the gate leaves out, the dims unguided_dims does
        if isinstance(self.config, CFGZeroStarConfig) and guided_any and scale != 1.0:
            return True, True  # the rescale of pred_uncond needs pred_cond even at w = 0
        return any(s != 1.0 for s in scales), any(s != 0.0 for s in scales)

    def uses(self, num_steps: int) -> tuple[bool, bool]:
        """Whether any of ``num_steps`` steps needs the (uncond, cond) branch."""
        per_step = [self.branches(k, num_steps) for k in range(num_steps)]
        return any(u for u, _ in per_step), any(c for _, c in per_step)

    def combine(self, pred_uncond: Tensor | None, pred_cond: Tensor | None, step: int, num_steps: int) -> Tensor:
        """The guided prediction, (B, ...), from the two branches' (B, ...) predictions.

        A branch that :meth:`branches` said is not needed may be None (it is not read). With a state
        gate (:meth:`observe`), the samples it leaves out get ``gate_off_scale``'s mix of the two
        (``pred_cond`` at its default 1); so do the action dimensions ``unguided_dims`` names.
        """
        if step == 0:
            self._momentum = None  # APG's momentum restarts with each trajectory
        gate, dims = self._gate, self._unguided_dims()
        if gate is None and not dims and self._weights is None:
            return self._combine(pred_uncond, pred_cond, step, num_steps)
        off = self._off_scale()
        left_out = pred_cond if off == 1.0 else pred_uncond if off == 0.0 else pred_uncond + off * (pred_cond - pred_uncond)
        if not self._gate_any:
            return left_out  # nobody guided (branches() asked for what gate_off_scale needs)
        guided = self._combine(pred_uncond, pred_cond, step, num_steps)
        if self._weights is not None:
            return self._weighted(guided, left_out)
        if not self._gate_all:
            if gate.shape[0] != guided.shape[0]:
                raise ValueError(f"the state gate was read for a batch of {gate.shape[0]}, the prediction has "
                                 f"{guided.shape[0]}: call observe() with the batch being sampled.")
            guided = torch.where(gate.to(guided.device).view(-1, *(1,) * (guided.ndim - 1)), guided, left_out)
        if dims:
            size = guided.shape[-1]
            if not all(-size <= d < size for d in dims):
                raise ValueError(f"`guidance.unguided_dims` must index the action (size {size}), got {dims}.")
            guided = guided.clone()  # it may be pred_cond itself
            guided[..., dims] = left_out[..., dims]
        return guided

    def _weighted(self, guided: Tensor, left_out: Tensor) -> Tensor:
        """``left_out + m (guided - left_out)`` with this chunk's weights m (B, D) over the prediction (B, ..., D)."""
        m = self._weights
        if m.shape[0] != guided.shape[0] or m.shape[1] != guided.shape[-1]:
            raise ValueError(f"the guidance weights have shape {tuple(m.shape)}, the prediction {tuple(guided.shape)}: "
                             f"they need one weight per sample and action dimension.")
        if self._gate_all:
            return guided
        m = m.to(guided.device, guided.dtype).view(m.shape[0], *(1,) * (guided.ndim - 2), m.shape[1])
        return left_out + m * (guided - left_out)

    def _unguided_dims(self) -> list[int]:
        dims = getattr(self.config, "unguided_dims", None)
        return list(dims) if dims and self.config.enabled else []

    def _off_scale(self) -> float:
        """w of the samples the state gate leaves out and of ``unguided_dims`` (1 with guidance disabled, as
        for everyone)."""
        cfg = self.config
        return float(getattr(cfg, "gate_off_scale", 1.0)) if cfg.enabled else 1.0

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
