"""Each iteration's dataset (and checkpoint) pushed to a loopback Hub by the real
huggingface_hub client, then loaded back with LeRobot's own loaders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hub_server import hub_server  # noqa: F401  (fixture)
from lerobot_prefpi.steering.preferences import FileSource
from test_steering_e2e import base, make_cfg, rankings_dir, run  # noqa: F401  (fixtures/helpers)


def test_push_each_iteration_and_load_back(base, tmp_path, hub_server):  # noqa: F811
    from huggingface_hub import snapshot_download
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rk = rankings_dir(tmp_path)
    cfg = make_cfg(base, tmp_path / "run")
    cfg.dataset.repo_id = "prefpi-user/widowx_steer"
    cfg.dataset.push_to_hub = True
    cfg.dataset.push_checkpoints = True
    run(cfg, FileSource(str(rk / "iter_{iteration:03d}.json")))

    refs = hub_server.refs("prefpi-user/widowx_steer", "dataset")
    branches = set(refs["branches"])
    assert {"iter_000", "iter_001"} <= branches, refs
    for k in (0, 1):
        ds = LeRobotDataset("prefpi-user/widowx_steer", root=tmp_path / f"dl_{k}", revision=f"iter_{k:03d}")
        assert ds.num_episodes == 4
        eps = ds.meta.episodes
        assert list(eps["prefpi/iteration"]) == [k] * 4
        assert sorted(eps["prefpi/rank"]) == [0, 1, 2, 3]
        assert sum(bool(p) for p in eps["prefpi/preferred"]) == 2
        assert isinstance(ds[0]["task"], str) and not ds[0]["task"].startswith("[cfg]")

    # The checkpoint of iteration 1, from its branch of the "-policy" model repo.
    ckpt = Path(snapshot_download("prefpi-user/widowx_steer-policy", revision="iter_001",
                                  local_dir=tmp_path / "ckpt"))
    cfg_json = json.loads((ckpt / "config.json").read_text())
    assert cfg_json["type"] == "prefpi"
    from lerobot_prefpi.steering.checkpoints import load_policy

    policy, _, _ = load_policy(ckpt)
    assert policy.config.guidance.scale == 5.0


def test_push_without_repo_id_is_refused(base, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match="repo_id"):
        make_cfg(base, tmp_path / "x", dataset=type(make_cfg(base, tmp_path / "y").dataset)(push_to_hub=True))
