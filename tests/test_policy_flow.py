"""The prefpi policy over LeRobot's pi0 / pi0.5 / SmolVLA: prompts, guidance, save/load, init, LoRA.

Tiny random-weight versions of LeRobot's own architectures (``tiny_vla``), a local tokenizer,
CPU, offline. References are LeRobot's own policies/code paths with the same weights and noise.
"""

from __future__ import annotations

import json
import sys
import textwrap
from unittest import mock

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.common import flow_matching
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

import lerobot_prefpi  # noqa: F401  (registers the configs and the processor step)
from helpers import TASK, features_of, run_cli, tiny_dataset
from lerobot_prefpi.policy.condition_prompt import branch_keys
from lerobot_prefpi.policy.guidance import CFGConfig, make_guider
from lerobot_prefpi.policy.vlm_size import VLMSizeConfig

KINDS = ["pi05", "pi0", "smolvla"]
TOKENS_U, MASK_U = branch_keys("uncond")
TOKENS_C, MASK_C = branch_keys("cond")


# ---- fixtures -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    from lerobot_prefpi.policy.backbones.tiny_vla import build_tiny_tokenizer, write_tiny_smolvlm

    root = tmp_path_factory.mktemp("flow")
    ds = tiny_dataset(root / "ds", image_shape=(32, 32, 3), cond_episodes=(1, 3))
    return {"root": root, "ds": ds, "tok": build_tiny_tokenizer(root / "tok"),
            "smolvlm": write_tiny_smolvlm(root / "smolvlm")}


def make_config(assets, kind, scale=5.0, **kw):
    from lerobot_prefpi.policy.backbones.tiny_vla import tiny_prefpi_config

    inp, out = features_of(assets["ds"])
    return tiny_prefpi_config(kind, tokenizer_dir=assets["tok"], smolvlm_dir=assets["smolvlm"], input_features=inp,
                              output_features=out, guidance=CFGConfig(scale=scale), **kw)


def make_policy(assets, kind, scale=5.0, **kw):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    return PrefPIPolicy(make_config(assets, kind, scale, **kw)).eval()


def plain_twin(policy):
    """LeRobot's own policy class (no PrefPI code) with the same weights."""
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from lerobot_prefpi.policy.backbones import flow

    cfg = policy.config
    kind = cfg.backbone_type
    if kind == "smolvla":
        plain = SmolVLAPolicy(cfg.backbone)
    else:
        module = flow.modeling_pi0 if kind == "pi0" else flow.modeling_pi05
        with flow.sized_paligemma(module, cfg.backbone, cfg.vlm_size):
            plain = (PI0Policy if kind == "pi0" else PI05Policy)(cfg.backbone)
    plain.load_state_dict(policy.backbone.state_dict(), strict=True)
    return plain.eval()


def observations(assets, policy, n=3):
    """A preprocessed inference batch (no action) of n frames, both episodes' tasks."""
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=assets["ds"].meta.stats)
    ds = assets["ds"]
    frames = [ds[i] for i in (0, 13, 26)][:n]  # episodes 0 (plain task), 1 ("[cfg] ..."), 2
    batch = {k: torch.stack([f[k] for f in frames]) for k in ("observation.state", "observation.environment_state",
                                                            "observation.images.cam")}
    batch["task"] = [f["task"] for f in frames]
    return pre(batch)


def with_prompt(batch, branch):
    tokens_key, mask_key = branch_keys(branch)
    return {**batch, OBS_LANGUAGE_TOKENS: batch[tokens_key], OBS_LANGUAGE_ATTENTION_MASK: batch[mask_key]}


def noise_for(policy, b=3, seed=7):
    """(b, chunk_size, max_action_dim) noise for a PrefPIPolicy or a plain LeRobot policy."""
    bb = getattr(policy.config, "backbone", policy.config)
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, bb.chunk_size, bb.max_action_dim, generator=g)


