"""LeRobot's pi0, pi0.5 and SmolVLA with the ``[cfg]`` prompt condition and guided sampling.

**The condition is text.** A preference-branch sample's task is ``"[cfg] <task>"``; LeRobot's
own prompt steps and tokenizer turn it into tokens (pi0.5: ``"Task: [cfg] <task>, State: ...;
\\nAction: "``). ``[cfg]`` is *not* a special token: it stays tokenizer-agnostic (PaliGemma's
SentencePiece, SmolVLM's BPE, the tiny local tokenizer), adds no embedding rows (pi0/pi0.5
hard-code PaliGemma's 257,152-entry vocabulary, so a plain checkpoint loads unchanged), and its
sub-word pieces start from pretrained embeddings. Training is LeRobot's ``forward``, unchanged.

**Guided sampling** (one action chunk for B observations), ``v = v_u + w (v_c - v_u)``:

1. Prefix: the two prompts ``[uncond; cond]`` (2B) over the B observations, the images encoded
   *once* (``embed_prefix``), then LeRobot's prefix pass — one batched VLM call whose KV cache
   holds both branches.
2. Every Euler step: the velocity function LeRobot's ``euler_integrate`` calls
   (``denoise_step``) runs the action expert once on ``[x_t; x_t]`` (2B) against that cache and
   returns the combined velocity (B). ``x_t`` itself stays (B, chunk, action_dim).
3. A branch that is never needed (w = 0, w = 1, guidance disabled) is never built: LeRobot's own
   sampling runs on that branch's prompt alone. Steps outside a partial guidance window run one
   branch against its half of the cache.

The seams are overrides of LeRobot methods (``embed_prefix``, ``denoise_step``, and the policy's
``predict_action_chunk`` / SmolVLA's ``_get_action_chunk`` choosing the prompts); LeRobot's
``sample_actions`` and ``euler_integrate`` run as they are. The guided mode is recognised from
the shapes alone (2B prompts for B observations), so training is untouched.

State-dict keys are exactly LeRobot's (``model.*``): plain pi0/pi0.5/SmolVLA checkpoints load as
they are, with LeRobot's own key fixes (:meth:`GuidedFlowPolicy.adapt_plain_state_dict`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import Any

import torch
from lerobot.policies.pi0 import modeling_pi0, processor_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi05 import modeling_pi05, processor_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.smolvla import modeling_smolvla, processor_smolvla
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.processor import (
    NewLineTaskProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    TokenizerProcessorStep,
)
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from lerobot.utils.import_utils import require_package
from torch import Tensor

from lerobot_prefpi.policy.condition_prompt import BRANCHES, PrefPIConditionPromptStep, branch_keys
from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
from lerobot_prefpi.policy.guidance import ClassifierFreeGuidance
from lerobot_prefpi.policy.vlm_size import NUM_HEADS, NUM_KV_HEADS, VLMSizeConfig

# ---- small tensor helpers ---------------------------------------------------------------


def _twice(x: Tensor) -> Tensor:
    return torch.cat([x, x])


def _select_cache(cache: Any, index: slice) -> Any:
    """The rows ``index`` of a transformers ``DynamicCache`` (as LeRobot's clone_past_key_values builds one)."""
    if cache is None:
        return None
    from transformers import DynamicCache

    return DynamicCache(tuple((k[index], v[index], sliding) for k, v, sliding in cache))


def _pad_right(tokens: Tensor, masks: Tensor, length: int) -> tuple[Tensor, Tensor]:
    extra = length - tokens.shape[1]
    if extra == 0:
        return tokens, masks
    return (torch.nn.functional.pad(tokens, (0, extra), value=0),
            torch.nn.functional.pad(masks, (0, extra), value=False))


def branches_used(guidance: ClassifierFreeGuidance, num_steps: int) -> tuple[bool, bool]:
    """Whether any of the ``num_steps`` Euler steps needs the (uncond, cond) branch."""
    return guidance.uses(num_steps)


# ---- the model: guided prefix and velocity ----------------------------------------------


class GuidedFlowModel:
    """Mixin over LeRobot's ``PI0Pytorch`` / ``PI05Pytorch`` / ``VLAFlowMatching``.

    Called with as many prompts as observations, everything is LeRobot's. Called with ``[uncond;
    cond]`` prompts (2B) for B observations (what :class:`GuidedFlowPolicy` passes), the prefix
    covers both branches and the velocity is guided.
    """

    guidance: ClassifierFreeGuidance
    num_steps_field = "num_inference_steps"

    def _shares_observation_encoding(self) -> bool:
        return True

    def embed_prefix(self, images, img_masks, tokens, masks, **extra):
        """LeRobot's prefix; for 2B prompts, both branches' prefixes with the images encoded once.

        Returns ``(embs (N, L, D), pad_masks (N, L), att_masks (N, L))``, N = number of prompts.
        """
        n_obs = images[0].shape[0] if images else (extra["state"].shape[0] if "state" in extra else tokens.shape[0])
        if tokens.shape[0] == n_obs:
            return super().embed_prefix(images, img_masks, tokens, masks, **extra)
        if tokens.shape[0] != 2 * n_obs:
            raise ValueError(f"guided prefix: expected {2 * n_obs} prompts ([uncond; cond]) for {n_obs} observations, "
                             f"got {tokens.shape[0]}.")
        if not images or not self._shares_observation_encoding():
            return super().embed_prefix([_twice(i) for i in images], [_twice(m) for m in img_masks], tokens, masks,
                                        **{k: _twice(v) for k, v in extra.items()})
        b = n_obs
        # LeRobot's prefix is [observation tokens (images...); prompt (; state)]: build the uncond
        # prefix in full, the cond one from the prompt alone, and share the observation part.
        emb_u, pad_u, att_u = super().embed_prefix(images, img_masks, tokens[:b], masks[:b], **extra)
        emb_p, pad_p, att_p = super().embed_prefix([], [], tokens[b:], masks[b:], **extra)
        n = emb_u.shape[1] - emb_p.shape[1]
        emb_c = torch.cat([emb_u[:, :n], emb_p], dim=1)
        pad_c = torch.cat([pad_u[:, :n], pad_p], dim=1)
        att_c = torch.cat([att_u[:, :n], att_p.to(att_u.dtype)], dim=1)
        return torch.cat([emb_u, emb_c]), torch.cat([pad_u, pad_c]), torch.cat([att_u, att_c])

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep, **extra):
        """The velocity LeRobot's ``euler_integrate`` integrates, guided when the prefix holds 2B prompts.

        ``x_t`` (B, chunk, max_action_dim), ``timestep`` (B,); ``extra``: pi0's ``state`` (B, ...).
        """
        b = x_t.shape[0]
        if prefix_pad_masks.shape[0] == b:
            return super().denoise_step(prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values,
                                        x_t=x_t, timestep=timestep, **extra)
        step, n = self._step(timestep)
        need_uncond, need_cond = self.guidance.branches(step, n)
        if need_uncond and need_cond:  # one action-expert call on [uncond; cond]
            v = super().denoise_step(prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values,
                                     x_t=_twice(x_t), timestep=_twice(timestep),
                                     **{k: _twice(v) for k, v in extra.items()})
            return self.guidance.combine_batched(v, step, n)
        half = slice(b, 2 * b) if need_cond else slice(0, b)
        v = super().denoise_step(prefix_pad_masks=prefix_pad_masks[half],
                                 past_key_values=_select_cache(past_key_values, half),
                                 x_t=x_t, timestep=timestep, **extra)
        return self.guidance.combine(None if need_cond else v, v if need_cond else None, step, n)

    def _step(self, timestep: Tensor) -> tuple[int, int]:
        """(k, n): this Euler step's index (0 = first, pure-noise step) and the number of steps.

        euler_integrate's time is ``1 - k / n`` at step k; rounded back to k exactly.
        """
        n = int(getattr(self.config, self.num_steps_field))
        return round((1.0 - float(timestep.reshape(-1)[0])) * n), n


