"""Shared helpers for the WidowX tests (imported by tests/test_widowx_*.py and test_robots_*.py).

Points ``MENAGERIE_ROOT`` at the repo's sibling ``shared/menagerie`` when it is not set, so the
tests never download anything, and selects headless EGL rendering.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("MENAGERIE_ROOT", str((REPO_ROOT / ".." / "shared" / "menagerie").resolve()))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import lerobot_prefpi.envs  # noqa: E402,F401  (registers the gym id)

GYM_ID = "lerobot_prefpi/WidowXCubePickPlace-v0"
VENV_BIN = REPO_ROOT / ".venv" / "bin"


def make_env(**kwargs) -> gym.Env:
    """``gym.make`` of the WidowX env with test-friendly defaults (state obs)."""
    kwargs.setdefault("obs_type", "state")
    return gym.make(GYM_ID, **kwargs)


def run_expert(env: gym.Env, seed: int, expert_config=None, max_steps: int = 200, override=None):
    """Roll the scripted expert out for one episode; returns the list of infos (reset info first).

    ``override(k, action) -> action`` may replace the k-th action (0-based).
    """
    from lerobot_prefpi.envs.widowx.expert import ScriptedExpert

    _, info = env.reset(seed=seed)
    expert = ScriptedExpert(expert_config)
    expert.reset(env, seed=seed)
    infos = [info]
    for k in range(max_steps):
        action = expert.act()
        if override is not None:
            action = override(k, action)
        _, _, term, trunc, info = env.step(action)
        infos.append(info)
        if term or trunc:
            break
    return infos


def sub_env_python() -> dict[str, str]:
    """Environment for subprocesses (CLI tests): offline, EGL, Menagerie root, no W&B."""
    env = dict(os.environ)
    env.update({"HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "HF_DATASETS_OFFLINE": "1",
                "TOKENIZERS_PARALLELISM": "false"})
    return env


def assert_close(a, b, atol: float, what: str) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.allclose(a, b, atol=atol), f"{what}: {a} vs {b} (atol {atol})"
