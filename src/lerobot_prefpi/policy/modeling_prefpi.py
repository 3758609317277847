"""`PrefPIPolicy`: one network, two branches, classifier-free guidance at inference.

Training (``forward``): each sample's branch comes from its ``task`` string — prompts starting
with ``config.condition_token`` train the preference branch, all others the unconditional one.
Inference (``select_action`` / ``predict_action_chunk``): every denoising step combines the two
branches, ``pred = pred_uncond + w (pred_cond - pred_uncond)`` with ``w = config.guidance.scale``.

    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    policy = PrefPIPolicy.from_pretrained("outputs/steer/iter_002/pretrained_model")
    policy.config.guidance.scale = 2.0   # takes effect at the next action chunk

Start from a plain LeRobot checkpoint (same weights; the condition embedding is new):

    policy = PrefPIPolicy.from_backbone_pretrained("outputs/base/checkpoints/last/pretrained_model")
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import hf_hub_download
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import get_device_from_parameters
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from safetensors.torch import load_file
from torch import Tensor

from lerobot_prefpi.policy.condition import CONDITION_KEY, condition_from_tasks
from lerobot_prefpi.policy.condition_prompt import TASK_AS_GIVEN_KEY
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig, read_config
from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance, GuidanceConfig, make_guider
from lerobot_prefpi.policy.guidance_weights import GuidanceWeights
from lerobot_prefpi.policy.noise_actor import NoiseActor
from lerobot_prefpi.policy.sampler import SamplerConfig

logger = logging.getLogger(__name__)


def make_backbone(config: PrefPIConfig, guidance: ClassifierFreeGuidance) -> PreTrainedPolicy:
    """The guided LeRobot backbone policy for ``config.backbone``."""
    kind = config.backbone_type
    if kind == "diffusion":
        from lerobot_prefpi.policy.backbones.diffusion import GuidedDiffusionPolicy

        return GuidedDiffusionPolicy(
            config.backbone, guidance=guidance, condition_embed_dim=config.condition_embed_dim,
            condition_path=config.condition_path, condition_mlp_dim=config.condition_mlp_dim,
            action_bounds=config.action_bounds, sampler=config.sampler,
        )
    from lerobot_prefpi.policy.backbones.flow import make_guided_flow_policy

    return make_guided_flow_policy(config, guidance)


class PrefPIPolicy(PreTrainedPolicy):
    """Preference-guided policy over a LeRobot backbone (``config.backbone``)."""

    config_class = PrefPIConfig
    name = "prefpi"

    def __init__(self, config: PrefPIConfig, **kwargs: Any):
        # kwargs: LeRobot's make_policy passes dataset_stats / dataset_meta (unused: the
        # normalisation lives in the processors).
        super().__init__(config)
        config.sync_backbone()
        _check_backbone_features(config)
        config.validate_features()
        self.guidance = make_guider(config.guidance)
        self.backbone = make_backbone(config, self.guidance)
        if config.guidance_weights is not None:
            self.set_guidance_weights(GuidanceWeights(config.guidance_weights))
        if config.noise_actor is not None:
            self.set_noise_actor(NoiseActor(config.noise_actor))
        if config.init_from:
            self.load_backbone_weights(config.init_from)
            config.base_policy, config.init_from = config.init_from, None

    # ---- LeRobot policy interface ---------------------------------------------------------

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        self.backbone.reset()

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a batch whose ``task`` strings pick each sample's branch.

        Returns ``(loss, {"cond_fraction": share of preference-branch samples})``.
        """
        if "task" not in batch:
            raise ValueError(
                "PrefPIPolicy.forward needs the batch's `task` field (list[str], one prompt per sample) "
                f"to choose each sample's branch; got keys {sorted(batch)}."
            )
        condition = self.batch_condition(batch)
        loss, output = self.backbone.forward({**batch, CONDITION_KEY: condition})
        info = dict(output or {})
        info["cond_fraction"] = condition.float().mean().item()
        return loss, info

    def batch_condition(self, batch: dict[str, Any]) -> Tensor:
        """Each sample's branch from its ``task`` string, (B,) long: 1 = preference, 0 = unconditional."""
        # Flow backbones' prompt steps rewrite `task` (pi0.5: "Task: ..., State: ..."); PrefPI's
        # prompt step keeps the task as given under TASK_AS_GIVEN_KEY.
        tasks = batch[TASK_AS_GIVEN_KEY] if TASK_AS_GIVEN_KEY in batch else batch["task"]
        return condition_from_tasks(tasks, self.config.condition_token, device=get_device_from_parameters(self))

    def denoising_prediction(self, batch: dict[str, Any], noise: Tensor, timesteps: Tensor,
                             condition: Tensor | None = None) -> Tensor:
        """The UNet's prediction, (B, T, action_dim), for the batch's actions noised with ``noise``
        (B, T, action_dim) at ``timesteps`` (B,), in the branch ``condition`` ((B,) long: 0
        unconditional, 1 preferred; default all unconditional). Diffusion backbone only.
        """
        noisy = self._diffusion().noise_scheduler.add_noise(batch["action"], noise, timesteps)
        return self.unet_prediction(batch, noisy, timesteps, condition)

    def unet_prediction(self, batch: dict[str, Any], noisy: Tensor, timesteps: Tensor,
                        condition: Tensor | None = None) -> Tensor:
        """The UNet's prediction, (B, T, action_dim), for noised action chunks ``noisy`` at
        ``timesteps`` (B,), given the batch's observations, in the branch ``condition`` (as above)."""
        model = self._diffusion()
        batch = dict(batch)
        if self.config.image_features:
            for key in self.config.image_features:
                if self.config.n_obs_steps == 1 and batch[key].ndim == 4:
                    batch[key] = batch[key].unsqueeze(1)
            batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        if condition is None:
            condition = torch.zeros(noisy.shape[0], dtype=torch.long, device=noisy.device)
        batch[CONDITION_KEY] = condition
        return model.unet(noisy, timesteps, global_cond=model._prepare_global_conditioning(batch))

    def set_guidance(self, guidance: GuidanceConfig) -> None:
        """Sample with ``guidance`` (held, not copied) from the next action chunk on: the guider for its type
        replaces the policy's and its backbone's."""
        self.config.guidance = guidance
        self.guidance = make_guider(guidance)
        self.backbone.set_guider(self.guidance)

    def set_sampler(self, sampler: SamplerConfig) -> None:
        """Sample chunks with ``sampler`` (held, not copied; ``policy/sampler.py``) from the next chunk on. Its
        ``join_hold`` acts on the diffusion backbone only."""
        self.config.check_sampler(sampler)
        self.config.sampler = sampler
        if not self.config.is_flow:
            self.backbone.set_sampler(sampler)

    def set_guidance_weights(self, weights: GuidanceWeights | None) -> None:
        """Sample with these learned where-to-guide weights (None: none) from the next chunk on; they are saved with
        the policy (buffers in its state dict, their shape in ``config.guidance_weights``). Diffusion backbone."""
        model = self._diffusion()
        if weights is not None:
            weights = weights.to(get_device_from_parameters(self))
        model.guidance_weights = weights
        self.config.guidance_weights = None if weights is None else weights.config

    def set_noise_actor(self, actor: NoiseActor | None) -> None:
        """Start each new chunk's sampler from ``actor``'s noise for the observation (None: from N(0, I)); saved with
        the policy (its weights in the state dict, its shape in ``config.noise_actor``). Diffusion backbone."""
        model = self._diffusion()
        if actor is not None:
            actor = actor.to(get_device_from_parameters(self)).eval().requires_grad_(False)
        model.noise_actor = actor
        self.config.noise_actor = None if actor is None else actor.config

    def guidance_features(self, batch: dict[str, Any]) -> Tensor:
        """The observation features the learned guidance weights read, (B, F), for a normalised batch with the
        observation history (B, n_obs_steps, ...) per feature. Diffusion backbone."""
        model = self._diffusion()
        batch = dict(batch)
        if self.config.image_features:
            batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        return model.observation_features(batch)

    def _diffusion(self):
        if self.config.backbone_type != "diffusion":
            raise NotImplementedError(
                f"denoising predictions (--method=dpo, --train.reference_weight), learned guidance weights and the "
                f"noise actor (--method=dsrl) need the diffusion backbone, "
                f"not {self.config.backbone_type!r}."
            )
        return self.backbone.diffusion

    def denoising_error(self, batch: dict[str, Any], noise: Tensor, timesteps: Tensor,
                        pred: Tensor | None = None) -> Tensor:
        """Per-sample denoising MSE of the unconditional branch, (B,), for given noise and timesteps.

        The quantity Diffusion-DPO compares between the policy and a frozen reference (same noise,
        same timesteps); padded action steps are masked. ``pred``: the unconditional prediction
        :meth:`denoising_prediction` gave for them, if already computed. Diffusion backbone only.
        """
        if pred is None:
            pred = self.denoising_prediction(batch, noise, timesteps)
        target = noise if self.config.backbone.prediction_type == "epsilon" else batch["action"]
        err = ((pred - target) ** 2).mean(-1)  # (B, T)
        valid = (~batch["action_is_pad"]).float() if "action_is_pad" in batch else torch.ones_like(err)
        return (err * valid).sum(1) / valid.sum(1).clamp_min(1.0)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Guided action chunk, (B, n_action_steps, action_dim)."""
        self.guidance.observe()  # a new chunk: the last one's guidance weights forgotten
        return self.backbone.predict_action_chunk(batch, **kwargs)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Next guided action, (B, action_dim); a new chunk is sampled when the queue is empty."""
        self.guidance.observe()  # a chunk sampled now gets its own guidance weights
        return self.backbone.select_action(batch, **kwargs)

    def _get_default_peft_targets(self) -> dict[str, Any] | None:
        """LeRobot's ``--peft`` defaults: the paper's LoRA preset for pi0/pi0.5 (``policy/lora.py``)."""
        if self.config.backbone_type not in ("pi0", "pi05"):
            return None
        from lerobot_prefpi.policy.lora import paper_lora_targets

        return paper_lora_targets(self.config.backbone_type)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: PrefPIConfig | None = None,
                        **kwargs: Any) -> PrefPIPolicy:
        """LeRobot's ``from_pretrained``; a local checkpoint's config is read with :func:`read_config`, so one an
        older version saved (guidance fields that have moved or were removed since) loads as this version's."""
        if config is None and Path(pretrained_name_or_path).is_dir():
            config = read_config(pretrained_name_or_path, cli_overrides=kwargs.pop("cli_overrides", None))
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # ---- starting from a plain LeRobot checkpoint -----------------------------------------

    @classmethod
    def from_backbone_pretrained(cls, path: str | Path, **config_kwargs: Any) -> PrefPIPolicy:
        """A PrefPI policy initialised from a plain LeRobot checkpoint (dir or Hub repo id).

        The backbone config and weights are the checkpoint's; ``config_kwargs`` set the other
        ``PrefPIConfig`` fields (``guidance=CFGConfig(scale=3)``, ``device="cuda"``...).
        """
        config = PrefPIConfig(init_from=str(path), **config_kwargs)
        policy = cls(config)
        policy.to(config.device)
        return policy

    def load_backbone_weights(self, path: str | Path) -> None:
        """Load a plain LeRobot checkpoint's weights into the backbone.

        Layers PrefPI widened for the condition (the diffusion UNet's FiLM inputs) take the
        checkpoint's weights in their leading columns; the extra columns stay zero. Everything
        else must match exactly; the condition embedding is the only new tensor.
        """
        state = load_file(_resolve_weights_file(path), device="cpu")
        adapt = getattr(self.backbone, "adapt_plain_state_dict", None)
        if adapt is not None:  # flow backbones: the key fixes LeRobot's own from_pretrained applies
            state = adapt(state)
        own = self.backbone.state_dict()
        unexpected = sorted(set(state) - set(own))
        missing = sorted(k for k in set(own) - set(state) if not k.startswith(_NEW_TENSOR_PREFIXES))
        if unexpected or missing:
            raise ValueError(
                f"`policy.init_from` ({path}) does not match the {self.config.backbone_type} backbone: "
                f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}."
            )
        merged = {}
        for key, src in state.items():
            dst = own[key]
            if src.shape == dst.shape:
                merged[key] = src
            elif src.ndim == 2 and dst.ndim == 2 and src.shape[0] == dst.shape[0] and src.shape[1] < dst.shape[1]:
                widened = torch.zeros_like(dst)
                widened[:, : src.shape[1]] = src
                merged[key] = widened
            else:
                raise ValueError(
                    f"`policy.init_from` ({path}): tensor {key!r} has shape {tuple(src.shape)}, the backbone "
                    f"expects {tuple(dst.shape)} (do the checkpoint's features match the dataset's?)."
                )
        self.backbone.load_state_dict(merged, strict=False)