@contextmanager
def sized_paligemma(module: ModuleType, config: PI0Config | PI05Config, size: VLMSizeConfig | None) -> Iterator[None]:
    """While LeRobot's pi0/pi0.5 model is built, use ``size`` where LeRobot hard-codes sizes.

    LeRobot reads the Gemma sizes from ``get_gemma_config(variant)`` and sets SigLIP's sizes
    inside ``PaliGemmaWithExpertModel.__init__``; these two module-level names of ``module``
    (``modeling_pi0`` / ``modeling_pi05``) are redirected for the duration of the build, and
    every class and line of LeRobot's construction code runs as is. ``size=None``: nothing is
    touched (the full-size path).
    """
    if size is None:
        yield
        return
    if config.paligemma_variant == config.action_expert_variant:
        raise ValueError(
            f"`policy.vlm_size` needs distinct backbone.paligemma_variant and backbone.action_expert_variant, "
            f"got {config.paligemma_variant!r} for both."
        )
    gemma = {
        config.paligemma_variant: module.GemmaConfig(
            width=size.width, depth=size.depth, mlp_dim=size.mlp_dim, num_heads=NUM_HEADS,
            num_kv_heads=NUM_KV_HEADS, head_dim=size.head_dim),
        config.action_expert_variant: module.GemmaConfig(
            width=size.expert_width, depth=size.depth, mlp_dim=size.expert_mlp_dim, num_heads=NUM_HEADS,
            num_kv_heads=NUM_KV_HEADS, head_dim=size.head_dim),
    }
    paligemma_cls = module.PaliGemmaForConditionalGenerationWithPiGemma

    def sized_vlm(config):
        vision = config.vision_config
        vision.hidden_size, vision.intermediate_size = size.vision_width, size.vision_mlp_dim
        vision.num_hidden_layers, vision.num_attention_heads = size.vision_depth, size.vision_heads
        vision.patch_size = size.patch_size
        vision.projection_dim = config.text_config.hidden_size  # LeRobot: 2048 (gemma_2b's width)
        return paligemma_cls(config=config)

    saved = module.get_gemma_config, module.PaliGemmaForConditionalGenerationWithPiGemma
    module.get_gemma_config, module.PaliGemmaForConditionalGenerationWithPiGemma = gemma.__getitem__, sized_vlm
    try:
        yield
    finally:
        module.get_gemma_config, module.PaliGemmaForConditionalGenerationWithPiGemma = saved


