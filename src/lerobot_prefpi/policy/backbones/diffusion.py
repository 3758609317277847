"""LeRobot's diffusion policy with a preference condition and classifier-free guidance.

The condition is a learned embedding for {0 = unconditional, 1 = preferred}, appended to the
UNet's global conditioning (observation features ++ embedding). The UNet's FiLM input layers are
widened for it with zero-initialised columns, so a model initialised from a plain LeRobot
diffusion checkpoint computes exactly what that checkpoint computed until it is fine-tuned.

Condition paths (``PrefPIConfig.condition_path``):
- ``embedding``: the embedding alone; through each FiLM block's Linear layer it shifts every
  block's scale and bias by the same amount whatever the observation.
- ``mlp``: also a small MLP over [observation features, embedding] whose output is added to the
  global conditioning, so the condition's effect can depend on the observation (the branches can
  differ only where the preferred data differ). Its last layer is zero-initialised: a plain
  checkpoint is still reproduced exactly.

Action bounds (``PrefPIConfig.action_bounds``): per-dimension limits on the predicted clean
action chunk in normalised units, applied at every scheduler step in place of the scheduler's
scalar ``clip_sample_range`` (the predicted noise is made consistent with the clipped sample, as
diffusers' ``use_clipped_model_output`` does). None leaves LeRobot's scheduler untouched.

Join hold (``sampler.join_hold``, ``policy/sampler.py``): with ``select_action``, each new chunk's first
entries are held to what the previous chunk planned for the same time steps (its entries
``n_action_steps ..``), in the predicted clean chunk at every scheduler step, with weights falling from 1
at entry 0 (the action just executed). The plan is kept on the policy and cleared by ``reset()``.

Guided sampling: observation features are encoded once; at every scheduler step the UNet runs
once on ``[uncond; cond]`` (2B) and the two noise predictions are combined by the guider for the guidance type
(a :class:`~lerobot_prefpi.policy.guidance.ClassifierFreeGuidance` subclass). A step that needs only one
branch (w = 0, w = 1, or outside the guidance window) runs only that branch.

Guidance weights (``PrefPIConfig.guidance_weights``, ``policy/guidance_weights.py``): with them, each chunk's
m(s, d) is read from the same observation features before its first step; a chunk whose m is 0 for every
sample and dimension runs the conditional branch alone (it costs what an unguided chunk costs).

Noise actor (``PrefPIConfig.noise_actor``, ``policy/noise_actor.py``, DSRL): with it, each chunk sampled without an
explicit ``noise`` starts from the actor's noise for the same observation features instead of N(0, I).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalResidualBlock1d,
    DiffusionModel,
    DiffusionPolicy,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import get_device_from_parameters, get_dtype_from_parameters
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.import_utils import require_package
from torch import Tensor, nn

from lerobot_prefpi.policy.condition import CONDITION_KEY
from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance
from lerobot_prefpi.policy.guidance_weights import GuidanceWeights
from lerobot_prefpi.policy.noise_actor import NoiseActor
from lerobot_prefpi.policy.sampler import SamplerConfig

CONDITION_PATHS = ("embedding", "mlp")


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

    def __init__(self, config: DiffusionConfig, guidance: ClassifierFreeGuidance, condition_embed_dim: int,
                 condition_path: str = "embedding", condition_mlp_dim: int = 256,
                 action_bounds: Sequence[Sequence[float]] | None = None):
        super().__init__(config)
        if condition_path not in CONDITION_PATHS:
            raise ValueError(f"`policy.condition_path` must be one of {CONDITION_PATHS}, got {condition_path!r}.")
        self.guidance = guidance
        self.condition_embedding = nn.Embedding(2, condition_embed_dim)
        obs_dim = _global_cond_dim(self.unet, config)
        widen_film_inputs(self.unet, condition_embed_dim)
        self.condition_mlp = None
        if condition_path == "mlp":
            width = obs_dim + condition_embed_dim
            self.condition_mlp = nn.Sequential(nn.Linear(width, condition_mlp_dim), nn.Mish(),
                                               nn.Linear(condition_mlp_dim, width))
            nn.init.zeros_(self.condition_mlp[-1].weight)
            nn.init.zeros_(self.condition_mlp[-1].bias)
        self.guidance_weights: GuidanceWeights | None = None  # learned where-to-guide weights m(s, d), read per chunk
        self.noise_actor: NoiseActor | None = None  # DSRL: the initial noise per observation, read per chunk
        self._actor_noise: Tensor | None = None  # (B, horizon, action_dim): the noise actor's draw for this chunk
        self.join_reference: Tensor | None = None  # (B, n, action_dim): the previous plan for the next chunk's first n
        self.last_sample: Tensor | None = None  # (B, horizon, action_dim): the chunk sampled last (normalised)
        bounds = None if action_bounds is None else torch.as_tensor(action_bounds, dtype=torch.float32)
        self.register_buffer("action_bounds", bounds, persistent=False)  # (action_dim, 2) or None
        if bounds is not None:  # the bounds replace the scheduler's scalar clip
            self.noise_scheduler.register_to_config(clip_sample=False)

    def _condition(self, obs: Tensor, embedding: Tensor) -> Tensor:
        """Global conditioning (B, obs_dim + embed_dim) of observation features and condition embedding."""
        g = torch.cat([obs, embedding], dim=-1)
        return g if self.condition_mlp is None else g + self.condition_mlp(g)

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor | GuidedConditioning:
        """Observation features ++ condition embedding.

        With ``batch[CONDITION_KEY]`` ((B,) long, training): (B, obs_dim + embed_dim).
        Without it (inference): a :class:`GuidedConditioning` holding both branches.
        """
        obs = super()._prepare_global_conditioning(batch)  # (B, obs_dim), encoded once
        condition = batch.get(CONDITION_KEY)
        if condition is not None:
            return self._condition(obs, self.condition_embedding(condition.to(obs.device)))
        if self.guidance_weights is not None:  # this chunk's m(s, d), from the same observation features
            self.guidance.weigh(self.guidance_weights(obs))
        # this chunk's initial noise (DSRL), from the same observation features
        self._actor_noise = None if self.noise_actor is None else self.noise_actor(obs)
        emb = self.condition_embedding.weight.to(obs.dtype)  # (2, embed_dim)
        b = obs.shape[0]
        return GuidedConditioning(uncond=self._condition(obs, emb[0].expand(b, -1)),
                                  cond=self._condition(obs, emb[1].expand(b, -1)))

    def observation_features(self, batch: dict[str, Tensor]) -> Tensor:
        """The observation features the denoiser is conditioned on (LeRobot's global conditioning, without the
        preference condition), (B, obs_dim): what the learned guidance weights read."""
        return DiffusionModel._prepare_global_conditioning(self, batch)

    def denoise(self, sample: Tensor, t: Tensor, global_cond: GuidedConditioning, step: int,
                num_steps: int) -> Tensor:
        """Guided noise (or sample) prediction for scheduler step ``step`` of ``num_steps``; (B, T, action_dim)."""
        need_uncond, need_cond = self.guidance.branches(step, num_steps)
        timestep = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
        if need_uncond and need_cond:  # one batched UNet call on [uncond; cond]
            out = self.unet(
                torch.cat([sample, sample]),
                torch.cat([timestep, timestep]),
                global_cond=torch.cat([global_cond.uncond, global_cond.cond]),
            )
            return self.guidance.combine_batched(out, step, num_steps)
        out = self.unet(sample, timestep, global_cond=global_cond.cond if need_cond else global_cond.uncond)
        return self.guidance.combine(None if need_cond else out, out if need_cond else None, step, num_steps)

    def edit_clean(self, model_output: Tensor, sample: Tensor, t: Tensor, edit) -> Tensor:
        """``model_output`` made consistent with ``edit`` applied to the clean chunk it implies.

        ``edit`` maps the predicted clean chunk (B, T, action_dim) to another; for epsilon
        prediction the noise is recomputed from it (as diffusers' ``use_clipped_model_output``).
        """
        if self.config.prediction_type == "sample":
            return edit(model_output)
        a, s = self._signal_noise(t, sample)
        return (sample - a * edit((sample - s * model_output) / a)) / s

    def _signal_noise(self, t: Tensor, sample: Tensor) -> tuple[Tensor, Tensor]:
        """sqrt(alpha_bar_t), sqrt(1 - alpha_bar_t): the clean chunk's and the noise's weights in the sample at t."""
        alpha = self.noise_scheduler.alphas_cumprod[t].to(sample.device, sample.dtype)
        return alpha.sqrt(), (1 - alpha).sqrt()

    def bound(self, model_output: Tensor, sample: Tensor, t: Tensor) -> Tensor:
        """``model_output`` whose implied clean sample lies within ``action_bounds`` (per dimension)."""
        low, high = self.action_bounds.to(sample.dtype).unbind(-1)  # (action_dim,) each
        return self.edit_clean(model_output, sample, t, lambda x0: torch.maximum(torch.minimum(x0, high), low))

    def hold(self, model_output: Tensor, sample: Tensor, t: Tensor, reference: Tensor) -> Tensor:
        """``model_output`` whose implied clean chunk's first n entries are pulled to ``reference`` (B, n, D)
        with :func:`join_weights` (1 at entry 0)."""
        n = reference.shape[1]
        m = join_weights(n, sample.device, sample.dtype).view(1, n, 1)

        def pull(x0: Tensor) -> Tensor:
            x0 = x0.clone()
            x0[:, :n] = m * reference + (1 - m) * x0[:, :n]
            return x0

        return self.edit_clean(model_output, sample, t, pull)

    def _join_reference(self, sample: Tensor) -> Tensor | None:
        ref = self.join_reference
        if ref is None:
            return None
        if ref.shape[0] != sample.shape[0] or ref.shape[2] != sample.shape[2] or ref.shape[1] > sample.shape[1]:
            raise ValueError(f"`sampler.join_hold`: the previous chunk's plan has shape {tuple(ref.shape)}, the chunk "
                             f"being sampled {tuple(sample.shape)} (call policy.reset() when the batch changes).")
        return ref.to(sample.device, sample.dtype)

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor | GuidedConditioning | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """LeRobot's sampling loop with the UNet call replaced by :meth:`denoise` (and :meth:`bound`)."""
        if not isinstance(global_cond, GuidedConditioning):
            if self.action_bounds is not None:
                raise NotImplementedError("`action_bounds` applies to guided sampling (PrefPIPolicy.select_action).")
            return super().conditional_sample(batch_size, global_cond, generator, noise)
        device = get_device_from_parameters(self)
        dtype = get_dtype_from_parameters(self)
        sample, self._actor_noise = (noise if noise is not None else self._actor_noise), None
        if sample is None:
            shape = (batch_size, self.config.horizon, self.config.action_feature.shape[0])
            sample = torch.randn(size=shape, dtype=dtype, device=device, generator=generator)
        reference = self._join_reference(sample)
        self.noise_scheduler.set_timesteps(self.num_inference_steps)
        timesteps = self.noise_scheduler.timesteps
        for i, t in enumerate(timesteps):
            model_output = self.denoise(sample, t, global_cond, i, len(timesteps))
            if reference is not None:
                model_output = self.hold(model_output, sample, t, reference)
            if self.action_bounds is not None:
                model_output = self.bound(model_output, sample, t)
            sample = self.noise_scheduler.step(model_output, t, sample, generator=generator).prev_sample
        self.last_sample = sample
        return sample


class GuidedDiffusionPolicy(DiffusionPolicy):
    """LeRobot's ``DiffusionPolicy`` (queues, select_action, forward) over :class:`PrefPIDiffusionModel`.

    Used as the backbone inside ``PrefPIPolicy``; its state-dict keys (``diffusion.*``) are those
    of a plain LeRobot diffusion policy plus ``diffusion.condition_embedding.weight`` (and
    ``diffusion.condition_mlp.*`` with the ``mlp`` condition path).
    """

    name = "prefpi_diffusion_backbone"

    def __init__(self, config: DiffusionConfig, *, guidance: ClassifierFreeGuidance, condition_embed_dim: int,
                 condition_path: str = "embedding", condition_mlp_dim: int = 256,
                 action_bounds: Sequence[Sequence[float]] | None = None, sampler: SamplerConfig | None = None):
        # Not DiffusionPolicy.__init__: it would build a second, unguided DiffusionModel.
        require_package("diffusers", extra="diffusion")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self._queues = None
        self.diffusion = PrefPIDiffusionModel(config, guidance, condition_embed_dim, condition_path=condition_path,
                                              condition_mlp_dim=condition_mlp_dim, action_bounds=action_bounds)
        self.sampler = sampler if sampler is not None else SamplerConfig()
        self.reset()

    def set_guider(self, guider: ClassifierFreeGuidance) -> None:
        """Sample with ``guider`` from the next action chunk on."""
        self.diffusion.guidance = guider

    def set_sampler(self, sampler: SamplerConfig) -> None:
        """Sample with ``sampler``'s options from the next action chunk on."""
        self.sampler = sampler

    def reset(self) -> None:
        """LeRobot's queues, and no previous plan for the join hold."""
        super().reset()
        self._plan: Tensor | None = None  # (B, horizon, action_dim): the last chunk sampled by select_action
        self.diffusion.join_reference = None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """LeRobot's ``select_action``; with ``sampler.join_hold`` a new chunk's first entries are held to what
        the previous chunk planned for the same time steps."""
        hold = self.sampler.join_hold
        if len(self._queues[ACTION]) > 0:
            return super().select_action(batch, noise=noise)
        k = self.config.n_action_steps  # the previous chunk's entry k is the new chunk's entry 0
        n = min(hold, self.config.horizon - k)
        plan = self._plan
        fits = plan is not None and plan.shape[0] == batch[OBS_STATE].shape[0]
        self.diffusion.join_reference = plan[:, k:k + n] if hold and n > 0 and fits else None
        try:
            action = super().select_action(batch, noise=noise)
        finally:
            self.diffusion.join_reference = None
        self._plan = self.diffusion.last_sample if hold else None
        return action


def join_weights(n: int, device=None, dtype=None) -> Tensor:
    """The join hold's weights over a chunk's first n entries, (n,): 1, 1 - 1/n, ..., 1/n."""
    return 1.0 - torch.arange(n, device=device, dtype=dtype) / n


def _global_cond_dim(unet: nn.Module, config: DiffusionConfig) -> int:
    """The UNet's global conditioning width (observation features), before any widening."""
    for block in unet.modules():
        if isinstance(block, DiffusionConditionalResidualBlock1d):
            return block.cond_encoder[1].in_features - config.diffusion_step_embed_dim
    raise ValueError("LeRobot's diffusion UNet has no conditional residual block (did LeRobot change its layout?)")
