"""`PrefPIConfig`: the ``prefpi`` policy type, a backbone policy plus a preference condition.

Usage from LeRobot's CLI (the plugin is discovered by itself):

    lerobot-train --policy.type=prefpi --policy.backbone.type=diffusion \
        --policy.backbone.horizon=16 --policy.guidance.scale=5 \
        --dataset.repo_id=me/rollouts --policy.push_to_hub=false

Start from an existing plain LeRobot checkpoint (its architecture and weights are reused; the
condition embedding is new and zero-initialised, so the initial policy equals the checkpoint):

    lerobot-train --policy.type=prefpi --policy.init_from=outputs/base/checkpoints/last/pretrained_model ...

The condition is the prompt: a training sample belongs to the preference branch iff its ``task``
string starts with ``condition_token`` (``"[cfg]"``); every other sample trains the unconditional
branch. Inference applies classifier-free guidance (``guidance``) at every denoising step.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim import AdamWConfig, LRSchedulerConfig, OptimizerConfig
from lerobot.optim.schedulers import ConstantWithWarmupSchedulerConfig

from lerobot_prefpi.policy import condition_prompt as _condition_prompt  # noqa: F401  (registers its processor step)
from lerobot_prefpi.policy.guidance import (
    MOVED_GUIDANCE_FIELDS,
    REMOVED_GUIDANCE_FIELDS,
    CFGConfig,
    GuidanceConfig,
    move_guidance_fields,
)
from lerobot_prefpi.policy.guidance_weights import GuidanceWeightsConfig
from lerobot_prefpi.policy.noise_actor import NoiseActorConfig
from lerobot_prefpi.policy.sampler import SamplerConfig
from lerobot_prefpi.policy.vlm_size import VLMSizeConfig

logger = logging.getLogger(__name__)

DEFAULT_CONDITION_TOKEN = "[cfg]"


@dataclass(frozen=True)
class PaperFinetune:
    """The PrefPI paper's fine-tune per iteration: AdamW, constant lr after a warmup, grad clip;
    3000 steps at batch 12 (pi0.5). The policy's training preset and the driver's ``--train.*``
    defaults both come from here."""

    lr: float = 5e-5
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-10
    warmup_steps: int = 20
    grad_clip_norm: float = 1.0
    steps: int = 3000
    batch_size: int = 12


PAPER_FINETUNE = PaperFinetune()


class BackboneConfig(draccus.ChoiceRegistry):
    """Choice registry for the policy wrapped by ``prefpi`` (``--policy.backbone.type=...``).

    A registry of its own, not ``PreTrainedConfig``: typing the field as ``PreTrainedConfig``
    makes draccus recurse forever, since ``prefpi`` is itself one of its choices. The registered
    choices are LeRobot's own config classes, unchanged.
    """

    @classmethod
    def default_choice_name(cls) -> str | None:
        return "diffusion"


def _register_backbones() -> None:
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    BackboneConfig.register_subclass("diffusion", DiffusionConfig)
    # Flow-matching VLAs (the condition is the `[cfg]` prompt prefix).
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    BackboneConfig.register_subclass("pi0", PI0Config)
    BackboneConfig.register_subclass("pi05", PI05Config)
    BackboneConfig.register_subclass("smolvla", SmolVLAConfig)


_register_backbones()


def backbone_type(config: PreTrainedConfig) -> str:
    """The registered backbone name of a LeRobot policy config (``"diffusion"``, ``"pi05"``...)."""
    for name, cls in BackboneConfig.get_known_choices().items():
        if type(config) is cls:
            return name
    raise ValueError(
        f"`policy.backbone` must be one of {sorted(BackboneConfig.get_known_choices())}, "
        f"got a {type(config).__name__}."
    )


def _default_backbone() -> PreTrainedConfig:
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return DiffusionConfig()


@PreTrainedConfig.register_subclass("prefpi")
@dataclass
class PrefPIConfig(PreTrainedConfig):
    """Configuration of a PrefPI policy: a LeRobot backbone policy trained on two branches.

    Attributes:
        backbone: the wrapped LeRobot policy config (``diffusion``; ``pi0``/``pi05``/``smolvla``).
            Every backbone option is reachable as ``--policy.backbone.<option>``. Its
            ``input_features``/``output_features``/``device`` follow this config's.
        init_from: path (or Hub repo id) of a plain LeRobot checkpoint of the backbone's type.
            When set, the backbone's architecture is read from it (options you set explicitly on
            ``--policy.backbone.*`` still apply) and its weights initialise the policy. It is
            consumed when the policy is built: saved configs record it as ``base_policy``.
        base_policy: provenance only: the checkpoint this policy was initialised from.
        condition_token: prefix of the ``task`` string marking a preference-branch sample.
        condition_embed_dim: size of the learned {uncond, cond} embedding appended to the
            diffusion backbone's global conditioning (unused by flow backbones).
        condition_path: diffusion backbone: ``embedding`` (the embedding alone: the same FiLM shift
            for every observation) or ``mlp`` (plus a zero-initialised MLP over [observation
            features, embedding] added to the global conditioning, so the condition's effect can
            depend on the observation). See ``backbones/diffusion.py``.
        condition_mlp_dim: hidden width of that MLP.
        action_bounds: diffusion backbone: ``[[low, high], ...]`` per action dimension, in the
            policy's normalised action units (MIN_MAX: -1 / +1 = the training data's min / max),
            bounding the sampled clean action chunk at every denoising step in place of the
            backbone's scalar ``clip_sample_range``; None = LeRobot's clip unchanged. The
            steering driver widens it from what the successful rollouts reached
            (``--action_margin``). Read when the policy is built.
        guidance: classifier-free guidance at inference: ``--policy.guidance.type=cfg`` (the
            paper's, w = scale, default 5), ``apg`` or ``cfg_zero_star``, each with an interval
            and a schedule of w over the denoising steps (``policy/guidance.py``).
        sampler: diffusion backbone: how its chunks are sampled apart from the guidance (``policy/sampler.py``):
            ``join_hold`` holds each new chunk's first entries to the previous chunk's plan.
        guidance_weights: diffusion backbone: the learned where-to-guide weights' shape (``policy/guidance_weights.py``;
            their values are buffers in the weights file): w(s, d) = 1 + (w - 1) m(s, d) per chunk; None = w
            everywhere. The steering driver fits and sets them (``--weights.learned=true``).
        noise_actor: diffusion backbone: DSRL's noise actor's shape (``policy/noise_actor.py``; its weights are in the
            weights file): each new chunk's sampler starts from the actor's noise for the observation instead of
            N(0, I); None = N(0, I). The steering driver trains and sets it (``--method=dsrl``).
        tokenizer_name: flow backbones: tokenizer (Hub id or local dir) replacing the backbone's
            (pi0/pi0.5: LeRobot's hard-coded ``google/paligemma-3b-pt-224``; SmolVLA:
            ``backbone.vlm_model_name``). Set it to a local copy to run offline.
        vlm_size: pi0/pi0.5 only: build LeRobot's PaliGemma + expert with these sizes instead of
            gemma_2b / gemma_300m / SigLIP-so400m (debug and CPU tests; see ``vlm_size.py``).
    """

    # Backbone
    backbone: BackboneConfig = field(default_factory=_default_backbone)  # type: ignore[assignment]
    init_from: str | None = None
    base_policy: str | None = None

    # Preference condition
    condition_token: str = DEFAULT_CONDITION_TOKEN
    condition_embed_dim: int = 32
    condition_path: str = "embedding"
    condition_mlp_dim: int = 256

    # Inference
    guidance: GuidanceConfig = field(default_factory=CFGConfig)  # type: ignore[assignment]
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    guidance_weights: GuidanceWeightsConfig | None = None
    noise_actor: NoiseActorConfig | None = None
    action_bounds: list[list[float]] | None = None

    # Flow backbones (pi0 / pi05 / smolvla)
    tokenizer_name: str | None = None
    vlm_size: VLMSizeConfig | None = None

    # Training presets (the paper's fine-tuning settings; used by lerobot-train's --use_policy_training_preset)
    optimizer_lr: float = PAPER_FINETUNE.lr
    optimizer_betas: tuple[float, float] = PAPER_FINETUNE.betas
    optimizer_weight_decay: float = PAPER_FINETUNE.weight_decay
    optimizer_grad_clip_norm: float = PAPER_FINETUNE.grad_clip_norm
    scheduler_warmup_steps: int = PAPER_FINETUNE.warmup_steps

    def __post_init__(self) -> None:
        super().__post_init__()
        known = BackboneConfig.get_known_choices()
        if not isinstance(self.backbone, tuple(known.values())):
            raise ValueError(
                f"`policy.backbone.type` must be one of {sorted(known)}, got "
                f"{type(self.backbone).__name__}."
            )
        if not isinstance(self.condition_token, str) or not self.condition_token.strip():
            raise ValueError(
                f"`policy.condition_token` must be a non-empty string such as {DEFAULT_CONDITION_TOKEN!r}, "
                f"got {self.condition_token!r}."
            )
        if self.condition_token != self.condition_token.strip():
            raise ValueError(
                f"`policy.condition_token` must not start or end with whitespace, got {self.condition_token!r}."
            )
        if self.condition_embed_dim <= 0:
            raise ValueError(f"`policy.condition_embed_dim` must be > 0, got {self.condition_embed_dim}.")
        if not isinstance(self.guidance, GuidanceConfig):
            raise ValueError(f"`policy.guidance` must be a GuidanceConfig, got {type(self.guidance).__name__}.")
        paths = ("embedding", "mlp")
        if self.condition_path not in paths:
            raise ValueError(f"`policy.condition_path` must be one of {paths}, got {self.condition_path!r}.")
        if self.condition_mlp_dim <= 0:
            raise ValueError(f"`policy.condition_mlp_dim` must be > 0, got {self.condition_mlp_dim}.")
        if self.action_bounds is not None:
            self.action_bounds = _check_bounds(self.action_bounds)
        if self.init_from:
            self.backbone = _backbone_from_checkpoint(self.init_from, self.backbone)
            # The checkpoint's features, unless LeRobot (dataset/env) or the user set them.
            self.input_features = self.input_features or dict(self.backbone.input_features or {})
            self.output_features = self.output_features or dict(self.backbone.output_features or {})
        if (self.tokenizer_name is not None or self.vlm_size is not None) and not self.is_flow:
            raise ValueError(
                f"`policy.tokenizer_name` / `policy.vlm_size` apply to the flow backbones (pi0, pi05, smolvla); "
                f"the backbone is {self.backbone_type!r}."
            )
        self.check_sampler(self.sampler)
        if self.guidance_weights is not None and self.is_flow:
            raise ValueError(f"`policy.guidance_weights` (learned where-to-guide weights) apply to the diffusion "
                             f"backbone; the backbone is {self.backbone_type!r}: leave it null.")
        if self.noise_actor is not None and self.is_flow:
            raise ValueError(f"`policy.noise_actor` (DSRL's noise actor) applies to the diffusion backbone; the "
                             f"backbone is {self.backbone_type!r}: leave it null.")
        if (self.condition_path != "embedding" or self.action_bounds is not None) and self.is_flow:
            raise ValueError(
                f"`policy.condition_path` / `policy.action_bounds` apply to the diffusion backbone; the backbone "
                f"is {self.backbone_type!r} (flow backbones see the condition through the `[cfg]` prompt)."
            )
        if self.action_bounds is not None and self.output_features and "action" in self.output_features:
            dim = self.output_features["action"].shape[0]
            if len(self.action_bounds) != dim:
                raise ValueError(
                    f"`policy.action_bounds` must have one [low, high] per action dimension ({dim}), "
                    f"got {len(self.action_bounds)}."
                )
        if self.vlm_size is not None and self.backbone_type == "smolvla":
            raise ValueError(
                "`policy.vlm_size` applies to pi0/pi05; for a small SmolVLA point `policy.backbone.vlm_model_name` "
                "at a local SmolVLM config directory (see lerobot_prefpi.policy.backbones.tiny_vla)."
            )
        self.sync_backbone()

    # ---- the backbone follows this config -------------------------------------------------

    def sync_backbone(self) -> None:
        """Copy the fields LeRobot sets on the top-level config onto the backbone."""
        bb = self.backbone
        if self.input_features:
            bb.input_features = dict(self.input_features)
        if self.output_features:
            bb.output_features = dict(self.output_features)
        bb.device = self.device
        bb.use_amp = self.use_amp
        self.n_obs_steps = bb.n_obs_steps

    def check_sampler(self, sampler: Any) -> None:
        """``sampler`` is a ``SamplerConfig`` this backbone can use (the join hold: diffusion only)."""
        if not isinstance(sampler, SamplerConfig):
            raise ValueError(f"`policy.sampler` must be a SamplerConfig, got {type(sampler).__name__}.")
        if sampler.join_hold != 0 and self.is_flow:
            raise ValueError(f"`policy.sampler.join_hold` applies to the diffusion backbone; the backbone is "
                             f"{self.backbone_type!r}: leave it 0.")

    @property
    def backbone_type(self) -> str:
        return backbone_type(self.backbone)

    @property
    def is_flow(self) -> bool:
        return self.backbone_type in ("pi0", "pi05", "smolvla")

    def __getattr__(self, name: str) -> Any:
        # Options LeRobot reads from a policy config that only the backbone defines
        # (normalization_mapping, drop_n_last_frames, chunk_size, ...). Only called when normal
        # lookup fails; never for private/dunder names (copy/pickle/draccus probe those).
        if name.startswith("_") or name == "backbone":
            raise AttributeError(name)
        try:
            backbone = object.__getattribute__(self, "backbone")
        except AttributeError:
            raise AttributeError(name) from None
        try:
            return getattr(backbone, name)
        except AttributeError:
            raise AttributeError(f"{type(self).__name__} (and its backbone) has no attribute {name!r}") from None

    # ---- PreTrainedConfig interface -------------------------------------------------------

    @property
    def observation_delta_indices(self) -> list | None:
        return self.backbone.observation_delta_indices

    @property
    def action_delta_indices(self) -> list | None:
        return self.backbone.action_delta_indices

    @property
    def reward_delta_indices(self) -> list | None:
        return self.backbone.reward_delta_indices

    def get_optimizer_preset(self) -> OptimizerConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        return ConstantWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        self.sync_backbone()
        self.backbone.validate_features()

    def _save_pretrained(self, save_directory: Path) -> None:
        # `init_from` is consumed once the weights are loaded; keep it as provenance only, so
        # reloading a PrefPI checkpoint never reaches for the base checkpoint again.
        saved = dataclasses.replace(self, init_from=None, base_policy=self.base_policy or self.init_from)
        with open(Path(save_directory) / CONFIG_NAME, "w") as f:
            json.dump(draccus.encode(saved, PreTrainedConfig), f, indent=4)


def migrate_saved_config(raw: Any) -> Any:
    """A prefpi config as an older version saved it (a dict), in this version's fields: a guidance field that moved
    (``MOVED_GUIDANCE_FIELDS``: ``join_hold`` is the sampler's now) read in its new section, where that section
    does not set it itself; removed guidance fields (``REMOVED_GUIDANCE_FIELDS``) dropped where they hold their old
    defaults, refused, named, where they do not. Anything else is returned as it came."""
    guidance = raw.get("guidance") if isinstance(raw, dict) else None
    old_fields = set(MOVED_GUIDANCE_FIELDS) | set(REMOVED_GUIDANCE_FIELDS)
    if not isinstance(guidance, dict) or not set(guidance) & old_fields:
        return raw
    used = {k: v for k, v in guidance.items() if k in REMOVED_GUIDANCE_FIELDS and v != REMOVED_GUIDANCE_FIELDS[k]}
    if used:
        raise ValueError("the policy config sets policy.guidance options this version removed: "
                         + ", ".join(f"{k}={json.dumps(v)}" for k, v in used.items())
                         + "; set them back to their defaults there ("
                         + ", ".join(f"{k}={json.dumps(REMOVED_GUIDANCE_FIELDS[k])}" for k in used)
                         + ") to load it without them.")
    out = dict(move_guidance_fields(raw))  # a new dict, whether or not a field moved
    out["guidance"] = {k: v for k, v in out["guidance"].items() if k not in REMOVED_GUIDANCE_FIELDS}
    return out


def read_config(path: str | Path, cli_overrides: list[str] | None = None) -> PreTrainedConfig:
    """``PreTrainedConfig.from_pretrained(path, cli_overrides=...)``, where a local prefpi ``config.json`` an older
    version saved reads through :func:`migrate_saved_config` (guidance fields that moved, in their new section;
    removed ones at their old defaults dropped, otherwise refused, named). LeRobot's own loader reads the file as
    it is (draccus refuses a custom decoder on a policy config class: it would break the CLI's
    ``--policy.*`` flags), so the project's loaders (the driver, the sweep, ``PrefPIPolicy.from_pretrained``)
    read through this one."""
    file = Path(path) / CONFIG_NAME
    saved = json.loads(file.read_text()) if file.is_file() else None
    if not (isinstance(saved, dict) and saved.get("type") == "prefpi"):
        return PreTrainedConfig.from_pretrained(path, cli_overrides=list(cli_overrides or []))
    try:
        migrated = migrate_saved_config(saved)
    except ValueError as e:
        raise ValueError(f"{file}: {e}") from None
    if migrated is saved:
        return PreTrainedConfig.from_pretrained(path, cli_overrides=list(cli_overrides or []))
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / CONFIG_NAME).write_text(json.dumps(migrated))
        return PreTrainedConfig.from_pretrained(tmp, cli_overrides=list(cli_overrides or []))


def _check_bounds(bounds: Any) -> list[list[float]]:
    """``[[low, high], ...]`` with finite low < high, as floats; a clear error otherwise."""
    try:
        out = [[float(lo), float(hi)] for lo, hi in bounds]
    except (TypeError, ValueError):
        raise ValueError(
            f"`policy.action_bounds` must be a list of [low, high] pairs, one per action dimension, got {bounds!r}."
        ) from None
    bad = [i for i, (lo, hi) in enumerate(out) if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi)]
    if not out or bad:
        raise ValueError(
            f"`policy.action_bounds` must be non-empty finite [low, high] pairs with low < high; "
            f"dimensions {bad} are not: {[out[i] for i in bad]}."
        )
    return out


def _backbone_from_checkpoint(path: str, requested: PreTrainedConfig) -> PreTrainedConfig:
    """The backbone config of a plain LeRobot checkpoint, with the user's explicit overrides.

    Fields of ``requested`` that differ from that class's defaults were set on the command
    line (``--policy.backbone.num_inference_steps=10``) and are applied on top.
    """
    loaded = PreTrainedConfig.from_pretrained(path)
    if isinstance(loaded, PrefPIConfig):
        raise ValueError(
            f"`policy.init_from` must point to a plain backbone checkpoint "
            f"({sorted(BackboneConfig.get_known_choices())}), got a prefpi checkpoint at {path}; "
            "load it with `--policy.path` / PrefPIPolicy.from_pretrained instead."
        )
    loaded_type = backbone_type(loaded)  # raises a clear error for unsupported types
    if type(requested) is not type(loaded):
        default_cls = type(_default_backbone())
        if type(requested) is default_cls and _explicit_fields(requested) == {}:
            return loaded
        raise ValueError(
            f"`policy.backbone.type` is {backbone_type(requested)!r} but `policy.init_from` ({path}) "
            f"holds a {loaded_type!r} checkpoint; drop --policy.backbone.type or make them match."
        )
    overrides = _explicit_fields(requested)
    return dataclasses.replace(loaded, **overrides) if overrides else loaded


_DEVICE_FIELDS = {"device", "use_amp", "input_features", "output_features", "pretrained_path"}


def _explicit_fields(config: PreTrainedConfig) -> dict[str, Any]:
    defaults = type(config)()
    return {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if f.init and f.name not in _DEVICE_FIELDS and getattr(config, f.name) != getattr(defaults, f.name)
    }