class GuidedPI0Model(GuidedFlowModel, modeling_pi0.PI0Pytorch):
    def __init__(self, config: PI0Config, rtc_processor=None, *, guidance: ClassifierFreeGuidance,
                 vlm_size: VLMSizeConfig | None = None):
        with sized_paligemma(modeling_pi0, config, vlm_size):
            super().__init__(config, rtc_processor=rtc_processor)
        self.guidance = guidance


class GuidedPI05Model(GuidedFlowModel, modeling_pi05.PI05Pytorch):
    def __init__(self, config: PI05Config, rtc_processor=None, *, guidance: ClassifierFreeGuidance,
                 vlm_size: VLMSizeConfig | None = None):
        with sized_paligemma(modeling_pi05, config, vlm_size):
            super().__init__(config, rtc_processor=rtc_processor)
        self.guidance = guidance


# ---- the policies -------------------------------------------------------------------------


class GuidedFlowPolicy:
    """Mixin over LeRobot's flow policies: hands the model the prompts guidance needs.

    Inference batches must carry both branches' tokens (``observation.language.tokens_uncond`` /
    ``..._cond`` + masks), which PrefPI's preprocessor adds (:class:`PrefPIConditionPromptStep`).
    """

    guidance: ClassifierFreeGuidance
    model: GuidedFlowModel

    def _sampling_batch(self, batch: dict[str, Any], noise: Tensor | None) -> tuple[dict[str, Any], Tensor | None]:
        """``batch`` with the prompt(s) to sample from in LeRobot's token keys, and the noise."""
        used = dict(zip(BRANCHES, branches_used(self.guidance, self._num_steps()), strict=True))
        prompts = []
        for branch in BRANCHES:
            if not used[branch]:
                continue
            tokens_key, mask_key = branch_keys(branch)
            if tokens_key not in batch or mask_key not in batch:
                raise ValueError(
                    f"guided sampling needs {tokens_key!r} and {mask_key!r} in the batch (both prompts' tokens); "
                    f"got {sorted(k for k in batch if k.startswith('observation.language'))}. Preprocess with "
                    "PrefPI's pipeline (make_pre_post_processors(policy.config) or the checkpoint's "
                    "policy_preprocessor.json), which adds them."
                )
            prompts.append((batch[tokens_key], batch[mask_key]))
        if len(prompts) == 1:
            tokens, masks = prompts[0]
        else:  # [uncond; cond]; SmolVLA pads each prompt set to its own longest, so equalise
            length = max(t.shape[1] for t, _ in prompts)
            padded = [_pad_right(t, m, length) for t, m in prompts]
            tokens = torch.cat([t for t, _ in padded])
            masks = torch.cat([m for _, m in padded])
            if noise is None:  # one noise draw per observation, shared by both branches
                b = prompts[0][0].shape[0]
                noise = self.model.sample_noise((b, self.config.chunk_size, self.config.max_action_dim), tokens.device)
        return {**batch, OBS_LANGUAGE_TOKENS: tokens, OBS_LANGUAGE_ATTENTION_MASK: masks}, noise

    def _num_steps(self) -> int:
        return int(getattr(self.config, self.model.num_steps_field))

    def set_guider(self, guider: ClassifierFreeGuidance) -> None:
        """Sample with ``guider`` from the next action chunk on."""
        self.guidance = self.model.guidance = guider

    def adapt_plain_state_dict(self, state: dict[str, Tensor]) -> dict[str, Tensor]:
        """A plain LeRobot checkpoint's tensors, with the key fixes LeRobot's ``from_pretrained`` applies."""
        return state


