"""The steering driver's settings groups, one dataclass each (``--train.*``, ``--dpo.*``, ``--weights.*``,
``--reward_model.*``, ``--dsrl.*``, ``--fdpp.*``).

Settings only: the code that uses them lives in ``train.py`` (the fine-tune), ``dpo.py`` (the DPO baseline),
``weights.py`` (the learned guidance weights), ``reward_model.py`` (the preference reward model), ``dsrl.py`` (the
DSRL baseline's noise actor), ``fdpp.py`` (the FDPP baseline's DPPO update) and ``methods.py`` (which fine-tune a
method runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot_prefpi.policy.configuration_prefpi import PAPER_FINETUNE

PEFT_CHOICES = ("auto", "paper", "none")
REFERENCE_CHOICES = ("start", "previous")
INIT_CHOICES = ("previous", "start")
# --train.* settings an older version had, with their defaults there (measured without a gain, removed): a resumed
# run whose state records one of them at that default resumes (steering/loop.py); the command line refuses them
# (reference_state_above / _dim / hold_before_s: the penalty held by the task's phases, a hand-set region replaced by
# --train.reference_learned)
REMOVED_TRAIN_SETTINGS = {"anchor_dataset": None, "branch_difference_weight": 0.0, "reference_noise_above": 0.0,
                          "reference_state_above": None, "reference_state_dim": -1, "reference_hold_before_s": 0.0}


def require_ints(group: str, obj, names: tuple[str, ...], low: int = 1) -> None:
    """Each of ``obj``'s fields ``names`` an integer >= ``low``, or a one-line error naming ``group.name``."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"`{group}.{name}` must be an integer >= {low}, got {value!r}.")


def require_numbers(group: str, obj, names: tuple[str, ...], low: float, high: float = math.inf, *,
                    low_open: bool = True, high_open: bool = False) -> None:
    """Each of ``obj``'s fields ``names`` a finite number in the interval (``low``, ``high``] (open or closed ends as
    asked; ``high`` infinite: "> low" / ">= low"), or a one-line error naming ``group.name``."""
    if math.isinf(high):
        bound = f"> {low:g}" if low_open else f">= {low:g}"
    else:
        bound = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    for name in names:
        value = getattr(obj, name)
        ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
        ok = ok and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
        if not ok:
            raise ValueError(f"`{group}.{name}` must be a finite number {bound}, got {value!r}.")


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
    # branch's staying reference_weight; None = reference_weight for both
    reference_cond_weight: float | None = None
    # the policy that penalty holds the fine-tune to: start = pi_0 (every iteration) | previous = pi_k (a trust
    # region per iteration: the shift may compound over iterations, the drift too)
    reference: str = "start"
    # with reference_weight > 0 and --weights.learned: hold each training frame by 1 - max_d m(s, d), the learned
    # guidance weights of that iteration (the frames where the preference lives train free, the rest is held)
    reference_learned: bool = False
    # the weights each fine-tune starts from: previous = pi_k (the paper's warm start) | start = pi_0 every
    # iteration (pi_{k+1} is one fine-tune of the starting policy on D_acc and D+: the data compound, the weights'
    # drift does not)
    init: str = "previous"
    num_workers: int = 0  # DataLoader worker processes
    # MiB in memory: a camera-free iteration dataset up to this size is read whole in one pass; else items once read
    cache_mb: int = 2048
    seed: int = 0  # sampling and training seed
    log_freq: int = 50  # progress-bar loss update every this many steps
    # auto: the paper's LoRA preset for pi0 / pi05 backbones, a full fine-tune otherwise | paper | none
    peft: str = "auto"
    bf16: bool = True  # with the LoRA preset: PaliGemma + expert weights in bfloat16 (LeRobot's dtype=bfloat16)
    gradient_checkpointing: bool = False  # pi0 / pi05: recompute activations in the backward pass (less memory)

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
        if not isinstance(self.reference_learned, bool):
            raise ValueError(f"`train.reference_learned` must be true or false, got {self.reference_learned!r}.")
        if self.reference_learned and self.reference_weight <= 0:
            raise ValueError(f"`train.reference_learned` weighs the reference penalty's frames; it needs "
                             f"`train.reference_weight` > 0, got {self.reference_weight}.")
        if self.init not in INIT_CHOICES:
            raise ValueError(f"`train.init` must be one of {INIT_CHOICES}, got {self.init!r}.")
        if self.reference not in REFERENCE_CHOICES:
            raise ValueError(f"`train.reference` must be one of {REFERENCE_CHOICES}, got {self.reference!r}.")
        if self.peft not in PEFT_CHOICES:
            raise ValueError(f"`train.peft` must be one of {PEFT_CHOICES}, got {self.peft!r}.")


