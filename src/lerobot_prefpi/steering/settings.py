"""The steering driver's settings groups, one dataclass each (``--train.*``, ``--dpo.*``, ``--weights.*``).

Settings only: the code that uses them lives in ``train.py`` (the fine-tune), ``dpo.py`` (the DPO baseline),
``weights.py`` (the learned guidance weights) and ``methods.py`` (which fine-tune a method runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from lerobot_prefpi.policy.configuration_prefpi import PAPER_FINETUNE
from lerobot_prefpi.policy.guidance_weights import GuidanceWeightsConfig

PEFT_CHOICES = ("auto", "paper", "none")
REFERENCE_CHOICES = ("start", "previous")
INIT_CHOICES = ("previous", "start")
ANCHOR = -1  # the iteration key of --train.anchor_dataset's episodes



@dataclass
class TrainSettings:
    """Fine-tune settings per iteration (defaults: the paper's)."""

    steps: int = PAPER_FINETUNE.steps  # optimizer steps per iteration (paper: 3000)
    batch_size: int = PAPER_FINETUNE.batch_size  # samples per step (paper: 12)
    lr: float = PAPER_FINETUNE.lr  # AdamW learning rate, constant after the warmup (paper: 5e-5)
    betas: tuple[float, float] = PAPER_FINETUNE.betas  # AdamW betas (paper: 0.9 0.95)
    eps: float = 1e-8  # AdamW epsilon
    weight_decay: float = PAPER_FINETUNE.weight_decay  # AdamW weight decay (paper: 1e-10)
    warmup_steps: int = PAPER_FINETUNE.warmup_steps  # linear lr warmup [steps] (paper: 20)
    grad_clip_norm: float = PAPER_FINETUNE.grad_clip_norm  # gradient-norm clip; 0 = none (paper: 1.0)
    # exponential moving average of the trained weights, deployed as pi_{k+1}: shadow <- d shadow + (1-d) w
    # after each step, starting from pi_k's weights; 0 = off (the last step's weights)
    ema_decay: float = 0.0
    # diffusion backbone: weight of a penalty keeping the fine-tune near the starting policy pi_0 (prefpi: both
    # branches; ifbc, dpo: their one), the mean squared difference of their noise predictions on the batch's
    # frames (same noise and timesteps; DPOK's bound on the KL between the two denoising processes); 0 = off
    reference_weight: float = 0.0
    # with reference_weight > 0: that penalty's weight on the [cfg] branch's samples (D+), the unconditional
    # branch's staying reference_weight; None = reference_weight for both. With the state gate's
    # gate_off_scale = 0 the [cfg] branch acts only where the gate guides, so it can be held less
    reference_cond_weight: float | None = None
    # the policy that penalty holds the fine-tune to: start = pi_0 (every iteration) | previous = pi_k (a trust
    # region per iteration: the shift may compound over iterations, the drift too)
    reference: str = "start"
    # with reference_weight > 0: hold only the training frames whose own observation.state[reference_state_dim]
    # is above this, in the dataset's units (e.g. the gripper opening: the approach and the release held, the
    # carry, gripper closed on the object, free); None = every frame
    reference_state_above: float | None = None
    reference_state_dim: int = -1  # the observation.state entry --train.reference_state_above reads (-1 = last)
    # with reference_state_above: also hold the frames up to this many seconds before that entry next rises above
    # it (for the gripper: the descent and the release), so that only the lift and the transport are free
    reference_hold_before_s: float = 0.0
    # with reference_weight > 0: hold only the training samples whose diffusion timestep is at least this fraction
    # of the noise schedule (the noisy ones, which set a chunk's coarse shape); below it both branches train free,
    # so the fine structure the late sampling steps refine comes from each branch's own data (D_acc, D+) rather
    # than one branch's from pi_0's; 0 = every timestep
    reference_noise_above: float = 0.0
    # with reference_weight > 0 and --weights.learned: hold each training frame by 1 - max_d m(s, d), the learned
    # guidance weights of that iteration (the frames where the preference lives train free, the rest is held)
    reference_learned: bool = False
    # the weights each fine-tune starts from: previous = pi_k (the paper's warm start) | start = pi_0 every
    # iteration (pi_{k+1} is one fine-tune of the starting policy on D_acc and D+: the data compound, the weights'
    # drift does not)
    init: str = "previous"
    # prefpi, diffusion backbone: weight of an L1 penalty on the two branches' difference on every training
    # frame, mean |eps_cond - eps_uncond| (the term guidance multiplies; the unconditional side held fixed),
    # meant to keep the branches apart only where the preferred data pull them apart; 0 = off. On the WidowX
    # sim it shrank the difference everywhere rather than confining it (docs/benchmarks.md)
    branch_difference_weight: float = 0.0
    num_workers: int = 0  # DataLoader worker processes
    # items read from the datasets kept in memory up to this many MiB (frames are drawn many times; 0 = none)
    cache_mb: int = 2048
    seed: int = 0  # sampling and training seed
    log_freq: int = 50  # progress-bar loss update every this many steps
    # auto: the paper's LoRA preset for pi0 / pi05 backbones, a full fine-tune otherwise | paper | none
    peft: str = "auto"
    bf16: bool = True  # with the LoRA preset: PaliGemma + expert weights in bfloat16 (LeRobot's dtype=bfloat16)
    gradient_checkpointing: bool = False  # pi0 / pi05: recompute activations in the backward pass (less memory)
    # a local LeRobot dataset dir (e.g. the base policy's demonstrations) whose episodes join D_acc in the
    # unconditional branch of every prefpi fine-tune: an anchor to the data the base was trained on
    anchor_dataset: str | None = None

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"`train.{name}` must be >= 1, got {getattr(self, name)}.")
        if self.lr <= 0:
            raise ValueError(f"`train.lr` must be > 0, got {self.lr}.")
        for name in ("warmup_steps", "num_workers", "cache_mb"):
            if getattr(self, name) < 0:
                raise ValueError(f"`train.{name}` must be >= 0, got {getattr(self, name)}.")
        if not (0.0 <= self.ema_decay < 1.0):
            raise ValueError(f"`train.ema_decay` must be in [0, 1) (0 = off), got {self.ema_decay}.")
        if self.reference_weight < 0:
            raise ValueError(f"`train.reference_weight` must be >= 0 (0 = off), got {self.reference_weight}.")
        if self.reference_cond_weight is not None:
            if not (math.isfinite(self.reference_cond_weight) and self.reference_cond_weight >= 0):
                raise ValueError(f"`train.reference_cond_weight` must be a finite number >= 0 (or None = "
                                 f"train.reference_weight), got {self.reference_cond_weight}.")
            if self.reference_weight <= 0:
                raise ValueError(f"`train.reference_cond_weight` weighs the reference penalty on the [cfg] branch; it "
                                 f"needs `train.reference_weight` > 0 (the unconditional branch's), got "
                                 f"{self.reference_weight}.")
        if not (isinstance(self.reference_noise_above, (int, float)) and 0.0 <= self.reference_noise_above < 1.0):
            raise ValueError(f"`train.reference_noise_above` must be a fraction of the noise schedule in [0, 1) "
                             f"(0 = every timestep held), got {self.reference_noise_above!r}.")
        if self.reference_noise_above > 0 and self.reference_weight <= 0:
            raise ValueError(f"`train.reference_noise_above` chooses the timesteps the reference penalty holds; it "
                             f"needs `train.reference_weight` > 0, got {self.reference_weight}.")
        if not (math.isfinite(self.branch_difference_weight) and self.branch_difference_weight >= 0):
            raise ValueError(f"`train.branch_difference_weight` must be a finite number >= 0 (0 = off), "
                             f"got {self.branch_difference_weight}.")
        if not isinstance(self.reference_learned, bool):
            raise ValueError(f"`train.reference_learned` must be true or false, got {self.reference_learned!r}.")
        if self.reference_learned and self.reference_weight <= 0:
            raise ValueError(f"`train.reference_learned` weighs the reference penalty's frames; it needs "
                             f"`train.reference_weight` > 0, got {self.reference_weight}.")
        if self.reference_learned and self.reference_state_above is not None:
            raise ValueError("`train.reference_learned` and `train.reference_state_above` both choose the frames the "
                             "reference penalty holds; give one.")
        if self.reference_state_above is None and self.reference_hold_before_s != 0:
            raise ValueError(f"`train.reference_hold_before_s` extends the frames `train.reference_state_above` holds; "
                             f"set that too, or leave it 0 (got {self.reference_hold_before_s}).")
        if self.reference_state_above is not None:
            if not math.isfinite(self.reference_state_above):
                raise ValueError(f"`train.reference_state_above` must be a finite number (or None = every frame), "
                                 f"got {self.reference_state_above}.")
            if not (math.isfinite(self.reference_hold_before_s) and self.reference_hold_before_s >= 0):
                raise ValueError(f"`train.reference_hold_before_s` must be a finite number >= 0 [s], "
                                 f"got {self.reference_hold_before_s}.")
            if self.reference_weight <= 0:
                raise ValueError(f"`train.reference_state_above` chooses the frames the reference penalty holds; it "
                                 f"needs `train.reference_weight` > 0, got {self.reference_weight}.")
        if self.init not in INIT_CHOICES:
            raise ValueError(f"`train.init` must be one of {INIT_CHOICES}, got {self.init!r}.")
        if self.reference not in REFERENCE_CHOICES:
            raise ValueError(f"`train.reference` must be one of {REFERENCE_CHOICES}, got {self.reference!r}.")
        if self.peft not in PEFT_CHOICES:
            raise ValueError(f"`train.peft` must be one of {PEFT_CHOICES}, got {self.peft!r}.")
        if self.anchor_dataset is not None and not (Path(self.anchor_dataset) / "meta" / "info.json").is_file():
            raise ValueError(f"`train.anchor_dataset` must be a local LeRobot dataset dir (with meta/info.json), "
                             f"got {self.anchor_dataset!r}, which has none.")