class _GuidedPaliGemmaPolicy(GuidedFlowPolicy):
    model_cls: type  # GuidedPI0Model / GuidedPI05Model

    def __init__(self, config: PI0Config | PI05Config, *, guidance: ClassifierFreeGuidance,
                 vlm_size: VLMSizeConfig | None = None):
        # Not PI0Policy/PI05Policy.__init__: it would build a second, unguided (full-size) model.
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.guidance = guidance
        self.init_rtc_processor()
        self.model = self.model_cls(config, self.rtc_processor, guidance=guidance, vlm_size=vlm_size)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """Guided chunk, (B, chunk_size, action_dim); ``noise`` (B, chunk_size, max_action_dim)."""
        batch, noise = self._sampling_batch(batch, noise)
        return super().predict_action_chunk(batch, noise=noise, **kwargs)

    def adapt_plain_state_dict(self, state: dict[str, Tensor]) -> dict[str, Tensor]:
        # As PI0Policy/PI05Policy.from_pretrained: openpi key fixes, then the "model." prefix.
        fixed = self._fix_pytorch_state_dict_keys(state, self.config)
        return {k if k.startswith("model.") else f"model.{k}": v for k, v in fixed.items()}


class GuidedPI0Policy(_GuidedPaliGemmaPolicy, modeling_pi0.PI0Policy):
    """LeRobot's ``PI0Policy`` over :class:`GuidedPI0Model` (keys, queues, forward: LeRobot's)."""

    name = "prefpi_pi0_backbone"
    model_cls = GuidedPI0Model


class GuidedPI05Policy(_GuidedPaliGemmaPolicy, modeling_pi05.PI05Policy):
    """LeRobot's ``PI05Policy`` over :class:`GuidedPI05Model`."""

    name = "prefpi_pi05_backbone"
    model_cls = GuidedPI05Model


class GuidedSmolVLAModel(GuidedFlowModel, modeling_smolvla.VLAFlowMatching):
    num_steps_field = "num_steps"

    def __init__(self, config: SmolVLAConfig, rtc_processor=None, *, guidance: ClassifierFreeGuidance):
        super().__init__(config, rtc_processor=rtc_processor)
        self.guidance = guidance

    def _shares_observation_encoding(self) -> bool:
        return self.config.prefix_length <= 0  # else every prefix is padded to prefix_length


