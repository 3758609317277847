"""Warm-started PrefPI fine-tune on the two branches, with LeRobot's optimizer/scheduler configs
and ``accelerate``. pi0 / pi0.5 backbones train the paper's LoRA preset by default
(``--train.peft=auto``; bf16, merged back into the weights after each fine-tune), diffusion a full
fine-tune.

Each training sample is a :class:`~lerobot_prefpi.steering.buffers.Draw`: an episode of D_acc
(unconditional, original prompt) or of D+ (``[cfg]`` prompt), drawn 0.4 : 1 at the episode
level, and a frame uniform within it; the item is LeRobot's own dataset item for that frame
(observation history, action chunk, padding masks) with its ``task`` set to the branch's prompt.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from lerobot.utils.random_utils import set_seed

from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig

from lerobot_prefpi.policy.condition import add_condition, strip_condition
from lerobot_prefpi.policy.configuration_prefpi import PAPER_FINETUNE
from lerobot_prefpi.steering.buffers import BranchMixSampler, Buffers, Draw, EpisodeRef

if TYPE_CHECKING:
    from lerobot_prefpi.steering.config import SteerConfig

logger = logging.getLogger(__name__)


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


class BranchedEpisodes(torch.utils.data.Dataset):
    """Maps a :class:`Draw` to a LeRobot dataset item with the branch's prompt as ``task``.

    Args:
        datasets: iteration -> that iteration's ``LeRobotDataset`` (loaded with the policy's
            ``delta_timestamps``).
        token: the condition token (``"[cfg]"``).
        cache_mb: keep items read from the datasets in memory up to this many MiB (items are not
            modified: each draw gets a shallow copy with its own ``task``).
        held: labels an episode's frames for the reference penalty, ``(states (L, D), fps) -> (L,)``
            bool (:func:`reference_hold`); each item then has ``reference_held`` (a bool tensor).
        held_weights: instead of ``held``, each episode's per-frame penalty weights, (L,) float (episodes
            absent from it: 1); each item then has ``reference_held`` (a float tensor).
    """

    def __init__(self, datasets: dict[int, object], token: str, cache_mb: int = 0, held=None,
                 held_weights: dict[EpisodeRef, torch.Tensor] | None = None):
        if held is not None and held_weights is not None:
            raise ValueError("BranchedEpisodes: give `held` (a labelling) or `held_weights` (per-frame weights), not both.")
        self.datasets, self.token, self.held, self.held_weights = datasets, token, held, held_weights
        self._held: dict[EpisodeRef, torch.Tensor] = {}
        self._starts = {
            it: [int(v) for v in ds.meta.episodes["dataset_from_index"]] for it, ds in datasets.items()
        }
        self._cache: dict[tuple[int, int], dict] = {}
        self._cache_left = cache_mb * 2**20

    def episode_length(self, ref: EpisodeRef) -> int:
        eps = self.datasets[ref.iteration].meta.episodes
        return int(eps["length"][ref.episode])

    def episode_states(self, ref: EpisodeRef) -> torch.Tensor:
        """The episode's ``observation.state`` column, (L, D), one row per frame."""
        ds, start = self.datasets[ref.iteration], self._starts[ref.iteration][ref.episode]
        rows = ds.hf_dataset.select_columns("observation.state")[start:start + self.episode_length(ref)]
        return torch.stack([torch.as_tensor(v) for v in rows["observation.state"]])

    def held_frames(self, ref: EpisodeRef) -> torch.Tensor:
        """``held``'s labels of the episode's frames, (L,) bool (computed once per episode)."""
        if ref not in self._held:
            fps = self.datasets[ref.iteration].meta.fps
            self._held[ref] = torch.as_tensor(np.asarray(self.held(self.episode_states(ref).numpy(), fps), dtype=bool))
        return self._held[ref]

    def __getitem__(self, draw: Draw) -> dict:
        it = draw.episode.iteration
        key = (it, self._starts[it][draw.episode.episode] + draw.frame)
        item = self._cache.get(key)
        if item is None:
            item = self.datasets[it][key[1]]
            size = sum(v.nbytes for v in item.values() if isinstance(v, torch.Tensor))
            if size <= self._cache_left:
                self._cache[key], self._cache_left = item, self._cache_left - size
        task = strip_condition(item["task"], self.token)
        out = {**item, "task": add_condition(task, self.token) if draw.conditioned else task}
        if self.held is not None:
            out["reference_held"] = self.held_frames(draw.episode)[draw.frame]
        elif self.held_weights is not None:
            weights = self.held_weights.get(draw.episode)
            out["reference_held"] = torch.tensor(1.0) if weights is None else weights[draw.frame].float()
        return out


