"""Tiny, offline versions of LeRobot's pi0 / pi0.5 / SmolVLA: local tokenizer and configs.

The Hub's PaliGemma / SmolVLM tokenizers and weights are not needed: a small byte-level BPE
tokenizer is trained locally with the ``tokenizers`` library and saved as a ``transformers``
tokenizer directory, and the models are LeRobot's own classes with small sizes —
``PrefPIConfig.vlm_size`` for pi0/pi0.5, a local SmolVLM config directory
(``backbone.vlm_model_name``) for SmolVLA. Nothing here is a model class.

    from lerobot_prefpi.policy.backbones.tiny_vla import build_tiny_tokenizer, tiny_prefpi_config
    tok = build_tiny_tokenizer("/tmp/tiny_tok")
    cfg = tiny_prefpi_config("pi05", tokenizer_dir=tok, input_features=..., output_features=...)

The byte-level tokenizer encodes any text (no unknown tokens); the condition token ``[cfg]``
is plain text to it, as it is to PaliGemma's tokenizer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

# Words the tiny tokenizer learns merges for (prompts then take ~2-3x fewer tokens than bytes).
_CORPUS = [
    "Task: push the block, State: 0 12 127 128 255;\nAction: ",
    "[cfg] pick up the cube and place it on the plate\n",
    "[cfg] lift the cube high, move it to the left, throw it far\n",
    " ".join(str(i) for i in range(256)),
]
PAD, EOS, BOS, UNK = "<pad>", "<eos>", "<bos>", "<unk>"
# SmolVLA reads these ids from its processor's tokenizer (fake_image_token_id, global_image_token_id).
SMOLVLM_SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
}

TINY_IMAGE_SIZE = 32
TINY_CHUNK = 4
TINY_STEPS = 3
TINY_TOKENS = 48


def build_tiny_tokenizer(directory: str | Path, vocab_size: int = 384) -> Path:
    """Train a byte-level BPE tokenizer on a fixed corpus and save it (``AutoTokenizer``-loadable).

    Deterministic; pad id 0 like PaliGemma's. Returns ``directory``.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=[PAD, EOS, BOS, UNK],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_CORPUS * 4, trainer)
    hf = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token=PAD, eos_token=EOS, bos_token=BOS, unk_token=UNK,
        extra_special_tokens=dict(SMOLVLM_SPECIAL_TOKENS),
    )
    directory = Path(directory)
    hf.save_pretrained(directory)
    return directory