def predict_plain(plain, batch, noise):
    if type(plain).__name__ == "SmolVLAPolicy":
        plain.reset()
        return plain.predict_action_chunk(batch, noise=noise)
    return plain.predict_action_chunk(batch, noise=noise)


def captured_velocity(plain, batch):
    """The velocity function LeRobot's own sampler hands to euler_integrate, for one prompt."""
    module = sys.modules[type(plain.model).__module__]
    captured = {}

    def capture(denoise_fn, noise, num_steps, **_):
        captured["fn"] = denoise_fn
        return noise

    with mock.patch.object(module, "euler_integrate", capture):
        predict_plain(plain, batch, noise_for(plain))
    return captured["fn"]


def num_steps(config):
    return config.num_steps if config.type == "smolvla" else config.num_inference_steps


# ---- configuration and prompts --------------------------------------------------------------


def test_cli_parse_flow_backbone_and_tiny_size():
    from dataclasses import dataclass

    import draccus

    @dataclass
    class Wrapper:
        policy: PreTrainedConfig | None = None

    cfg = draccus.parse(Wrapper, args=["--policy.type=prefpi", "--policy.backbone.type=pi05",
                                       "--policy.backbone.chunk_size=4", "--policy.backbone.n_action_steps=4",
                                       "--policy.vlm_size={}", "--policy.vlm_size.width=64",
                                       "--policy.tokenizer_name=/tmp/tok"]).policy
    assert cfg.backbone_type == "pi05" and cfg.is_flow and cfg.backbone.chunk_size == 4
    assert cfg.vlm_size == VLMSizeConfig(width=64) and cfg.tokenizer_name == "/tmp/tok"
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig

    with pytest.raises(ValueError, match="vlm_size"):  # diffusion is the default backbone
        PrefPIConfig(vlm_size=VLMSizeConfig())
    with pytest.raises(ValueError, match="positive integer"):
        VLMSizeConfig(depth=0)
    from lerobot_prefpi.policy.sampler import SamplerConfig

    with pytest.raises(ValueError, match=r"policy\.sampler\.join_hold.*diffusion backbone.*'pi05'"):
        PrefPIConfig(backbone=cfg.backbone, sampler=SamplerConfig(join_hold=2))


@pytest.mark.parametrize("kind", KINDS)
def test_preprocessor_tokenizes_both_prompts_with_the_backbone_steps(assets, kind):
    policy = make_policy(assets, kind)
    batch = observations(assets, policy)
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=assets["ds"].meta.stats)
    prompt = next(s for s in pre.steps if type(s).__name__ == "PrefPIConditionPromptStep")
    tok = next(s for s in prompt.prompt_steps if type(s).__name__ == "TokenizerProcessorStep").input_tokenizer
    decode = lambda ids, mask: tok.decode(ids[mask])  # noqa: E731
    for i in range(3):
        cond = decode(batch[TOKENS_C][i], batch[MASK_C][i])
        uncond = decode(batch[TOKENS_U][i], batch[MASK_U][i])
        given = decode(batch[OBS_LANGUAGE_TOKENS][i], batch[OBS_LANGUAGE_ATTENTION_MASK][i])
        if kind == "pi05":  # the token sits at the start of the task text, inside LeRobot's prompt
            assert cond.startswith(f"Task: [cfg] {TASK}, State: ") and cond.endswith(";\nAction: ")
            assert uncond.startswith(f"Task: {TASK}, State: ") and cond.replace("[cfg] ", "") == uncond
        else:
            assert cond == f"[cfg] {TASK}\n" and uncond == f"{TASK}\n"
        # the standard tokens are the task as given (what training sees): frame 1 is a "[cfg]" episode
        assert given == (cond if i == 1 else uncond)


