"""Episode metrics for preference scorers, from the env's per-step ``info`` dicts.

Pure numpy, no simulator: the same function scores sim rollouts and real-robot rollouts whose
infos carry the same keys (``cube_pos`` (3,) [m], ``cube_height`` [m], ``grasped``, ``time`` [s],
``is_success``, optionally ``plate_pos`` (3,) [m]). ``infos[0]`` is the reset info.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

METRIC_KEYS: tuple[str, ...] = (
    "success",
    "completion_time",
    "episode_time",
    "max_height_grasped",
    "lateral_displacement",
    "lateral_displacement_signed",
    "throw_distance",
    "grasp_fraction",
)
# how plots and tables name them (with units)
METRIC_LABELS: dict[str, str] = {
    "success": "success (0/1)",
    "completion_time": "completion time [s]",
    "episode_time": "episode time [s]",
    "max_height_grasped": "carry height: highest cube z while grasped [m]",
    "lateral_displacement": "lateral displacement of the carry [m]",
    "lateral_displacement_signed": "signed lateral displacement (> 0 left) [m]",
    "throw_distance": "throw distance after release [m]",
    "grasp_fraction": "fraction of steps grasped",
}
_REQUIRED = ("cube_pos", "cube_height", "grasped", "time", "is_success")


def episode_metrics(infos: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Scorer quantities of one finished episode.

    Returns (all floats):
        success                      1.0 if any step reported ``is_success``, else 0.0
        completion_time [s]          time of the first successful step; the episode's duration if none
        episode_time [s]             time of the last step
        max_height_grasped [m]       max cube height above the table while grasped; 0 if never grasped
        lateral_displacement [m]     max |distance| of the grasped cube's path (xy) from the straight
                                     line start cube position -> plate centre
        lateral_displacement_signed [m]  that deviation with its sign: > 0 to the left of the
                                     direction of travel (counter-clockwise, seen from above)
        throw_distance [m]           horizontal distance from where the cube was released (last
                                     grasped step) to where it is at the end; 0 if never grasped
        grasp_fraction               fraction of steps with the cube grasped

    Raises:
        ValueError: empty ``infos`` or a step missing a required key (named in the message).
    """
    if len(infos) == 0:
        raise ValueError("episode_metrics needs at least one info dict (the reset info), got none")
    for i, info in enumerate(infos):
        missing = [k for k in _REQUIRED if k not in info]
        if missing:
            raise ValueError(f"infos[{i}] lacks {missing}; expected keys {list(_REQUIRED)}")
    pos = np.array([np.asarray(i["cube_pos"], float)[:3] for i in infos])
    height = np.array([float(i["cube_height"]) for i in infos])
    grasped = np.array([bool(i["grasped"]) for i in infos])
    t = np.array([float(i["time"]) for i in infos])
    success = np.array([bool(i["is_success"]) for i in infos])

    first_success = int(np.argmax(success)) if success.any() else None
    out = {
        "success": float(success.any()),
        "completion_time": float(t[first_success] if first_success is not None else t[-1]),
        "episode_time": float(t[-1]),
        "max_height_grasped": float(height[grasped].max()) if grasped.any() else 0.0,
        "lateral_displacement": 0.0,
        "lateral_displacement_signed": 0.0,
        "throw_distance": 0.0,
        "grasp_fraction": float(grasped.mean()),
    }
    if not grasped.any():
        return out

    start = pos[0, :2]
    goal = np.asarray(infos[0].get("plate_pos", pos[-1]), float)[:2]
    direction = goal - start
    norm = float(np.linalg.norm(direction))
    if norm > 1e-9:
        u = direction / norm
        rel = pos[grasped, :2] - start
        signed = u[0] * rel[:, 1] - u[1] * rel[:, 0]  # z of u x rel: > 0 left of travel
        k = int(np.argmax(np.abs(signed)))
        out["lateral_displacement"] = float(abs(signed[k]))
        out["lateral_displacement_signed"] = float(signed[k])

    release = int(np.flatnonzero(grasped)[-1])
    out["throw_distance"] = float(np.linalg.norm(pos[-1, :2] - pos[release, :2]))
    return out
