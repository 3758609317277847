"""Two processes (slow tier): the main process rolls out, ranks and writes; both fine-tune (DDP through
accelerate, over gloo on the CPU); the same files as a single-process run, written once; both
processes end each fine-tune with identical weights; resume works.

On GPUs ``accelerate launch --multi_gpu --num_processes N lerobot-prefpi-steer ...``; accelerate's
``--cpu`` launcher starts one process only (multi-CPU needs MPI there), so the CPU test starts the two
processes with ``torchrun``, whose environment accelerate's ``PartialState`` picks up (gloo)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import widowx_base_policy

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return widowx_base_policy(tmp_path_factory.mktemp("mp"))


def steer(base, out, rankings, processes: int, resume=False) -> subprocess.CompletedProcess:
    args = [f"--policy.path={base}", "--env.type=prefpi_widowx", "--env.obs_type=state", "--env.episode_length=15",
            "--preference.type=file", f"--preference.path={rankings}/iter_{{iteration:03d}}.json", "--iterations=2",
            "--rollouts=4", "--n_envs=2", "--train.steps=6", "--train.batch_size=4", "--progress=false",
            f"--output_dir={out}", f"--resume={str(resume).lower()}"]
    launcher = ([str(BIN / "torchrun"), "--standalone", f"--nproc_per_node={processes}"] if processes > 1 else [])
    cmd = [*launcher, str(BIN / "lerobot-prefpi-steer"), *args]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


def files(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and "videos" not in p.parts)


def test_two_processes_fine_tune_together_and_write_once(base, tmp_path):
    rankings = tmp_path / "rankings"
    rankings.mkdir()
    for k in range(2):
        (rankings / f"iter_{k:03d}.json").write_text(json.dumps(
            {"order": [3, 1, 0, 2], "success_overrides": {"3": True, "1": True, "0": True}}))
    single, double = tmp_path / "single", tmp_path / "double"
    steer(base, single, rankings, 1)
    proc = steer(base, double, rankings, 2)
    log = proc.stdout + proc.stderr
    assert log.count("weights identical on all 2 processes") == 2, log[-3000:]  # one line per fine-tune
    assert files(double) == files(single)
    for k in range(2):
        train = json.loads((double / f"iter_{k:03d}" / "train.json").read_text())
        assert train["steps"] == 6
    # resumed with two processes after the end: nothing redone, the summary rewritten once
    steer(base, double, rankings, 2, resume=True)
    assert files(double) == sorted([*files(single), "config_resumed.json"])  # the resumed run's configuration beside