def test_preprocessor_round_trips_through_json(assets, tmp_path):
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    policy = make_policy(assets, "pi05")
    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=assets["ds"].meta.stats)
    pre.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    step = next(s for s in saved["steps"] if s.get("registry_name") == "prefpi_condition_prompt")
    assert [s["registry_name"] for s in step["config"]["prompt_steps"]] == [
        "pi05_prepare_state_tokenizer_processor_step", "tokenizer_processor"]
    top = [s.get("registry_name") for s in saved["steps"]]
    assert "tokenizer_processor" not in top  # the prompt steps are stored once, inside PrefPI's step
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    ds = assets["ds"]
    raw = {k: ds[0][k][None] for k in ("observation.state", "observation.environment_state", "observation.images.cam")}
    a, b = pre({**raw, "task": [TASK]}), loaded({**raw, "task": [TASK]})
    for key in (TOKENS_U, MASK_U, TOKENS_C, MASK_C, OBS_LANGUAGE_TOKENS):
        assert torch.equal(a[key], b[key]), key
    # A training batch (it has actions) is tokenized once: its own prompt, no branch prompts.
    tokenizer = next(s for s in step_obj(loaded).prompt_steps if type(s).__name__ == "TokenizerProcessorStep")
    calls = []
    real = tokenizer.__class__.__call__
    tokenizer.__class__.__call__ = lambda self, t: calls.append(1) or real(self, t)
    try:
        train = loaded({**raw, "action": ds[0]["action"][None], "task": [TASK]})
    finally:
        tokenizer.__class__.__call__ = real
    assert len(calls) == 1 and TOKENS_C not in train and OBS_LANGUAGE_TOKENS in train


def step_obj(pipeline):
    return next(s for s in pipeline.steps if type(s).__name__ == "PrefPIConditionPromptStep")


# ---- guided sampling ------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_w0_and_w1_are_lerobots_single_branch_sampling(assets, kind):
    policy = make_policy(assets, kind)
    plain = plain_twin(policy)
    batch, noise = observations(assets, policy), noise_for(policy)
    for scale, branch in ((0.0, "uncond"), (1.0, "cond")):
        policy.config.guidance.scale = scale
        policy.reset()
        guided = policy.predict_action_chunk(batch, noise=noise)
        assert torch.equal(guided, predict_plain(plain, with_prompt(batch, branch), noise)), (scale, branch)
    policy.config.guidance.enabled = False  # disabled guidance = the conditional branch
    policy.config.guidance.scale = 5.0
    assert torch.equal(policy.predict_action_chunk(batch, noise=noise),
                       predict_plain(plain, with_prompt(batch, "cond"), noise))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("window", [(0.0, 1.0), (0.34, 1.0)], ids=["all-steps", "window"])
