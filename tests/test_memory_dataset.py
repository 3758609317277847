"""A camera-free LeRobot dataset served from memory, and `lerobot-prefpi-train` (LeRobot's trainer over it)."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from helpers import TINY_DIFFUSION_ARGS, run_cli, tiny_dataset
from lerobot_prefpi.memory_dataset import InMemoryDataset, serve_from_memory, why_not_in_memory

WINDOWS = {"observation.state": [-0.1, 0.0], "observation.environment_state": [-0.1, 0.0],
           "action": [i / 10 for i in range(-1, 7)]}


def _lerobot(root, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/tiny", root=root, **kw)


def _assert_same_item(a: dict, b: dict):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def test_every_item_is_lerobots_own(tmp_path):
    """Windows, padding flags (episode edges), indices and task strings: bit for bit, every index."""
    tiny_dataset(tmp_path / "ds", n_episodes=3, episode_len=9, cond_episodes=(1,))
    plain = _lerobot(tmp_path / "ds", delta_timestamps=WINDOWS)
    served = InMemoryDataset(plain)
    assert served.read == "columns"  # one pass over the table, checked against __getitem__
    assert len(served) == len(plain) == 27
    for i in range(len(plain)):
        _assert_same_item(served[i], plain[i])
    assert served[9]["task"].startswith("[cfg]") and served[9]["action_is_pad"][0]  # an episode's first frame
    # the wrapped dataset's attributes, as LeRobot's trainer reads them
    assert served.meta is plain.meta and served.num_episodes == 3 and served.num_frames == 27
    # an item handed out is a new dict: a caller replacing a key leaves the stored item alone
    item = served[0]
    item["task"] = "changed"
    assert served[0]["task"] != "changed"


def test_an_episode_subset_is_read_in_one_pass_bit_for_bit(tmp_path):
    """A dataset loaded with some of its episodes (absolute frame indices no longer the rows): the same items."""
    tiny_dataset(tmp_path / "ds", n_episodes=4, episode_len=6, cond_episodes=(2,))
    plain = _lerobot(tmp_path / "ds", delta_timestamps=WINDOWS, episodes=[1, 2])
    served = InMemoryDataset(plain)
    assert served.read == "columns" and len(served) == len(plain) == 12
    for i in range(len(plain)):
        _assert_same_item(served[i], plain[i])


def test_a_one_pass_read_that_differs_falls_back_to_lerobots_items(tmp_path, monkeypatch, caplog):
    """Where the one-pass read disagrees with __getitem__ (a LeRobot whose reader changed), every item is read
    with __getitem__: what is served is still LeRobot's own."""
    import logging

    from lerobot_prefpi import memory_dataset

    tiny_dataset(tmp_path / "ds", n_episodes=2, episode_len=5)
    plain = _lerobot(tmp_path / "ds", delta_timestamps=WINDOWS)
    real = memory_dataset.read_columns

    def shifted(dataset):
        columns = real(dataset)
        columns["action"] = columns["action"] + 1.0
        return columns

    monkeypatch.setattr(memory_dataset, "read_columns", shifted)
    with caplog.at_level(logging.INFO, logger="lerobot_prefpi.memory_dataset"):
        served = InMemoryDataset(plain)
    assert served.read == "items" and "differs from LeRobot's item 0" in caplog.text
    for i in range(len(plain)):
        _assert_same_item(served[i], plain[i])

    def broken(dataset):
        raise AttributeError("'LeRobotDataset' object has no attribute '_ensure_reader'")

    monkeypatch.setattr(memory_dataset, "read_columns", broken)
    assert InMemoryDataset(plain).read == "items"


def test_a_dataset_with_cameras_stays_as_lerobot_built_it(tmp_path):
    tiny_dataset(tmp_path / "ds", n_episodes=2, episode_len=4, image_shape=(8, 8, 3))
    plain = _lerobot(tmp_path / "ds")
    assert "observation.images.cam" in why_not_in_memory(plain)
    assert serve_from_memory(plain) is plain
    with pytest.raises(ValueError, match=r"InMemoryDataset: .*cameras \(observation\.images\.cam\)"):
        InMemoryDataset(plain)


