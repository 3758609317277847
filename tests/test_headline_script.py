"""benchmarks/headline.sh and the main job read one recipe file, which parses into the driver's config and names no
task phase, index or distance; bad input stops the headline with a message that names the variable (the runs
themselves are benchmarks/steer_widowx.py's, tested in test_steer_widowx_bench.py)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
HEADLINE = ROOT / "benchmarks" / "headline.sh"
MAIN_JOB = ROOT / "examples" / "widowx_height.sh"
RECIPE = ROOT / "examples" / "configs" / "widowx_steer.yaml"
# settings that tell the guidance where the preference lives (the user's knowledge, not the method's)
HAND_SET = ("guidance_gate_below", "guidance_near_within", "guidance_near_dims", "unguided_dims", "gate_dim",
            "near_dims", "reference_state_above", "reference_hold_before_s")


def _keys(tree, prefix=""):
    for key, value in tree.items():
        yield prefix + key
        if isinstance(value, dict):
            yield from _keys(value, f"{prefix}{key}.")


def test_the_main_job_and_the_headline_read_the_recipe_file():
    assert "--config_path=$CONFIGS/widowx_steer.yaml" in MAIN_JOB.read_text()
    assert 'RECIPE="${RECIPE:-examples/configs/widowx_steer.yaml}"' in HEADLINE.read_text()


def test_the_recipe_names_no_phase_index_or_distance():
    keys = list(_keys(yaml.safe_load(RECIPE.read_text())))
    assert "weights.learned" in keys
    assert not [k for k in keys if k.rsplit(".", 1)[-1] in HAND_SET], keys


def _run(tmp_path, **env):
    return subprocess.run(["bash", str(HEADLINE)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "OUT": str(tmp_path / "out"), **env})


def test_headline_without_a_base_policy_names_POLICY(tmp_path):
    proc = _run(tmp_path, POLICY=str(tmp_path / "nowhere"))
    assert proc.returncode == 2
    assert "POLICY=" in proc.stderr and "nowhere" in proc.stderr and "widowx_height.sh" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_headline_refuses_an_unknown_part_or_seed_set_before_running_anything(tmp_path):
    policy = tmp_path / "base"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"")
    proc = _run(tmp_path, POLICY=str(policy), PARTS="up sideways")
    assert proc.returncode == 2
    assert "PARTS has 'sideways'" in proc.stderr and "up, lower, time, left or right" in proc.stderr
    assert not (tmp_path / "out" / "logs").exists()
    proc = _run(tmp_path, POLICY=str(policy), SEED_SET="mine")
    assert proc.returncode == 2 and "SEED_SET is 'mine'; expected tuning or evaluation" in proc.stderr
