"""Where a steered diffusion policy may sample: the box of its training actions, widened as far as
the successful rollouts went.

LeRobot's diffusion sampler clips the predicted clean action chunk to ``[-r, r]`` in the policy's
normalised action units (``clip_sample_range`` r = 1: under MIN_MAX the demonstrations'
per-dimension min / max). Steering that never leaves that box cannot carry higher than the
demonstrations' joint ranges allow. With ``--action_margin=m`` the driver gives pi_{k+1}
per-dimension ``action_bounds`` = the box, stretched to cover every action of D_acc (every
successful rollout so far), plus ``m`` on each side: the policy may explore ``m`` beyond what
already succeeded, and the room grows only where success followed.

    low_d  = min(-r, min over D_acc of a_d) - m        high_d = max(r, max over D_acc of a_d) + m
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lerobot_prefpi.steering.buffers import EpisodeRef
from lerobot_prefpi.steering.rollout import load_episode


def normalizer(preprocessor):
    """The preprocessor's LeRobot ``NormalizerProcessorStep`` (the policy's own stats)."""
    from lerobot.processor import NormalizerProcessorStep

    for step in preprocessor.steps:
        if isinstance(step, NormalizerProcessorStep):
            return step
    raise ValueError("the policy's preprocessor has no NormalizerProcessorStep: its action units are unknown.")


def normalized_actions(rollout_dirs: dict[int, Path], episodes: Sequence[EpisodeRef], preprocessor) -> np.ndarray:
    """Every frame's action of ``episodes`` in the policy's normalised units, (frames, action_dim)."""
    from lerobot.processor import TransitionKey, create_transition

    raw = np.concatenate([load_episode(rollout_dirs[r.iteration], r.episode).frames["action"] for r in episodes])
    out = normalizer(preprocessor)(create_transition(action=torch.from_numpy(raw).float()))
    return out[TransitionKey.ACTION].numpy()


def widened_bounds(actions: np.ndarray, box: float, margin: float) -> list[list[float]]:
    """``[[low, high], ...]`` per action dimension: ``[-box, box]`` stretched over ``actions``
    ((frames, action_dim), normalised), plus ``margin`` on each side."""
    if margin < 0 or box <= 0:
        raise ValueError(f"`action_margin` must be >= 0 and the sampler's box > 0, got {margin}, {box}.")
    low = np.minimum(-box, actions.min(axis=0)) - margin
    high = np.maximum(box, actions.max(axis=0)) + margin
    return [[float(lo), float(hi)] for lo, hi in zip(low, high, strict=True)]