def test_batched_guidance_equals_two_lerobot_passes(assets, kind, window):
    """One 2B prefix + 2B expert call per step == two separate LeRobot passes combined per step."""
    policy = make_policy(assets, kind, scale=4.0)
    policy.config.guidance.start, policy.config.guidance.stop = window
    plain = plain_twin(policy)
    batch, noise = observations(assets, policy), noise_for(policy)
    guided = policy.predict_action_chunk(batch, noise=noise)

    v_uncond = captured_velocity(plain, with_prompt(batch, "uncond"))
    v_cond = captured_velocity(plain, with_prompt(batch, "cond"))
    cfg = make_guider(policy.config.guidance)
    n = num_steps(policy.config.backbone)
    step = lambda t: round((1 - float(t[0])) * n)  # noqa: E731
    reference = flow_matching.euler_integrate(
        lambda x, t: cfg.combine(v_uncond(x, t), v_cond(x, t), step(t), n), noise, n)
    reference = reference[:, :, : guided.shape[-1]]
    torch.testing.assert_close(guided, reference, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(guided, predict_plain(plain, with_prompt(batch, "cond"), noise), atol=1e-3)


@pytest.mark.parametrize("kind", ["pi05", "smolvla"])
def test_set_guidance_hands_the_sampler_the_guider_of_the_new_type(assets, kind):
    from lerobot_prefpi.policy.guidance import CFGZeroStarConfig, CFGZeroStarGuider
    from lerobot_prefpi.steering.checkpoints import set_guidance

    policy = make_policy(assets, kind, scale=4.0)
    plain = plain_twin(policy)
    batch, noise = observations(assets, policy), noise_for(policy)
    cfg_chunk = policy.predict_action_chunk(batch, noise=noise)
    set_guidance(policy, CFGZeroStarConfig(scale=4.0, zero_init_steps=1))
    assert type(policy.guidance) is CFGZeroStarGuider
    assert policy.backbone.guidance is policy.guidance and policy.backbone.model.guidance is policy.guidance
    policy.reset()
    chunk = policy.predict_action_chunk(batch, noise=noise)
    v_uncond = captured_velocity(plain, with_prompt(batch, "uncond"))
    v_cond = captured_velocity(plain, with_prompt(batch, "cond"))
    g, n = make_guider(policy.config.guidance), num_steps(policy.config.backbone)
    step = lambda t: round((1 - float(t[0])) * n)  # noqa: E731
    reference = flow_matching.euler_integrate(lambda x, t: g.combine(v_uncond(x, t), v_cond(x, t), step(t), n),
                                              noise, n)
    torch.testing.assert_close(chunk, reference[:, :, : chunk.shape[-1]], rtol=1e-4, atol=1e-5)
    assert not torch.allclose(chunk, cfg_chunk, atol=1e-3)


@pytest.mark.parametrize("kind", ["pi05", "smolvla"])
def test_guided_chunk_runs_one_prefix_pass_and_one_expert_call_per_step(assets, kind):
    policy = make_policy(assets, kind)
    batch, noise = observations(assets, policy), noise_for(policy)
    model = policy.backbone.model
    joint = model.vlm_with_expert if kind == "smolvla" else model.paligemma_with_expert
    embed_image = joint.embed_image
    calls, images = [], []
    real_forward = joint.forward

    def spy(*args, **kw):
        embs = kw["inputs_embeds"]
        calls.append(("prefix" if embs[1] is None else "expert", next(e for e in embs if e is not None).shape[0]))
        return real_forward(*args, **kw)

    def spy_image(img):
        images.append(img.shape[0])
        return embed_image(img)

    with mock.patch.object(joint, "forward", spy), mock.patch.object(joint, "embed_image", spy_image):
        policy.predict_action_chunk(batch, noise=noise)
    n = num_steps(policy.config.backbone)
    assert calls == [("prefix", 6)] + [("expert", 6)] * n
    assert images == [3]  # one camera, encoded once for both prompts


def test_guided_prefix_equals_lerobots_prefix_of_the_doubled_batch(assets):
    """Sharing the image encoding between the prompts changes nothing (LeRobot's prefix layout)."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    policy = make_policy(assets, "pi05")
    batch = observations(assets, policy)
    model = policy.backbone.model
    images, masks = policy.backbone._preprocess_images(batch)
    tokens = torch.cat([batch[TOKENS_U], batch[TOKENS_C]])
    lang = torch.cat([batch[MASK_U], batch[MASK_C]])
    with torch.no_grad():
        shared = model.embed_prefix(images, masks, tokens, lang)
        doubled = PI05Pytorch.embed_prefix(model, [torch.cat([i, i]) for i in images],
                                           [torch.cat([m, m]) for m in masks], tokens, lang)
    for a, b in zip(shared, doubled, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_guidance_needs_both_prompts(assets):
    policy = make_policy(assets, "pi05")
    batch = {k: v for k, v in observations(assets, policy).items() if not k.endswith("_cond")}
    with pytest.raises(ValueError, match="tokens_cond"):
        policy.predict_action_chunk(batch)


# ---- training, save/load, init from a plain checkpoint --------------------------------------


@pytest.mark.parametrize("kind", ["pi05", "smolvla"])
def test_training_step_is_lerobots_forward_on_the_task_prompt(assets, kind):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    policy = make_policy(assets, kind).train()
    plain = plain_twin(policy).train()
    chunk = policy.config.backbone.chunk_size
    ds = LeRobotDataset("local/tiny", root=assets["root"] / "ds",
                        delta_timestamps={"action": [i / 10 for i in range(chunk)]})
    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True,
                                                      generator=torch.Generator().manual_seed(0)))))
    torch.manual_seed(3)
    loss, info = policy.forward(batch)
    torch.manual_seed(3)
    plain_loss, _ = plain.forward(batch)
    assert torch.equal(loss, plain_loss)  # the condition is in the prompt: LeRobot's loss, unchanged
    given = batch["prefpi.task"]  # the task as given (pi0.5's prompt steps rewrite `task`)
    assert sum(t.startswith("[cfg]") for t in given) not in (0, 4), given  # a mixed batch (seeded)
    assert info["cond_fraction"] == sum(t.startswith("[cfg]") for t in given) / 4
    loss.backward()
    with_grad = {n for n, p in policy.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    parts = (["vision_tower", "language_model.layers.0.self_attn.q_proj", "gemma_expert.model.layers.0.mlp",
              "action_out_proj"] if kind == "pi05" else ["action_out_proj", "lm_expert.layers.0.mlp", "state_proj"])
    for part in parts:  # the gradient reaches the image encoder (pi0.5), the VLM, the expert, the head
        assert any(part in n for n in with_grad), part


def test_save_load_round_trip_is_exact(assets, tmp_path):
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    policy = make_policy(assets, "pi05", scale=3.0)
    policy.save_pretrained(tmp_path)
    loaded = PrefPIPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.vlm_size == policy.config.vlm_size and loaded.config.guidance.scale == 3.0
    a, b = policy.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    batch, noise = observations(assets, policy), noise_for(policy)
    assert torch.equal(policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise))


def test_init_from_plain_lerobot_pi05_checkpoint(assets, tmp_path):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_prefpi.policy.backbones import flow
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy

    cfg = make_config(assets, "pi05")
    with flow.sized_paligemma(flow.modeling_pi05, cfg.backbone, cfg.vlm_size):
        PI05Policy(cfg.backbone).save_pretrained(tmp_path / "base")  # a plain LeRobot checkpoint dir
        reference = PI05Policy.from_pretrained(tmp_path / "base").eval()  # how LeRobot loads it
    policy = PrefPIPolicy.from_backbone_pretrained(tmp_path / "base", tokenizer_name=str(assets["tok"]),
                                                   vlm_size=VLMSizeConfig(), guidance=CFGConfig(scale=0.0)).eval()
    assert policy.config.base_policy == str(tmp_path / "base") and policy.config.backbone_type == "pi05"
    ours, theirs = policy.backbone.state_dict(), reference.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    batch, noise = observations(assets, policy), noise_for(policy)
    assert torch.equal(policy.predict_action_chunk(batch, noise=noise),
                       reference.predict_action_chunk(with_prompt(batch, "uncond"), noise=noise))


# ---- LoRA preset ----------------------------------------------------------------------------


def test_paper_lora_preset_on_tiny_pi05(assets):
    from lerobot_prefpi.policy.lora import apply_paper_lora, count_parameters

    policy = make_policy(assets, "pi05")
    peft_policy = apply_paper_lora(policy)
    trained = {n for n, p in peft_policy.named_parameters() if p.requires_grad}
    ranks = {}
    params = dict(peft_policy.named_parameters())
    for name in trained:
        if "lora_A" in name:
            ranks.setdefault("expert" if ".gemma_expert." in name else "vlm", set()).add(params[name].shape[0])
        elif "lora_B" not in name:
            assert ".modules_to_save." in name and any(m in name for m in (
                "vision_tower", "multi_modal_projector", "action_in_proj", "action_out_proj", "time_mlp_")), name
    assert ranks == {"vlm": {16}, "expert": {32}}
    lora_modules = {n.split(".lora_A")[0].rsplit(".", 1)[-1] for n in trained if "lora_A" in n}
    assert lora_modules == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    assert policy.config.backbone.dtype == "bfloat16"
    count = count_parameters(peft_policy)
    assert 0 < count.trainable < count.total
    batch = observations(assets, policy)
    chunk = policy.config.backbone.chunk_size
    peft_policy.train()
    loss, _ = peft_policy(dict(batch, action=torch.randn(3, chunk, 2),
                               action_is_pad=torch.zeros(3, chunk, dtype=torch.bool)))
    loss.backward()
    for part in ("language_model.layers.0.self_attn.q_proj.lora_B", "gemma_expert.model.layers.1.mlp.down_proj.lora_B",
                 "vision_tower", "action_out_proj"):
        assert any(part in n and p.grad is not None and p.grad.abs().sum() > 0 for n, p in params.items()), part


def test_lerobots_peft_flag_gets_the_paper_preset(assets):
    """`lerobot-train --peft.method_type=LORA` calls wrap_with_peft with PeftConfig's defaults."""
    import dataclasses

    from lerobot.configs.default import PeftConfig

    from lerobot_prefpi.policy.lora import apply_paper_lora

    policy = make_policy(assets, "pi05")
    policy.config.pretrained_path = "base"  # LeRobot refuses PEFT from scratch
    via_lerobot = policy.wrap_with_peft(peft_cli_overrides=dataclasses.asdict(PeftConfig()))
    ours = apply_paper_lora(make_policy(assets, "pi05"), bf16=False)
    trainable = lambda m: {n: p.shape for n, p in m.named_parameters() if p.requires_grad}  # noqa: E731
    assert trainable(via_lerobot) == trainable(ours)


@pytest.mark.slow
def test_paper_lora_preset_full_size_pi05_counts():
    from lerobot_prefpi.policy.lora import full_size_report

    preset, plain = full_size_report("pi05")
    assert plain.total > 4_000_000_000
    assert 0.09 < preset.fraction < 0.12  # SigLIP (~0.41B) dominates the trainable set


# ---- LeRobot's CLI, end to end --------------------------------------------------------------


@pytest.fixture(scope="module")
def trained_pi05(assets):
    from lerobot_prefpi.policy.backbones.tiny_vla import tiny_cli_args

    root = assets["root"]
    run_cli(["lerobot-train", "--policy.type=prefpi", *tiny_cli_args("pi05", tokenizer_dir=assets["tok"]),
             "--dataset.repo_id=local/tiny", f"--dataset.root={root / 'ds'}", "--steps=2", "--batch_size=2",
             "--num_workers=0", "--save_freq=2", "--log_freq=1", "--policy.push_to_hub=false",
             "--policy.device=cpu", "--policy.guidance.scale=3", f"--output_dir={root / 'out'}"], cwd=root)
    return root / "out" / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_pi05_backbone_and_reload_in_a_fresh_process(assets, trained_pi05):
    cfg = json.loads((trained_pi05 / "config.json").read_text())
    assert cfg["type"] == "prefpi" and cfg["backbone"]["type"] == "pi05" and cfg["vlm_size"]["width"] == 32
    code = textwrap.dedent(f"""
        import torch
        from lerobot.utils.import_utils import register_third_party_plugins
        register_third_party_plugins()
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
        from lerobot.policies.factory import make_policy, make_pre_post_processors
        ckpt = {str(trained_pi05)!r}
        cfg = PreTrainedConfig.from_pretrained(ckpt)
        cfg.pretrained_path = ckpt
        policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/tiny", root={str(assets['root'] / 'ds')!r}))
        pre, post = make_pre_post_processors(cfg, pretrained_path=ckpt)
        obs = {{"observation.state": torch.randn(4), "observation.environment_state": torch.randn(3),
               "observation.images.cam": torch.rand(3, 32, 32), "task": "push the block"}}
        batch = pre(obs)
        assert batch["observation.language.tokens_cond"].shape == (1, 48)
        action = post(policy.select_action(batch))
        assert type(policy).__name__ == "PrefPIPolicy" and tuple(action.shape) == (1, 2), action.shape
        print("OK", policy.config.guidance.scale, type(policy.backbone).__name__)
    """)
    out = run_cli([sys.executable, "-c", code])
    assert "OK 3.0 GuidedPI05Policy" in out.stdout