# Tensors PrefPI adds to a plain backbone (absent from plain checkpoints; initialised so that the
# plain checkpoint's behaviour is reproduced).
_NEW_TENSOR_PREFIXES = ("diffusion.condition_embedding.", "diffusion.condition_mlp.", "diffusion.guidance_weights.",
                         "diffusion.noise_actor.")


def _resolve_weights_file(path: str | Path) -> str:
    if os.path.isdir(path):
        file = Path(path) / SAFETENSORS_SINGLE_FILE
        if not file.is_file():
            raise FileNotFoundError(f"`policy.init_from`: no {SAFETENSORS_SINGLE_FILE} in {path}.")
        return str(file)
    return hf_hub_download(repo_id=str(path), filename=SAFETENSORS_SINGLE_FILE)


def _check_backbone_features(config: PrefPIConfig) -> None:
    """A clear error when the features cannot feed the backbone (beyond LeRobot's own checks)."""
    if config.backbone_type != "diffusion":
        return
    inputs = config.input_features or {}
    if OBS_STATE not in inputs:
        raise ValueError(
            f"prefpi with the diffusion backbone needs the input feature {OBS_STATE!r}; the dataset/env "
            f"provides {sorted(inputs)}."
        )
    if not config.image_features and OBS_ENV_STATE not in inputs:
        raise ValueError(
            f"prefpi with the diffusion backbone needs camera features ({OBS_IMAGES}.*) and/or "
            f"{OBS_ENV_STATE!r} besides {OBS_STATE!r}; got {sorted(inputs)}."
        )
    if not config.output_features or "action" not in config.output_features:
        raise ValueError(
            f"prefpi needs the output feature 'action'; got {sorted(config.output_features or {})}."
        )