def test_a_dataset_over_the_size_limit_stays_as_it_is(tmp_path):
    tiny_dataset(tmp_path / "ds", n_episodes=2, episode_len=4)
    plain = _lerobot(tmp_path / "ds")
    assert "MiB allowed" in why_not_in_memory(plain, max_bytes=16)
    assert serve_from_memory(plain, max_bytes=16) is plain
    assert serve_from_memory(None) is None


def test_lerobot_prefpi_train_trains_what_lerobot_train_trains(tmp_path):
    """The same command line and seed through both: the same logged losses and the same weights, and the
    dataset read once from memory by ours."""
    tiny_dataset(tmp_path / "ds", n_episodes=4, episode_len=12, cond_episodes=(0, 2))
    weights, logs = {}, {}
    for command in ("lerobot-train", "lerobot-prefpi-train"):
        proc = run_cli([command, "--policy.type=prefpi", "--policy.backbone.type=diffusion", *TINY_DIFFUSION_ARGS,
                        "--dataset.repo_id=local/tiny", f"--dataset.root={tmp_path / 'ds'}", "--steps=4",
                        "--batch_size=4", "--num_workers=0", "--save_freq=4", "--log_freq=1", "--seed=3",
                        "--policy.push_to_hub=false", "--policy.device=cpu", f"--output_dir={tmp_path / command}"],
                       cwd=tmp_path)
        logs[command] = proc.stdout + proc.stderr
        weights[command] = load_file(tmp_path / command / "checkpoints/last/pretrained_model/model.safetensors")
    assert "dataset served from memory: 48 items" in logs["lerobot-prefpi-train"]
    assert "served from memory" not in logs["lerobot-train"]
    assert weights["lerobot-train"].keys() == weights["lerobot-prefpi-train"].keys()
    for key, value in weights["lerobot-train"].items():
        assert torch.equal(value, weights["lerobot-prefpi-train"][key]), key


def test_a_bad_size_limit_is_one_line(monkeypatch, capsys):
    from lerobot_prefpi.scripts import train

    monkeypatch.setenv("PREFPI_MEMORY_DATASET_MB", "lots")
    with pytest.raises(SystemExit, match=r"^lerobot-prefpi-train: error: PREFPI_MEMORY_DATASET_MB must be a number "
                                         r"of MiB >= 0 \(0 = never serve from memory\), got 'lots'$"):
        train._max_bytes()
    monkeypatch.setenv("PREFPI_MEMORY_DATASET_MB", "1.5")
    assert train._max_bytes() == int(1.5 * 2**20)


def test_loader_workers_started_with_spawn_get_the_same_batches(tmp_path):
    """LeRobot's trainer starts loader workers with "spawn": the served dataset is pickled to them whole (a few
    tensors, not one shared-memory handle per item), and their batches equal LeRobot's own."""
    tiny_dataset(tmp_path / "ds", n_episodes=3, episode_len=9)
    plain = _lerobot(tmp_path / "ds", delta_timestamps=WINDOWS)
    served = InMemoryDataset(plain)
    kw = dict(batch_size=5, shuffle=False, num_workers=2, multiprocessing_context="spawn")
    for ours, theirs in zip(torch.utils.data.DataLoader(served, **kw), torch.utils.data.DataLoader(plain, **kw),
                            strict=True):
        _assert_same_item(ours, theirs)


def test_lerobot_prefpi_train_resumes_like_lerobot_train(tmp_path):
    """A run stopped after its first checkpoint continues from it with LeRobot's own `--resume=true`."""
    tiny_dataset(tmp_path / "ds", n_episodes=4, episode_len=12)
    out = tmp_path / "out"
    run_cli(["lerobot-prefpi-train", "--policy.type=prefpi", "--policy.backbone.type=diffusion", *TINY_DIFFUSION_ARGS,
             "--dataset.repo_id=local/tiny", f"--dataset.root={tmp_path / 'ds'}", "--steps=2", "--save_freq=2",
             "--batch_size=4", "--num_workers=0", "--policy.push_to_hub=false", "--policy.device=cpu",
             f"--output_dir={out}"], cwd=tmp_path)
    saved = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    proc = run_cli(["lerobot-prefpi-train", f"--config_path={saved}", "--resume=true", "--steps=4", "--save_freq=2"],
                   cwd=tmp_path)
    log = proc.stdout + proc.stderr
    assert "dataset served from memory: 48 items" in log and "Resuming data order at epoch 0, sample 8" in log
    assert (out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").is_file()