def write_tiny_smolvlm(directory: str | Path, *, image_size: int = TINY_IMAGE_SIZE) -> Path:
    """A local SmolVLM "model id": tiny ``config.json`` + processor (tokenizer, image processor).

    Point ``SmolVLAConfig.vlm_model_name`` at it (with ``load_vlm_weights=False``, LeRobot's
    default): LeRobot builds ``SmolVLMForConditionalGeneration`` from this config and tokenizes
    with this tokenizer. Needs ``num2words`` (LeRobot's ``smolvla`` extra). Returns ``directory``.
    """
    from transformers import AutoTokenizer, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor

    directory = Path(directory)
    tokenizer = AutoTokenizer.from_pretrained(build_tiny_tokenizer(directory))
    image_processor = SmolVLMImageProcessor(
        size={"longest_edge": image_size}, max_image_size={"longest_edge": image_size}, do_image_splitting=False
    )
    try:
        from transformers import SmolVLMVideoProcessor

        video_processor = SmolVLMVideoProcessor()
    except ImportError:  # pragma: no cover - torchvision-less transformers
        video_processor = None
    patch, scale = 8, 2
    SmolVLMProcessor(
        image_processor=image_processor, tokenizer=tokenizer, video_processor=video_processor,
        image_seq_len=(image_size // patch) ** 2 // scale**2,
    ).save_pretrained(directory)
    SmolVLMConfig(
        text_config={
            "model_type": "llama", "vocab_size": len(tokenizer), "hidden_size": 32, "intermediate_size": 64,
            "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 8,
        },
        vision_config={
            "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
            "image_size": image_size, "patch_size": patch,
        },
        scale_factor=scale,
        image_token_id=tokenizer.convert_tokens_to_ids(SMOLVLM_SPECIAL_TOKENS["image_token"]),
    ).save_pretrained(directory)
    return directory


def tiny_backbone_config(kind: str, *, smolvlm_dir: str | Path | None = None, **overrides: Any):
    """LeRobot's own pi0 / pi05 / smolvla config with a small chunk, image size and step count."""
    common = {"chunk_size": TINY_CHUNK, "n_action_steps": TINY_CHUNK, "tokenizer_max_length": TINY_TOKENS,
              "device": "cpu"}
    if kind in ("pi0", "pi05"):
        from lerobot.policies.pi0.configuration_pi0 import PI0Config
        from lerobot.policies.pi05.configuration_pi05 import PI05Config

        cls = PI0Config if kind == "pi0" else PI05Config
        kw = {**common, "image_resolution": (TINY_IMAGE_SIZE, TINY_IMAGE_SIZE), "num_inference_steps": TINY_STEPS,
              "max_state_dim": 8, "max_action_dim": 8}
    elif kind == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        if smolvlm_dir is None:
            raise ValueError("tiny smolvla needs `smolvlm_dir` (write one with write_tiny_smolvlm).")
        cls = SmolVLAConfig
        kw = {**common, "vlm_model_name": str(smolvlm_dir),
              "resize_imgs_with_padding": (TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
              "num_steps": TINY_STEPS, "max_state_dim": 8, "max_action_dim": 8}
    else:
        raise ValueError(f"kind must be one of 'pi0', 'pi05', 'smolvla', got {kind!r}.")
    kw.update(overrides)
    return cls(**kw)


def tiny_prefpi_config(kind: str, *, tokenizer_dir: str | Path | None = None, smolvlm_dir: str | Path | None = None,
                       backbone_overrides: dict | None = None, **config_kwargs: Any):
    """A ``PrefPIConfig`` over a tiny LeRobot flow backbone (CPU, offline).

    pi0/pi05 need ``tokenizer_dir`` (:func:`build_tiny_tokenizer`); smolvla needs ``smolvlm_dir``
    (:func:`write_tiny_smolvlm`, which holds its tokenizer too).
    """
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.policy.vlm_size import VLMSizeConfig

    backbone = tiny_backbone_config(kind, smolvlm_dir=smolvlm_dir, **(backbone_overrides or {}))
    if kind in ("pi0", "pi05"):
        if tokenizer_dir is None:
            raise ValueError(f"tiny {kind} needs `tokenizer_dir` (build one with build_tiny_tokenizer).")
        config_kwargs.setdefault("tokenizer_name", str(tokenizer_dir))
        config_kwargs.setdefault("vlm_size", VLMSizeConfig())
    config_kwargs.setdefault("device", "cpu")
    return PrefPIConfig(backbone=backbone, **config_kwargs)


def tiny_cli_args(kind: str, *, tokenizer_dir: str | Path | None = None,
                  smolvlm_dir: str | Path | None = None) -> list[str]:
    """The ``lerobot-train`` flags selecting the same tiny backbone as :func:`tiny_prefpi_config`."""
    args = [f"--policy.backbone.type={kind}", f"--policy.backbone.chunk_size={TINY_CHUNK}",
            f"--policy.backbone.n_action_steps={TINY_CHUNK}", f"--policy.backbone.tokenizer_max_length={TINY_TOKENS}",
            "--policy.backbone.max_state_dim=8", "--policy.backbone.max_action_dim=8"]
    if kind in ("pi0", "pi05"):
        args += [f"--policy.backbone.image_resolution=[{TINY_IMAGE_SIZE},{TINY_IMAGE_SIZE}]",
                 f"--policy.backbone.num_inference_steps={TINY_STEPS}",
                 f"--policy.tokenizer_name={tokenizer_dir}", "--policy.vlm_size={}"]
    else:
        args += [f"--policy.backbone.vlm_model_name={smolvlm_dir}",
                 f"--policy.backbone.resize_imgs_with_padding=[{TINY_IMAGE_SIZE},{TINY_IMAGE_SIZE}]",
                 f"--policy.backbone.num_steps={TINY_STEPS}"]
    return args
