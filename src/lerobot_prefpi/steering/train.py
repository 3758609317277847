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

import torch
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig
from lerobot.utils.random_utils import set_seed
from tqdm import tqdm

from lerobot_prefpi.memory_dataset import InMemoryDataset
from lerobot_prefpi.policy.condition import add_condition, strip_condition
from lerobot_prefpi.steering.buffers import BranchMixSampler, Draw, EpisodeRef
from lerobot_prefpi.steering.settings import TrainSettings

logger = logging.getLogger(__name__)


class BranchedEpisodes(torch.utils.data.Dataset):
    """Maps a :class:`Draw` to a LeRobot dataset item with the branch's prompt as ``task``.

    Args:
        datasets: iteration -> that iteration's ``LeRobotDataset`` (loaded with the policy's
            ``delta_timestamps``).
        token: the condition token (``"[cfg]"``).
        cache_mb: keep items read from the datasets in memory up to this many MiB (items are not
            modified: each draw gets a shallow copy with its own ``task``).
        held_weights: each episode's per-frame reference-penalty weights, (L,) float (episodes absent from it:
            1; ``--train.reference_learned``); each item then has ``reference_held`` (a float tensor).
    """

    def __init__(self, datasets: dict[int, object], token: str, cache_mb: int = 0,
                 held_weights: dict[EpisodeRef, torch.Tensor] | None = None):
        self.datasets, self.token, self.held_weights = datasets, token, held_weights
        self._starts = {
            it: [int(v) for v in ds.meta.episodes["dataset_from_index"]] for it, ds in datasets.items()
        }
        self._cache: dict[tuple[int, int], dict] = {}
        self._cache_left = cache_mb * 2**20

    def episode_length(self, ref: EpisodeRef) -> int:
        eps = self.datasets[ref.iteration].meta.episodes
        return int(eps["length"][ref.episode])

    def __getitem__(self, draw: Draw) -> dict:
        it = draw.episode.iteration
        key = (it, self._starts[it][draw.episode.episode] + draw.frame)
        dataset = self.datasets[it]
        item = self._cache.get(key)
        if item is None:
            item = dataset[key[1]]
            if not isinstance(dataset, InMemoryDataset):  # a served dataset's items are in memory already
                size = sum(v.nbytes for v in item.values() if isinstance(v, torch.Tensor))
                if size <= self._cache_left:
                    self._cache[key], self._cache_left = item, self._cache_left - size
        task = strip_condition(item["task"], self.token)
        out = {**item, "task": add_condition(task, self.token) if draw.conditioned else task}
        if self.held_weights is not None:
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
            has = sorted(k for k in features if not k.startswith(('timestamp', 'frame_', 'episode_', 'index', 'task_')))
            raise ValueError(f"dataset {root} has no feature {key!r}, which the policy needs (it has {has}).")
        shape = tuple(have["shape"])
        if key.startswith("observation.image") and len(shape) == 3 and have.get("names", [None])[0] == "height":
            shape = (shape[2], shape[0], shape[1])  # stored HWC, the policy's features are CHW
        if shape != tuple(feat.shape):
            raise ValueError(f"dataset {root}: feature {key!r} has shape {shape}, "
                             f"the policy expects {tuple(feat.shape)}.")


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
        penalty = ReferencePenalty(policy, reference)
    try:
        return _train_steps(model, policy, preprocessor, loader, optimizer, scheduler, accelerator, settings,
                            ema, penalty, progress, desc)
    finally:
        if penalty is not None:
            penalty.close()


def _train_steps(model, policy, preprocessor, loader, optimizer, scheduler, accelerator, settings: TrainSettings,
                 ema: WeightEMA | None, penalty: ReferencePenalty | None, progress: bool, desc: str) -> TrainResult:
    set_seed(settings.seed)
    model.train()
    result = TrainResult(steps=settings.steps)
    cond_seen, held_seen = 0.0, 0.0
    batches = iter(loader)
    bar = tqdm(range(settings.steps), desc=desc, disable=not (progress and accelerator.is_main_process))
    for step in bar:
        raw = next(batches)
        held = raw.pop("reference_held", None)  # (B,) float: each frame's penalty weight (held_weights)
        if penalty is not None and held is None and settings.reference_learned:
            raise ValueError("`train.reference_learned` needs each frame's learned guidance weights: build "
                             "BranchedEpisodes with held_weights (the driver does, with --weights.learned=true).")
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


class UNetForwardRecord:
    """Hooks a diffusion policy's UNet and keeps its last training forward: (noisy actions (B, T, A),
    timesteps (B,), prediction (B, T, A)), for a penalty computed after ``policy(batch)``. :meth:`close`
    removes the hook."""

    def __init__(self, policy):
        self._last = None
        self._handle = policy._diffusion().unet.register_forward_hook(self._record, with_kwargs=True)

    def _record(self, module, args, kwargs, output) -> None:
        self._last = (args[0], args[1], output)

    def take(self) -> tuple:
        """The last recorded forward, consumed (a second call before the next forward raises)."""
        if self._last is None:
            raise RuntimeError(f"{type(self).__name__}: no UNet forward since the last call "
                               "(call policy(batch) first).")
        last, self._last = self._last, None
        return last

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
    unconditional branch alone collapsed the WidowX job (pi_1 3% success, docs/experiments.md): the
    conditional branch then carried all of the fine-tune's drift, multiplied by w.
    """

    def __init__(self, policy, reference):
        super().__init__(policy)
        self.reference = reference

    def __call__(self, batch: dict, held: torch.Tensor | None = None) -> torch.Tensor:
        """``held`` (B,) bool: the samples held (the others count 0 in the batch mean), or (B,) float: each
        sample's weight; None = all, weight 1."""
        noisy, timesteps, pred = self.take()
        with torch.no_grad():
            target = self.reference.unet_prediction(batch, noisy, timesteps)
        per_sample = ((pred - target) ** 2).flatten(1).mean(1)
        if held is not None:
            per_sample = per_sample * held.to(per_sample.device, per_sample.dtype)
        return per_sample.mean()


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
