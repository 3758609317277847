"""The README's first command at its shortest configuration: it runs through, and its terminal
shows the stages, progress bars and tables, with no traceback and no third-party noise."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

# what a first-time user would read as "broken" or as noise
NOISE = ("Traceback", "Warning:", "warnings.warn", "libtorchcodec", "Could not load", "OpenGL_accelerate",
         "Loading weights from local directory", "'batch_size':")


def test_shortest_main_job_prints_stages_and_tables_only(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path / "job"), "DEMOS": "2", "BASE_STEPS": "10", "ITERATIONS": "1",
           "ROLLOUTS": "2", "FT_STEPS": "5"}
    env.pop("PYTHONWARNINGS", None)
    proc = subprocess.run(["bash", str(ROOT / "examples" / "widowx_height.sh")], capture_output=True, text=True,
                          env=env, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    for needle in NOISE:
        assert needle not in out, (needle, out[-3000:])
    for stage in ("== 1/3 scripted demonstrations", "== 2/3 base diffusion policy", "== 3/3 PrefPI",
                  "the final policy, evaluated", "final vs base on the same scenes", "time per stage"):
        assert stage in out, stage
    assert re.search(r"^\s+total\s+\d+ s$", out, re.M), out[-1000:]
    job = tmp_path / "job"
    assert (job / "base" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert "'batch_size': 64" in (job / "base_train.log").read_text()  # the config dump is kept, in the log
    assert (job / "steer" / "learning_curve.png").is_file() and (job / "steer" / "trajectories.png").is_file()
    # the run recorded its configuration: the recipe file's, but for the sizes this test shrank
    ran = json.loads((job / "steer" / "config.json").read_text())
    recipe = yaml.safe_load((ROOT / "examples" / "configs" / "widowx_steer.yaml").read_text())
    shrunk = {"iterations": 1, "rollouts": 2, "eval_rollouts": 2, "train.steps": 5}
    for key, value in _flat(recipe).items():
        got = _flat(ran)[key]
        assert got == shrunk.get(key, value) or (isinstance(value, float) and got == pytest.approx(value)), key


def _flat(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def test_lerobot_train_stage_silences_only_the_resource_tracker_warning(tmp_path):
    """lerobot-train's loader workers can leave a semaphore behind at exit, and Python's resource
    tracker then prints a UserWarning (seen once in CI, at random). The main job's filter silences
    that warning and nothing else."""
    script = (ROOT / "examples" / "widowx_height.sh").read_text()
    match = re.search(r'PYTHONWARNINGS="\$\{PYTHONWARNINGS:\+\$PYTHONWARNINGS,\}([^"]+)"', script)
    assert match, "the lerobot-train stage sets no PYTHONWARNINGS filter"
    leak = ("import multiprocessing as mp, os, warnings\n"
            "warnings.warn('another warning')\n"
            "s = mp.get_context('spawn').Semaphore()\n"
            "os._exit(0)\n")

    def run(env_filter):
        env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
        if env_filter:
            env["PYTHONWARNINGS"] = env_filter
        # the tracker reports after the process exits; run() waits for it, as it holds the stderr pipe
        proc = subprocess.run([sys.executable, "-c", leak], capture_output=True, text=True, env=env, timeout=60)
        return proc.stderr

    assert "leaked semaphore" in run(None)  # the warning this guards against is real
    out = run(match.group(1))
    assert "leaked semaphore" not in out and "another warning" in out, out


@pytest.mark.slow
def test_the_image_job_at_its_shortest_steers_a_policy_that_sees_no_object_pose(tmp_path):
    """examples/widowx_height_pixels.sh: demos with the cameras, a base with LeRobot's vision encoder on the front
    camera and the joints, the state job's steering recipe on the image env; nothing the policy reads is a pose."""
    env = {**os.environ, "OUT": str(tmp_path / "job"), "DEMOS": "2", "BASE_STEPS": "4", "ITERATIONS": "1",
           "ROLLOUTS": "2", "FT_STEPS": "2"}
    proc = subprocess.run(["bash", str(ROOT / "examples" / "widowx_height_pixels.sh")], capture_output=True,
                          text=True, env=env, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "widowx_pixels_demos.yaml" in out and "widowx_pixels_base.yaml" in out and "time per stage" in out
    assert "Svt[info]" not in out  # the camera videos' encoder is quiet (the steering CLI sets SVT_LOG)
    job = tmp_path / "job"
    base = json.loads((job / "base" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert set(base["input_features"]) == {"observation.state", "observation.images.agentview"}
    ran = json.loads((job / "steer" / "config.json").read_text())
    assert ran["env"]["obs_type"] == "pixels_agent_pos" and ran["env"]["observation_height"] == 48
    assert ran["weights"]["learned"] is True  # the state job's recipe
