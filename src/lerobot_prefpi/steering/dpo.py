"""The iterative Diffusion-DPO baseline (``--method=dpo``), as the PrefPI paper's appendix
stabilises it.

Provenance: Diffusion-DPO (Wallace et al., 2023) compares per-sample denoising errors of the
policy and a frozen reference on the same noise and timestep:

    Δ_w = e_θ(x_w) - e_ref(x_w),   Δ_l = e_θ(x_l) - e_ref(x_l)
    loss = -log σ(-β (Δ_w - min(Δ_l, κ)))  +  λ · SmoothL1(max(Δ_l - κ, 0))

with x_w from the preferred FIFO buffer (40), x_l from a FIFO buffer of the lowest-ranked
rollouts (50), randomly paired, β = 1. The cap κ = 0.02 on the unpreferred term and the SmoothL1
penalty λ = 1 beyond it are the appendix's stabilisation (our reading: without them the loss is
minimised by making the reference-relative error of x_l grow without bound). The reference is
pi_k, frozen; the deployed policy is the EMA of the fine-tuned weights; grad-norm clip 1.0.
Diffusion backbone only (``PrefPIPolicy.denoising_error``).
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.utils.random_utils import set_seed
from tqdm import tqdm

from lerobot_prefpi.steering.buffers import BranchMixSampler, EpisodeRef
from lerobot_prefpi.steering.settings import DPOSettings, TrainSettings
from lerobot_prefpi.steering.train import BranchedEpisodes, TrainResult, WeightEMA, build_optimizer

logger = logging.getLogger(__name__)


def dpo_loss(d_w: torch.Tensor, d_l: torch.Tensor, s: DPOSettings) -> torch.Tensor:
    """The stabilised Diffusion-DPO loss from reference-relative errors (B,) each."""
    capped = torch.clamp(d_l, max=s.kappa)
    pref = -F.logsigmoid(-s.beta * (d_w - capped))
    over = torch.relu(d_l - s.kappa)
    return pref.mean() + s.penalty * F.smooth_l1_loss(over, torch.zeros_like(over))


def dpo_finetune(policy, preprocessor, episodes: BranchedEpisodes, preferred: Sequence[EpisodeRef],
                 negative: Sequence[EpisodeRef], settings: TrainSettings, dpo: DPOSettings, *,
                 progress: bool = True, desc: str = "dpo", reference=None) -> TrainResult:
    """Fine-tune ``policy`` in place with DPO against a frozen copy of itself; EMA weights at the end.

    ``reference``: with ``settings.reference_weight > 0``, the frozen starting policy pi_0: the loss adds that
    weight times the mean squared difference of the policy's and pi_0's noise predictions on the winners' and
    the losers' frames (the same DPOK penalty PrefPI and IFBC get; each frame by its ``reference_held`` weight
    where ``episodes`` carries one, else all of them)."""
    if not preferred or not negative:
        raise ValueError(f"dpo needs preferred and negative rollouts, got {len(preferred)} and {len(negative)}.")
    anchor = reference if reference is not None and settings.reference_weight > 0 else None
    reference = copy.deepcopy(policy).eval().requires_grad_(False)
    lengths = {r: episodes.episode_length(r) for r in {*preferred, *negative}}

    def loader(refs, seed):
        sampler = BranchMixSampler(list(refs), [], lengths, seed=seed)
        return iter(torch.utils.data.DataLoader(episodes, batch_size=settings.batch_size, sampler=sampler,
                                                num_workers=settings.num_workers))

    winners, losers = loader(preferred, settings.seed), loader(negative, settings.seed + 1)
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer, scheduler = build_optimizer(params, settings)
    ema = WeightEMA(params, dpo.ema_decay)  # starts from pi_k's weights
    model = policy.backbone.diffusion
    num_t = model.noise_scheduler.config.num_train_timesteps
    set_seed(settings.seed)
    policy.train()
    result = TrainResult(steps=settings.steps, cond_fraction=0.0)
    for _ in tqdm(range(settings.steps), desc=desc, disable=not progress):
        rw, rl = next(winners), next(losers)
        held = [r.pop("reference_held", None) for r in (rw, rl)]
        bw, bl = preprocessor(rw), preprocessor(rl)
        b = min(bw["action"].shape[0], bl["action"].shape[0])
        noise = torch.randn_like(bw["action"][:b])
        t = torch.randint(0, num_t, (b,), device=noise.device)
        bw, bl = _head(bw, b), _head(bl, b)
        p_w, p_l = policy.denoising_prediction(bw, noise, t), policy.denoising_prediction(bl, noise, t)
        e_w, e_l = policy.denoising_error(bw, noise, t, pred=p_w), policy.denoising_error(bl, noise, t, pred=p_l)
        with torch.no_grad():
            r_w, r_l = reference.denoising_error(bw, noise, t), reference.denoising_error(bl, noise, t)
        loss = dpo_loss(e_w - r_w, e_l - r_l, dpo)
        if anchor is not None:
            loss = loss + settings.reference_weight * sum(
                _anchor_penalty(anchor, batch, noise, t, pred, h[:b] if h is not None else None)
                for batch, pred, h in ((bw, p_w, held[0]), (bl, p_l, held[1]))) / 2
        loss.backward()
        if settings.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        ema.update()
        result.losses.append(float(loss.item()))
    ema.copy_to_params()
    policy.eval()
    return result


def _anchor_penalty(anchor, batch: dict, noise, t, pred, held) -> torch.Tensor:
    """Mean squared difference of ``pred`` and the frozen ``anchor``'s unconditional prediction for the same
    noised actions, over the frames ``held`` (bool or weights, (B,); None = all)."""
    with torch.no_grad():
        target = anchor.denoising_prediction(batch, noise, t)
    per_sample = ((pred - target) ** 2).flatten(1).mean(1)
    if held is not None:
        per_sample = per_sample * held.to(per_sample.device, per_sample.dtype)
    return per_sample.mean()


def _head(batch: dict, b: int) -> dict:
    return {k: (v[:b] if torch.is_tensor(v) or isinstance(v, list) else v) for k, v in batch.items()}
