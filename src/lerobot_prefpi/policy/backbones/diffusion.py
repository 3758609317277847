"""LeRobot's diffusion policy with a preference condition and classifier-free guidance.

The condition is a learned embedding for {0 = unconditional, 1 = preferred}, appended to the
UNet's global conditioning (observation features ++ embedding). The UNet's FiLM input layers are
widened for it with zero-initialised columns, so a model initialised from a plain LeRobot
diffusion checkpoint computes exactly what that checkpoint computed until it is fine-tuned.

Guided sampling: observation features are encoded once; at every scheduler step the UNet runs
once on ``[uncond; cond]`` (2B) and the two noise predictions are combined by
:class:`~lerobot_prefpi.policy.guidance.ClassifierFreeGuidance`. A step that needs only one
branch (w = 0, w = 1, or outside the guidance window) runs only that branch.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalResidualBlock1d,
    DiffusionModel,
    DiffusionPolicy,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import get_device_from_parameters, get_dtype_from_parameters
from lerobot.utils.import_utils import require_package

from lerobot_prefpi.policy.condition import CONDITION_KEY
from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance


class GuidedConditioning(NamedTuple):
    """Both branches' global conditioning for guided sampling, (B, global_cond_dim) each."""

    uncond: Tensor
    cond: Tensor


def widen_film_inputs(unet: nn.Module, extra: int) -> None:
    """Give every FiLM conditioning layer of a LeRobot diffusion UNet ``extra`` more inputs.

    The new weight columns are zero, so the layer's output does not depend on the new inputs
    until training moves them.
    """
    for block in unet.modules():
        if not isinstance(block, DiffusionConditionalResidualBlock1d):
            continue
        old: nn.Linear = block.cond_encoder[1]
        new = nn.Linear(old.in_features + extra, old.out_features, device=old.weight.device, dtype=old.weight.dtype)
        with torch.no_grad():
            new.weight.zero_()
            new.weight[:, : old.in_features].copy_(old.weight)
            new.bias.copy_(old.bias)
        block.cond_encoder[1] = new


class PrefPIDiffusionModel(DiffusionModel):
    """LeRobot's ``DiffusionModel`` with a {uncond, cond} embedding and guided sampling.

    ``compute_loss``/``generate_actions`` are LeRobot's; only the global conditioning and the
    sampling loop know about the condition.
    """

    def __init__(self, config: DiffusionConfig, guidance: ClassifierFreeGuidance, condition_embed_dim: int):
        super().__init__(config)
        self.guidance = guidance
        self.condition_embedding = nn.Embedding(2, condition_embed_dim)
        widen_film_inputs(self.unet, condition_embed_dim)

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor | GuidedConditioning:
        """Observation features ++ condition embedding.

        With ``batch[CONDITION_KEY]`` ((B,) long, training): (B, obs_dim + embed_dim).
        Without it (inference): a :class:`GuidedConditioning` holding both branches.
        """
        obs = super()._prepare_global_conditioning(batch)  # (B, obs_dim), encoded once
        condition = batch.get(CONDITION_KEY)
        if condition is not None:
            return torch.cat([obs, self.condition_embedding(condition.to(obs.device))], dim=-1)
        emb = self.condition_embedding.weight.to(obs.dtype)  # (2, embed_dim)
        b = obs.shape[0]
        return GuidedConditioning(
            uncond=torch.cat([obs, emb[0].expand(b, -1)], dim=-1),
            cond=torch.cat([obs, emb[1].expand(b, -1)], dim=-1),
        )

    def denoise(self, sample: Tensor, t: Tensor, global_cond: GuidedConditioning, progress: float) -> Tensor:
        """Guided noise (or sample) prediction for one scheduler step; (B, T, action_dim)."""
        need_uncond, need_cond = self.guidance.branches(progress)
        timestep = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
        if need_uncond and need_cond:  # one batched UNet call on [uncond; cond]
            out = self.unet(
                torch.cat([sample, sample]),
                torch.cat([timestep, timestep]),
                global_cond=torch.cat([global_cond.uncond, global_cond.cond]),
            )
            return self.guidance.combine_batched(out, progress)
        branch = global_cond.cond if need_cond else global_cond.uncond
        return self.unet(sample, timestep, global_cond=branch)

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor | GuidedConditioning | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """LeRobot's sampling loop with the UNet call replaced by :meth:`denoise`."""
        if not isinstance(global_cond, GuidedConditioning):
            return super().conditional_sample(batch_size, global_cond, generator, noise)
        device = get_device_from_parameters(self)
        dtype = get_dtype_from_parameters(self)
        sample = noise
        if sample is None:
            shape = (batch_size, self.config.horizon, self.config.action_feature.shape[0])
            sample = torch.randn(size=shape, dtype=dtype, device=device, generator=generator)
        self.noise_scheduler.set_timesteps(self.num_inference_steps)
        timesteps = self.noise_scheduler.timesteps
        for i, t in enumerate(timesteps):
            model_output = self.denoise(sample, t, global_cond, progress=i / len(timesteps))
            sample = self.noise_scheduler.step(model_output, t, sample, generator=generator).prev_sample
        return sample


class GuidedDiffusionPolicy(DiffusionPolicy):
    """LeRobot's ``DiffusionPolicy`` (queues, select_action, forward) over :class:`PrefPIDiffusionModel`.

    Used as the backbone inside ``PrefPIPolicy``; its state-dict keys (``diffusion.*``) are those
    of a plain LeRobot diffusion policy plus ``diffusion.condition_embedding.weight``.
    """

    name = "prefpi_diffusion_backbone"

    def __init__(self, config: DiffusionConfig, *, guidance: ClassifierFreeGuidance, condition_embed_dim: int):
        # Not DiffusionPolicy.__init__: it would build a second, unguided DiffusionModel.
        require_package("diffusers", extra="diffusion")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self._queues = None
        self.diffusion = PrefPIDiffusionModel(config, guidance, condition_embed_dim)
        self.reset()