@dataclass
class TrainResult:
    steps: int
    losses: list[float] = field(default_factory=list)
    cond_fraction: float = math.nan
    held_fraction: float = math.nan  # share of the training frames the reference penalty held (nan: no penalty)

    @property
    def final_loss(self) -> float:
        tail = self.losses[-max(1, len(self.losses) // 10):]
        return float(sum(tail) / len(tail)) if tail else math.nan

    @staticmethod
    def to_json(result: TrainResult | None) -> dict:
        """``train.json``; no fine-tune (nothing to train on) is ``{"steps": 0}``."""
        if result is None:
            return {"steps": 0, "losses": [], "cond_fraction": math.nan, "held_fraction": math.nan}
        return {"steps": result.steps, "losses": result.losses, "cond_fraction": result.cond_fraction,
                "held_fraction": result.held_fraction}

    @classmethod
    def from_json(cls, data: dict | None) -> TrainResult | None:
        if not data or not data["steps"]:
            return None
        return cls(steps=data["steps"], losses=data["losses"], cond_fraction=data["cond_fraction"],
                   held_fraction=data.get("held_fraction", math.nan))  # runs before it have no held_fraction


def finetune_method(method: str, policy, preprocessor, dataset_roots: dict[int, Path], buffers: Buffers,
                    cfg: SteerConfig, *, desc: str = "train", reference=None,
                    held_weights: dict[EpisodeRef, torch.Tensor] | None = None) -> TrainResult:
    """pi_{k+1} from pi_k (in place) by ``method``, on the iteration datasets at ``dataset_roots``.

    - ``prefpi``: uncond branch on D_acc, ``[cfg]`` branch on D+, mixed ``cfg.uncond_ratio`` : 1;
    - ``ifbc``: behaviour cloning of D+ alone, no condition (D_acc while D+ is empty);
    - ``dpo``: Diffusion-DPO of D+ against the negative FIFO (``steering/dpo.py``); like ifbc until
      both buffers hold episodes.

    ``reference``: the frozen starting policy for ``--train.reference_weight`` (every method: the baselines get
    the penalty PrefPI gets, on their own training frames).
    ``held_weights``: per episode, each frame's reference-penalty weight (``--train.reference_learned``).
    """
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    roots = dict(dataset_roots)
    if cfg.train.anchor_dataset is not None and method == "prefpi":
        roots[ANCHOR] = Path(cfg.train.anchor_dataset)
    metas = {it: LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root) for it, root in roots.items()}
    for it, meta in metas.items():
        check_dataset_features(policy.config, meta.features, roots[it])
    delta = resolve_delta_timestamps(policy.config, metas[min(dataset_roots)])
    datasets = {it: LeRobotDataset(cfg.dataset.repo_id, root=root, delta_timestamps=delta) for it, root in roots.items()}
    anchor = [EpisodeRef(ANCHOR, e) for e in range(metas[ANCHOR].total_episodes)] if ANCHOR in roots else []
    prefpi = method == "prefpi"
    episodes = BranchedEpisodes(datasets, policy.config.condition_token, cache_mb=cfg.train.cache_mb,
                                held=reference_hold(cfg.train), held_weights=held_weights if prefpi else None)
    with training_view(policy, cfg.train, desc) as model:
        return _finetune_method(method, model, preprocessor, episodes, buffers, cfg, desc, anchor, reference)


def _finetune_method(method, policy, preprocessor, episodes, buffers, cfg, desc, anchor=(), reference=None) -> TrainResult:
    if method == "dpo" and buffers.preferred and buffers.negative:
        from lerobot_prefpi.steering.dpo import dpo_finetune

        return dpo_finetune(policy, preprocessor, episodes, list(buffers.preferred), list(buffers.negative),
                            cfg.train, cfg.dpo, progress=cfg.progress, desc=desc, reference=reference)
    if method == "prefpi":
        uncond, cond = [*buffers.unconditional(cfg.uncond_window), *anchor], list(buffers.preferred)
    else:
        uncond, cond = list(buffers.preferred) or buffers.accumulated, []
    return finetune(policy, preprocessor, episodes, uncond, cond, cfg.train, uncond_ratio=cfg.uncond_ratio,
                    mix=cfg.mix, progress=cfg.progress, desc=desc, reference=reference)


def uses_lora(policy, settings: TrainSettings) -> bool:
    """Whether this fine-tune trains the paper's LoRA preset (``--train.peft``)."""
    backbone = policy.config.backbone_type
    if settings.peft == "paper" and backbone not in ("pi0", "pi05"):
        raise ValueError(f"`train.peft=paper` is the LoRA preset of the pi0 / pi05 backbones, the policy's is "
                         f"{backbone!r}; use --train.peft=none (or auto).")
    return settings.peft == "paper" or (settings.peft == "auto" and backbone in ("pi0", "pi05"))


@contextlib.contextmanager
def training_view(policy, settings: TrainSettings, desc: str):
    """The module to fine-tune: ``policy`` itself, or (LoRA preset) the policy wrapped by peft, merged
    back into ``policy``'s own weights on exit, so the checkpoint is a plain ``prefpi`` one that
    ``PrefPIPolicy.from_pretrained``, ``lerobot-eval`` and the sweep load without peft. Each
    iteration adds fresh adapters to the merged weights of the last (warm start)."""
    from lerobot_prefpi.policy.lora import apply_paper_lora, count_parameters

    lora = uses_lora(policy, settings)
    model = apply_paper_lora(policy, bf16=settings.bf16) if lora else policy
    if settings.gradient_checkpointing:
        inner = getattr(getattr(policy, "backbone", None), "model", None)
        if not hasattr(inner, "gradient_checkpointing_enable"):
            raise ValueError("`train.gradient_checkpointing` applies to the pi0 / pi05 backbones.")
        inner.gradient_checkpointing_enable()
    logger.info("%s: %s parameters%s", desc, count_parameters(model),
                " (the paper's LoRA preset)" if lora else " (full fine-tune)")
    try:
        yield model
    finally:
        if settings.gradient_checkpointing:
            policy.backbone.model.gradient_checkpointing_disable()
        if lora:
            model.merge_and_unload()  # LoRA folded into the weights; modules_to_save copies put back
            for p in policy.parameters():
                p.requires_grad_(True)


def check_dataset_features(policy_config, features: dict, root: Path) -> None:
    """The policy's input and output features must be in the dataset, with the same shapes."""
    wanted = {**(policy_config.input_features or {}), **(policy_config.output_features or {})}
    for key, feat in wanted.items():
        have = features.get(key)
        if have is None:
            raise ValueError(f"dataset {root} has no feature {key!r}, which the policy needs (it has "
                             f"{sorted(k for k in features if not k.startswith(('timestamp', 'frame_', 'episode_', 'index', 'task_')))}).")
        shape = tuple(have["shape"])
        if key.startswith("observation.image") and len(shape) == 3 and have.get("names", [None])[0] == "height":
            shape = (shape[2], shape[0], shape[1])  # stored HWC, the policy's features are CHW
        if shape != tuple(feat.shape):
            raise ValueError(f"dataset {root}: feature {key!r} has shape {shape}, the policy expects {tuple(feat.shape)}.")


def build_optimizer(params, settings: TrainSettings):
    """LeRobot's AdamW and constant-with-warmup schedule, configured by ``settings``."""
    optimizer = AdamWConfig(lr=settings.lr, betas=settings.betas, eps=settings.eps,
                            weight_decay=settings.weight_decay, grad_clip_norm=settings.grad_clip_norm).build(params)
    scheduler = ConstantWithWarmupSchedulerConfig(num_warmup_steps=settings.warmup_steps).build(
        optimizer, num_training_steps=settings.steps)
    return optimizer, scheduler


def finetune(policy, preprocessor, episodes: BranchedEpisodes, uncond: Sequence[EpisodeRef],
             cond: Sequence[EpisodeRef], settings: TrainSettings, *, uncond_ratio: float,
             mix: str = "branch", progress: bool = True, desc: str = "train", reference=None) -> TrainResult:
    """Fine-tune ``policy`` in place on the two branches; returns the loss curve.

    ``reference``: a frozen policy; with ``settings.reference_weight > 0`` each step's loss adds that
    weight times :class:`ReferencePenalty` of the policy against it.
    """
    from accelerate import Accelerator, DistributedDataParallelKwargs

    device = str(policy.config.device or "cpu")
    accelerator = Accelerator(cpu=device == "cpu", step_scheduler_with_optimizer=False,
                              kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    lengths = {ref: episodes.episode_length(ref) for ref in {*uncond, *cond}}
    sampler = BranchMixSampler(uncond, cond, lengths, ratio=uncond_ratio, mix=mix,
                               seed=settings.seed + accelerator.process_index)
    loader = torch.utils.data.DataLoader(
        episodes, batch_size=settings.batch_size, sampler=sampler, num_workers=settings.num_workers,
        pin_memory=device.startswith("cuda"), persistent_workers=False,
    )
    trained = [p for p in policy.parameters() if p.requires_grad]
    optimizer, scheduler = build_optimizer(trained, settings)
    model, optimizer, scheduler = accelerator.prepare(policy, optimizer, scheduler)
    ema = WeightEMA(trained, settings.ema_decay) if settings.ema_decay > 0 else None
    penalty = None
    if reference is not None and settings.reference_weight > 0:
        if accelerator.num_processes > 1:
            raise ValueError("`train.reference_weight` runs in one process; it got "
                             f"{accelerator.num_processes} (launch without accelerate / torchrun, or set it to 0).")
        if settings.reference_state_above is not None:
            check_state_dim(policy.config, settings.reference_state_dim)
        penalty = ReferencePenalty(policy, reference, noise_above=settings.reference_noise_above)
    difference = None
    if settings.branch_difference_weight > 0 and cond:
        if getattr(policy.config, "backbone_type", None) != "diffusion":
            raise ValueError(f"`train.branch_difference_weight` applies to the diffusion backbone, the policy's is "
                             f"{getattr(policy.config, 'backbone_type', None)!r}; set it to 0.")
        if accelerator.num_processes > 1:
            raise ValueError("`train.branch_difference_weight` runs in one process; it got "
                             f"{accelerator.num_processes} (launch without accelerate / torchrun, or set it to 0).")
        difference = BranchDifferencePenalty(policy)
    try:
        return _train_steps(model, policy, preprocessor, loader, optimizer, scheduler, accelerator, settings,
                            ema, penalty, progress, desc, difference)
    finally:
        for hook in (penalty, difference):
            if hook is not None:
                hook.close()


def _train_steps(model, policy, preprocessor, loader, optimizer, scheduler, accelerator, settings: TrainSettings,
                 ema: WeightEMA | None, penalty: ReferencePenalty | None, progress: bool, desc: str,
                 difference: BranchDifferencePenalty | None = None) -> TrainResult:
    set_seed(settings.seed)
    model.train()
    result = TrainResult(steps=settings.steps)
    cond_seen, held_seen = 0.0, 0.0
    batches = iter(loader)
    bar = tqdm(range(settings.steps), desc=desc, disable=not (progress and accelerator.is_main_process))
    for step in bar:
        raw = next(batches)
        held = raw.pop("reference_held", None)  # (B,) bool, from the episodes' labels (reference_hold)
        if penalty is not None and held is None and settings.reference_learned:
            raise ValueError("`train.reference_learned` needs each frame's learned guidance weights: build "
                             "BranchedEpisodes with held_weights (the driver does, with --weights.learned=true).")
        if penalty is not None and held is None and settings.reference_state_above is not None:
            raise ValueError("`train.reference_state_above` needs the episodes' frame labels: build BranchedEpisodes "
                             "with held=reference_hold(settings).")
        batch = preprocessor(raw)
        with accelerator.autocast():
            loss, info = model(batch)
            if penalty is not None:
                if settings.reference_cond_weight is None:
                    loss = loss + settings.reference_weight * penalty(batch, held)
                else:  # per sample: its branch's weight (held frames only)
                    is_cond = policy.batch_condition(batch).bool()
                    weights = torch.where(is_cond, settings.reference_cond_weight, settings.reference_weight)
                    loss = loss + penalty(batch, weights if held is None else weights * held.to(weights.device))
                held_seen += 1.0 if held is None else held.float().mean().item()
            if difference is not None:  # after the reference penalty: its extra UNet pass is the policy's own
                loss = loss + settings.branch_difference_weight * difference(batch)
        accelerator.backward(loss)
        if settings.grad_clip_norm > 0:
            accelerator.clip_grad_norm_(model.parameters(), settings.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        if ema is not None:
            ema.update()
        result.losses.append(float(loss.item()))
        cond_seen += info.get("cond_fraction", 0.0)
        if step % settings.log_freq == 0 or step == settings.steps - 1:
            bar.set_postfix(loss=f"{result.final_loss:.4f}", lr=f"{scheduler.get_last_lr()[0]:.1e}")
    result.cond_fraction = cond_seen / settings.steps
    if penalty is not None:
        result.held_fraction = held_seen / settings.steps
    if ema is not None:
        ema.copy_to_params()
    accelerator.unwrap_model(model).eval()
    accelerator.wait_for_everyone()
    if accelerator.num_processes > 1:
        check_synchronised(accelerator, [p for p in policy.parameters() if p.requires_grad])
    return result


def check_state_dim(policy_config, dim: int) -> None:
    """``--train.reference_state_dim`` must index the policy's ``observation.state``."""
    feature = policy_config.input_features.get("observation.state")
    if feature is None:
        raise ValueError("`train.reference_state_above` reads observation.state, which the policy's input features "
                         f"lack (they are {sorted(policy_config.input_features)}); unset it.")
    size = feature.shape[-1]
    if not -size <= dim < size:
        raise ValueError(f"`train.reference_state_dim` must index observation.state of size {size} "
                         f"(-{size} .. {size - 1}), got {dim}.")


def reference_hold(settings: TrainSettings):
    """The frames ``--train.reference_state_above`` holds, as a labelling of one episode:
    ``(states (L, D), fps) -> (L,) bool`` — True where ``states[:, reference_state_dim]`` is above the
    threshold (the dataset's units; with the gripper opening: open), and in the
    ``reference_hold_before_s`` seconds before each rise above it (the descent and release before the
    gripper opens). None (every frame held) when the threshold is unset."""
    if settings.reference_state_above is None:
        return None
    dim, above, before_s = settings.reference_state_dim, settings.reference_state_above, settings.reference_hold_before_s

    def label(states, fps: float) -> np.ndarray:
        held = np.asarray(states)[:, dim] > above
        before = int(round(before_s * fps))
        if before > 0:
            for rise in np.flatnonzero(~held[:-1] & held[1:]) + 1:
                held[max(0, rise - before):rise] = True
        return held

    return label


class UNetForwardRecord:
    """Hooks a diffusion policy's UNet and keeps its last training forward: (noisy actions (B, T, A),
    timesteps (B,), prediction (B, T, A)), for a penalty computed after ``policy(batch)``. Passes the
    penalty itself runs inside :meth:`own_pass` are not recorded. :meth:`close` removes the hook."""

    def __init__(self, policy):
        self._last = None
        self._own_pass = False
        self._handle = policy._diffusion().unet.register_forward_hook(self._record, with_kwargs=True)

    def _record(self, module, args, kwargs, output) -> None:
        if not self._own_pass:
            self._last = (args[0], args[1], output)

    def take(self) -> tuple:
        """The last recorded forward, consumed (a second call before the next forward raises)."""
        if self._last is None:
            raise RuntimeError(f"{type(self).__name__}: no UNet forward since the last call "
                               "(call policy(batch) first).")
        last, self._last = self._last, None
        return last

    @contextlib.contextmanager
    def own_pass(self):
        self._own_pass = True
        try:
            yield
        finally:
            self._own_pass = False

    def close(self) -> None:
        self._handle.remove()


class ReferencePenalty(UNetForwardRecord):
    """DPOK-style penalty toward a frozen reference for a diffusion policy's training steps.

    Hooks the policy's UNet: after a training forward (``policy(batch)``), ``penalty(batch)`` is the
    mean squared difference between that forward's noise predictions — each sample in its own
    branch, unconditional or ``[cfg]`` — and the unconditional predictions of ``reference`` for the
    same noised actions and timesteps. Scalar; gradients reach the policy only; the reference's
    call is the only extra network pass. :meth:`close` removes the hook.

    DPOK (Fan et al. 2023) bounds the KL between two diffusion models' denoising processes by this
    squared difference summed over the steps. Both branches are held to pi_0 alike, so their
    difference (what guidance multiplies) stays what D+ and D_acc differ in; holding the
    unconditional branch alone collapsed the WidowX job (pi_1 3% success, docs/benchmarks.md): the
    conditional branch then carried all of the fine-tune's drift, multiplied by w.
    """

    def __init__(self, policy, reference, noise_above: float = 0.0):
        super().__init__(policy)
        self.reference = reference
        # ``noise_above`` > 0: only the samples noised at timestep >= that fraction of the schedule count
        self.min_timestep = 0
        if noise_above > 0:
            steps = policy._diffusion().noise_scheduler.config.num_train_timesteps
            self.min_timestep = math.ceil(noise_above * steps)

    def __call__(self, batch: dict, held: torch.Tensor | None = None) -> torch.Tensor:
        """``held`` (B,) bool: the samples held (the others count 0 in the batch mean), or (B,) float: each
        sample's weight; None = all, weight 1. With ``noise_above`` the samples noised below that part of the
        schedule count 0 too."""
        noisy, timesteps, pred = self.take()
        with torch.no_grad():
            target = self.reference.unet_prediction(batch, noisy, timesteps)
        per_sample = ((pred - target) ** 2).flatten(1).mean(1)
        if self.min_timestep > 0:
            per_sample = per_sample * (timesteps.to(per_sample.device) >= self.min_timestep).to(per_sample.dtype)
        if held is not None:
            per_sample = per_sample * held.to(per_sample.device, per_sample.dtype)
        return per_sample.mean()


class BranchDifferencePenalty(UNetForwardRecord):
    """L1 penalty on the guidance term at the training frames: ``mean |eps_cond - sg(eps_uncond)|``.

    Hooks the policy's UNet like :class:`ReferencePenalty`: after a training forward
    (``policy(batch)``), ``penalty(batch)`` runs the UNet once more on the same noised actions and
    timesteps in the *other* branch of each sample (``[cfg]`` for D_acc's, unconditional for D+'s)
    and returns the mean absolute difference of the two branches' noise predictions, (B, T, A) ->
    scalar. Gradients reach the conditional predictions only (the unconditional side is detached), so
    the penalty pulls the ``[cfg]`` branch onto the unconditional one wherever the preferred data do not
    pull it away: an L1 (soft-threshold) fit of ``v_cond - v_uncond``, meant to replace a constant offset
    shared by every phase of the task, which guidance multiplies into the approach and the place. (On the
    WidowX sim the offset shrank with it but stayed shared: docs/benchmarks.md, issue 13.) Padded action
    steps count like the others. :meth:`close` removes the hook.
    """

    def __init__(self, policy):
        super().__init__(policy)
        self.policy = policy

    def __call__(self, batch: dict) -> torch.Tensor:
        noisy, timesteps, pred = self.take()
        condition = self.policy.batch_condition(batch).to(noisy.device)
        with self.own_pass():
            other = self.policy.unet_prediction(batch, noisy, timesteps, condition=1 - condition)
        is_cond = condition.bool().view(-1, *(1,) * (pred.ndim - 1))
        pred_cond = torch.where(is_cond, pred, other)
        pred_uncond = torch.where(is_cond, other, pred).detach()
        return (pred_cond - pred_uncond).abs().mean()


class WeightEMA:
    """Exponential moving average of some parameters, kept beside them (no copy of the module).

    ``shadow <- decay * shadow + (1 - decay) * param`` at each :meth:`update`, starting from the
    parameters' values at construction; :meth:`copy_to_params` writes the averages into the
    parameters (the deployed weights). After n updates the starting weights keep ``decay ** n`` of
    the average: with 0.995 and 300 steps, 22%.
    """

    def __init__(self, params: Sequence[torch.nn.Parameter], decay: float):
        if not (0.0 <= decay < 1.0):
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}.")
        self.params, self.decay = list(params), float(decay)
        self.shadow = [p.detach().clone() for p in self.params]

    @torch.no_grad()
    def update(self) -> None:
        for s, p in zip(self.shadow, self.params, strict=True):
            s.lerp_(p, 1.0 - self.decay)

    @torch.no_grad()
    def copy_to_params(self) -> None:
        for s, p in zip(self.shadow, self.params, strict=True):
            p.copy_(s)


def check_synchronised(accelerator, params) -> None:
    """Every process must end the fine-tune with the same weights (DDP averaged the gradients)."""
    local = torch.stack([torch.sum(p.detach().double()) for p in params]).sum().reshape(1)
    every = accelerator.gather(local.to(accelerator.device))
    if not torch.allclose(every, every[0].expand_as(every), rtol=0, atol=0):
        raise RuntimeError(f"the fine-tune's processes ended with different weights (checksums {every.tolist()}).")
    logger.info("fine-tune: weights identical on all %d processes (checksum %.6f)", accelerator.num_processes,
                float(every[0]))