@dataclass
class DPOSettings:
    beta: float = 1.0  # DPO inverse temperature
    kappa: float = 0.02  # cap on the unpreferred term
    penalty: float = 1.0  # λ of the SmoothL1 penalty beyond the cap
    negative_buffer_size: int = 50  # FIFO capacity of the lowest-ranked rollouts [episodes]
    ema_decay: float = 0.995  # EMA of the fine-tuned weights (the deployed policy)

    def __post_init__(self) -> None:
        if self.beta <= 0 or self.kappa < 0 or self.penalty < 0:
            raise ValueError(f"dpo: beta must be > 0 and kappa, penalty >= 0; got {self.beta}, {self.kappa}, {self.penalty}.")
        if not (0.0 <= self.ema_decay < 1.0):
            raise ValueError(f"`dpo.ema_decay` must be in [0, 1), got {self.ema_decay}.")
        if self.negative_buffer_size < 1:
            raise ValueError(f"`dpo.negative_buffer_size` must be >= 1, got {self.negative_buffer_size}.")



@dataclass
class WeightsSettings:
    """How the driver fits the guidance weights (``--weights.*``; ``policy/guidance_weights.py`` says what each
    step does).

    Attributes:
        learned: fit and deploy them each iteration (PrefPI, diffusion backbone); false = w everywhere.
        hidden_dim: the regressor's trunk width.
        null_draws: random subsets of the successful rollouts (D+'s size) D+'s difference is calibrated against.
        z_cap: a frame's evidence counts up to this.
        ratio_low / ratio_high: D+'s regional evidence over the largest null draw's at which m starts rising
            from 0 / reaches 1.
        steps / lr / weight_decay: the regressor's trunk fit (AdamW on batches of 1024 frames).
        ridge: the heads' ridge penalty, per frame of their set.
        region_ridge: the regional evidence's ridge penalty, per frame (how far it pools).
        gain_margin: a dimension's global gate is 1 once D+'s overall evidence there lies this fraction above the
            most extreme null draw's (0 at the null's).
        seed: the null draws' and the fit's seed (iteration k uses seed + k).
    """

    learned: bool = False  # fit the where-to-guide weights m(s, d) each iteration and deploy w(s, d) = 1 + (w - 1) m
    hidden_dim: int = 8  # regressor trunk width (small: the evidence compares like states, not one state)
    null_draws: int = 16  # null subsets of D_acc with D+'s size
    z_cap: float = 3.0  # a frame's evidence counts up to this
    ratio_low: float = 1.5  # m = 0 up to this ratio of D+'s regional evidence to the largest null draw's ...
    ratio_high: float = 2.5  # ... and 1 from this one
    steps: int = 800  # the regressor's trunk: AdamW steps on batches of 1024 frames
    lr: float = 3e-3  # ... learning rate
    weight_decay: float = 1e-4  # ... weight decay
    ridge: float = 0.01  # the heads' ridge penalty per frame (their smoothness over the trunk's features)
    region_ridge: float = 0.1  # the regional evidence's ridge penalty per frame (how far it pools)
    gain_margin: float = 0.25  # a dimension counts fully once its overall evidence is this far above the null's largest
    seed: int = 0  # null draws and fit (iteration k: seed + k)

    def __post_init__(self) -> None:
        if not isinstance(self.learned, bool):
            raise ValueError(f"`weights.learned` must be true or false, got {self.learned!r}.")
        for name in ("hidden_dim", "null_draws", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`weights.{name}` must be an integer >= 1, got {value!r}.")
        for name in ("lr", "ridge", "region_ridge", "gain_margin"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"`weights.{name}` must be a finite number > 0, got {value!r}.")
        if not (isinstance(self.weight_decay, (int, float)) and math.isfinite(self.weight_decay)
                and self.weight_decay >= 0):
            raise ValueError(f"`weights.weight_decay` must be a finite number >= 0, got {self.weight_decay!r}.")
        # the shared fields' own checks, with the field names the driver takes
        try:
            GuidanceWeightsConfig(feature_dim=1, action_dim=1, null_draws=self.null_draws, z_cap=self.z_cap,
                                  ratio_low=self.ratio_low, ratio_high=self.ratio_high)
        except ValueError as e:
            raise ValueError(str(e).replace("guidance_weights.", "weights.")) from None