@dataclass
class DPOSettings:
    beta: float = 1.0  # DPO inverse temperature
    kappa: float = 0.02  # cap on the unpreferred term
    penalty: float = 1.0  # λ of the SmoothL1 penalty beyond the cap
    negative_buffer_size: int = 50  # FIFO capacity of the lowest-ranked rollouts [episodes]
    ema_decay: float = 0.995  # EMA of the fine-tuned weights (the deployed policy)

    def __post_init__(self) -> None:
        if self.beta <= 0 or self.kappa < 0 or self.penalty < 0:
            raise ValueError(f"dpo: beta must be > 0 and kappa, penalty >= 0; got {self.beta}, {self.kappa}, "
                             f"{self.penalty}.")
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
        regions: k-means centres over the policy's observation features.
        null_draws: stand-ins for D+ (random successful rollouts, D+'s mix of iterations) the evidence is
            calibrated against.
        t_floor / t_span / null_quantile: m = 0 up to t_low = max(t_floor, the null draws' null_quantile of
            |t|), 1 from t_low + t_span on.
        min_episodes: a region counts only where at least this many episodes of D+ and of the others visit it.
        seed: the null draws' and the regions' seed (iteration k uses seed + k).
    """

    learned: bool = False  # fit the where-to-guide weights m(s, d) each iteration and deploy w(s, d) = 1 + (w - 1) m
    regions: int = 12  # k-means centres over the policy's observation features
    null_draws: int = 16  # stand-ins for D+: random successful rollouts, as many per iteration as D+ holds
    t_floor: float = 3.0  # m = 0 up to max(t_floor, the null's null_quantile of |t|) ...
    t_span: float = 2.0  # ... and 1 from t_span above it
    null_quantile: float = 0.99
    min_episodes: int = 4  # a region counts where at least this many episodes of each side visit it
    seed: int = 0  # null draws and regions (iteration k: seed + k)

    def __post_init__(self) -> None:
        if not isinstance(self.learned, bool):
            raise ValueError(f"`weights.learned` must be true or false, got {self.learned!r}.")
        for name, low in (("regions", 1), ("null_draws", 2), ("min_episodes", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"`weights.{name}` must be an integer >= {low}, got {value!r}.")
        for name in ("t_floor", "t_span"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"`weights.{name}` must be a finite number > 0, got {value!r}.")
        q = self.null_quantile
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0.0 < q < 1.0:
            raise ValueError(f"`weights.null_quantile` must be in (0, 1), got {q!r}.")


@dataclass
class RewardModelSettings:
    """The Bradley–Terry preference reward model (``--reward_model.*``; ``reward_model.py`` says what it fits).

    Attributes:
        fit: fit it after each iteration's selection and report its pairwise accuracy (any method).
        hidden_dim: width of its two hidden layers.
        steps / lr / weight_decay: each iteration's full-batch AdamW fit over every iteration's pairs so far.
        held_out: share of each iteration's rollouts left out of every fit (its pairs give the held-out accuracy).
        seed: the held-out split's and the fit's seed (iteration k: seed + k).
    """

    fit: bool = False  # fit the reward model each iteration (reward_model.json beside the checkpoint)
    hidden_dim: int = 64
    steps: int = 300
    lr: float = 1e-3
    weight_decay: float = 1e-4
    held_out: float = 0.25  # share of each iteration's rollouts never fit: the held-out accuracy's pairs
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.fit, bool):
            raise ValueError(f"`reward_model.fit` must be true or false, got {self.fit!r}.")
        for name in ("hidden_dim", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`reward_model.{name}` must be an integer >= 1, got {value!r}.")
        for name in ("lr", "weight_decay"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 \
                    or (name == "lr" and value == 0):
                raise ValueError(f"`reward_model.{name}` must be a finite number {'> 0' if name == 'lr' else '>= 0'}, "
                                 f"got {value!r}.")
        share = self.held_out
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0.0 <= share < 1.0:
            raise ValueError(f"`reward_model.held_out` must be a share in [0, 1), got {share!r}.")


@dataclass
class DSRLSettings:
    """The DSRL baseline (``--method=dsrl``, ``--dsrl.*``; ``dsrl.py`` says what each step does).

    Attributes:
        steps: gradient steps per iteration (each: one action-critic step, ``noise_critic_steps`` noise-critic
            steps, one actor step).
        batch_size: transitions (chunks) per step.
        hidden_dim / layers: every network's MLP (the actor, both critics).
        lr: Adam learning rate of the actor, the critics and the entropy coefficient.
        discount: per control step; a chunk of n executed actions discounts ``discount ** n``.
        tau: Polyak rate of the action critic's target network.
        noise_critic_steps: noise-critic distillation steps per step (the reference's ``noise_critic_grad_steps``).
        pool_noises: N(0, I) noise draws per transition state, decoded once by the frozen policy, that the noise
            critic is distilled on.
        target_refresh: steps between two decodings of the actor's noise at every next state (the action critic's
            backup and more noise-critic targets; decoding is the slow part on a CPU).
        magnitude: the actor's noise bound (the reference's ``action_magnitude``).
        target_entropy: the entropy coefficient's target; null = -(horizon * action_dim) (Stable-Baselines3's "auto").
        deterministic: deploy the actor's mode instead of drawing from it.
        seed: the networks', noise draws' and batches' seed (iteration k: seed + k).
    """

    steps: int = 2000
    batch_size: int = 256
    hidden_dim: int = 256
    layers: int = 2
    lr: float = 3e-4
    discount: float = 0.99
    tau: float = 0.005
    noise_critic_steps: int = 1
    pool_noises: int = 4
    target_refresh: int = 200
    magnitude: float = 1.5
    target_entropy: float | None = None
    deterministic: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        require_ints("dsrl", self, ("steps", "batch_size", "hidden_dim", "layers", "noise_critic_steps", "pool_noises",
                                    "target_refresh"))
        require_numbers("dsrl", self, ("lr", "magnitude"), 0.0)
        require_numbers("dsrl", self, ("discount",), 0.0, 1.0, low_open=False, high_open=True)
        require_numbers("dsrl", self, ("tau",), 0.0, 1.0)
        t = self.target_entropy
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
            raise ValueError(f"`dsrl.target_entropy` must be a finite number or null (= -noise dimensions), got {t!r}.")
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"`dsrl.deterministic` must be true or false, got {self.deterministic!r}.")


@dataclass
class FDPPSettings:
    """The FDPP baseline (``--method=fdpp``, ``--fdpp.*``; ``fdpp.py`` says what each step does). Defaults follow the
    DPPO reference (``irom-lab/dppo``) where it names one: the clip, the exploration std, the denoising discount,
    GAE's lambda, the value learning rate.

    Attributes:
        online_rollouts: extra, unlabelled rollouts of pi_k per iteration for the online update (the paper: 50).
        exploration_std: the std of every denoising step's Gaussian (DPPO's ``min_sampling_denoising_std``).
        epochs / batch_size / lr / grad_clip_norm: the PPO epochs over every (decision, denoising step) sample.
        clip: the ratio's clip (DPPO's ``clip_ploss_coef``).
        kl_weight: FDPP's KL term toward the starting policy pi_0.
        discount: per control step (a chunk of n discounts ``discount ** n``); gae_lambda: GAE's lambda.
        denoising_discount: the advantage's discount per denoising step before the last (DPPO's ``gamma_denoising``).
        value_hidden_dim / value_lr / value_steps: the value head, fit on the chunks' returns before the advantages.
        seed: the PPO batches' and the value head's seed (iteration k: seed + k).
    """

    online_rollouts: int = 50
    exploration_std: float = 0.1
    epochs: int = 2
    batch_size: int = 256
    lr: float = 1e-5
    grad_clip_norm: float = 1.0
    clip: float = 0.01
    kl_weight: float = 0.1
    discount: float = 0.99
    gae_lambda: float = 0.95
    denoising_discount: float = 0.99
    value_hidden_dim: int = 256
    value_lr: float = 1e-3
    value_steps: int = 300
    seed: int = 0

    def __post_init__(self) -> None:
        require_ints("fdpp", self, ("online_rollouts", "epochs", "batch_size", "value_hidden_dim", "value_steps"))
        require_numbers("fdpp", self, ("exploration_std", "lr", "grad_clip_norm", "clip", "value_lr"), 0.0)
        require_numbers("fdpp", self, ("kl_weight",), 0.0, low_open=False)
        require_numbers("fdpp", self, ("discount", "gae_lambda", "denoising_discount"), 0.0, 1.0, low_open=False)
