"""`prefpi` through LeRobot's own tools, in fresh processes (discovery without flags)."""

from __future__ import annotations

import json
import sys
import textwrap

import pytest

from helpers import TINY_DIFFUSION_ARGS, features_of, run_cli, tiny_dataset, tiny_diffusion_backbone


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    tiny_dataset(root / "ds", n_episodes=4, episode_len=12, cond_episodes=(0, 2))
    run_cli(["lerobot-train", "--policy.type=prefpi", "--policy.backbone.type=diffusion", *TINY_DIFFUSION_ARGS,
             "--dataset.repo_id=local/tiny", f"--dataset.root={root / 'ds'}", "--steps=3", "--batch_size=4",
             "--num_workers=0", "--save_freq=3", "--log_freq=1", "--policy.push_to_hub=false",
             "--policy.device=cpu", "--policy.guidance.scale=4", f"--output_dir={root / 'out'}"], cwd=root)
    return root


def test_lerobot_train_writes_a_prefpi_checkpoint(trained):
    ckpt = trained / "out" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "prefpi" and cfg["backbone"]["type"] == "diffusion"
    assert cfg["backbone"]["horizon"] == 8 and cfg["guidance"]["scale"] == 4.0
    for name in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (ckpt / name).is_file(), name


def test_fresh_process_loads_checkpoint(trained):
    ckpt = trained / "out" / "checkpoints" / "last" / "pretrained_model"
    code = textwrap.dedent(f"""
        import torch
        from lerobot.utils.import_utils import register_third_party_plugins
        register_third_party_plugins()   # what LeRobot's CLIs do; no import of ours here
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
        from lerobot.policies.factory import make_policy, make_pre_post_processors
        ckpt = {str(ckpt)!r}
        cfg = PreTrainedConfig.from_pretrained(ckpt)
        cfg.pretrained_path = ckpt
        meta = LeRobotDatasetMetadata("local/tiny", root={str(trained / 'ds')!r})
        policy = make_policy(cfg, ds_meta=meta)
        pre, post = make_pre_post_processors(cfg, pretrained_path=ckpt)
        obs = {{"observation.state": torch.randn(4), "observation.environment_state": torch.randn(3),
               "task": "push the block"}}
        action = post(policy.select_action(pre(obs)))
        assert type(policy).__name__ == "PrefPIPolicy", type(policy)
        assert tuple(action.shape) == (1, 2), action.shape
        from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
        p2 = PrefPIPolicy.from_pretrained(ckpt)
        chunk = p2.predict_action_chunk(pre({{**obs}}) | {{
            "observation.state": torch.randn(1, 2, 4), "observation.environment_state": torch.randn(1, 2, 3)}})
        assert tuple(chunk.shape) == (1, 4, 2), chunk.shape
        print("OK", p2.config.guidance.scale)
    """)
    out = run_cli([sys.executable, "-c", code])
    assert "OK 4.0" in out.stdout


def test_lerobot_train_from_plain_diffusion_checkpoint(trained, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    ds = LeRobotDataset("local/tiny", root=trained / "ds")
    inp, out = features_of(ds)
    DiffusionPolicy(tiny_diffusion_backbone(input_features=inp, output_features=out)).save_pretrained(tmp_path / "base")
    run_cli(["lerobot-train", "--policy.type=prefpi", f"--policy.init_from={tmp_path / 'base'}",
             "--policy.backbone.num_inference_steps=3",
             "--dataset.repo_id=local/tiny", f"--dataset.root={trained / 'ds'}", "--steps=2", "--batch_size=4",
             "--num_workers=0", "--save_freq=2", "--policy.push_to_hub=false", "--policy.device=cpu",
             f"--output_dir={tmp_path / 'out'}"], cwd=tmp_path)
    cfg = json.loads((tmp_path / "out/checkpoints/last/pretrained_model/config.json").read_text())
    assert cfg["init_from"] is None and cfg["base_policy"] == str(tmp_path / "base")
    assert cfg["backbone"]["horizon"] == 8  # architecture read from the base checkpoint
    assert cfg["backbone"]["num_inference_steps"] == 3  # explicit CLI override still applies