class GuidedSmolVLAPolicy(GuidedFlowPolicy, modeling_smolvla.SmolVLAPolicy):
    """LeRobot's ``SmolVLAPolicy`` over :class:`GuidedSmolVLAModel`."""

    name = "prefpi_smolvla_backbone"

    def __init__(self, config: SmolVLAConfig, *, guidance: ClassifierFreeGuidance):
        require_package("transformers", extra="smolvla")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.guidance = guidance
        self.init_rtc_processor()
        self.model = GuidedSmolVLAModel(config, self.rtc_processor, guidance=guidance)
        self.reset()

    def _get_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        # SmolVLA's select_action and predict_action_chunk both sample through here.
        batch, noise = self._sampling_batch(batch, noise)
        return super()._get_action_chunk(batch, noise, **kwargs)


def make_guided_flow_policy(config: PrefPIConfig, guidance: ClassifierFreeGuidance) -> PreTrainedPolicy:
    """The guided LeRobot pi0 / pi05 / smolvla policy for ``config.backbone``."""
    kind = config.backbone_type
    if kind == "pi0":
        return GuidedPI0Policy(config.backbone, guidance=guidance, vlm_size=config.vlm_size)
    if kind == "pi05":
        return GuidedPI05Policy(config.backbone, guidance=guidance, vlm_size=config.vlm_size)
    if kind == "smolvla":
        return GuidedSmolVLAPolicy(config.backbone, guidance=guidance)
    raise ValueError(f"make_guided_flow_policy: backbone must be 'pi0', 'pi05' or 'smolvla', got {kind!r}.")


# ---- processors ---------------------------------------------------------------------------

_PROCESSORS = {
    # backbone: (LeRobot processor module, factory name, class of the prompt step before the tokenizer)
    "pi0": (processor_pi0, "make_pi0_pre_post_processors", processor_pi0.Pi0NewLineProcessor),
    "pi05": (processor_pi05, "make_pi05_pre_post_processors", processor_pi05.Pi05PrepareStateTokenizerProcessorStep),
    "smolvla": (processor_smolvla, "make_smolvla_pre_post_processors", NewLineTaskProcessorStep),
}


@contextmanager
def _tokenizer_named(module: ModuleType, name: str | None) -> Iterator[None]:
    """While ``module``'s processor factory runs, build its TokenizerProcessorStep with tokenizer ``name``.

    pi0/pi0.5 hard-code ``google/paligemma-3b-pt-224`` (loaded as soon as the step is built);
    ``PrefPIConfig.tokenizer_name`` replaces it. The step is LeRobot's own class.
    """
    if name is None:
        yield
        return

    def named(**kwargs):
        return TokenizerProcessorStep(**{**kwargs, "tokenizer_name": name})

    saved = module.TokenizerProcessorStep
    module.TokenizerProcessorStep = named
    try:
        yield
    finally:
        module.TokenizerProcessorStep = saved


def make_flow_pre_post_processors(
    config: PrefPIConfig,
    dataset_stats: dict[str, dict[str, Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The backbone's LeRobot pipelines, its prompt steps wrapped by :class:`PrefPIConditionPromptStep`.

    ``dataset_meta`` is accepted for LeRobot's factory signature; the flow pipelines don't use it.
    """
    module, factory, prompt_cls = _PROCESSORS[config.backbone_type]
    with _tokenizer_named(module, config.tokenizer_name):
        pre, post = getattr(module, factory)(config.backbone, dataset_stats=dataset_stats)
    steps = list(pre.steps)
    i = next((k for k, s in enumerate(steps) if isinstance(s, TokenizerProcessorStep)), None)
    if i is None or i == 0 or not isinstance(steps[i - 1], prompt_cls):
        raise RuntimeError(
            f"make_flow_pre_post_processors: LeRobot's {factory} no longer ends its prompt with "
            f"[{prompt_cls.__name__}, TokenizerProcessorStep]; got {[type(s).__name__ for s in steps]}."
        )
    steps[i - 1 : i + 1] = [PrefPIConditionPromptStep(condition_token=config.condition_token,
                                                       prompt_steps=[steps[i - 1], steps[i]])]
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=steps, name=pre.name, to_transition=pre.to_transition, to_output=pre.to_output
    )
    return pre, post
