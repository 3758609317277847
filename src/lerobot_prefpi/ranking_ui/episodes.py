"""Read an iteration's rollouts from disk without importing torch or LeRobot.

The files are the driver's (:mod:`lerobot_prefpi.io` names them): ``iter_KKK/rollouts/ep_XXXX.json``
(episode, success, metrics, length; written last, so it marks an episode complete),
``ep_XXXX.npz`` (feature arrays), ``ep_XXXX.render.npz`` (render frames).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_prefpi.io import episode_npz


@dataclass
class RolloutInfo:
    """What the ranking page and the terminal show of one rollout.

    ``detected`` is the target's own success verdict (None: the target has no detector, e.g.
    hardware; a person marks it). ``success`` is what the driver uses before any override
    (None -> False).
    """

    episode: int
    detected: bool | None
    metrics: dict[str, float]
    length: int
    failure_reason: str = ""
    videos: dict[str, Path] = field(default_factory=dict)  # view -> MP4

    @property
    def success(self) -> bool:
        return bool(self.detected)


def read_rollouts(iteration_dir: Path) -> list[RolloutInfo]:
    """Every complete episode in ``iteration_dir/rollouts``, by episode index."""
    rollout_dir = Path(iteration_dir) / "rollouts"
    if not rollout_dir.is_dir():
        raise FileNotFoundError(
            f"{iteration_dir} has no rollouts/ folder: give an iteration directory of a steering run "
            "(output_dir/iter_KKK) whose rollout phase has run."
        )
    out = []
    for p in sorted(rollout_dir.glob("ep_*.json")):
        ep = int(p.stem.split("_")[1])
        if not episode_npz(rollout_dir, ep).is_file():
            continue
        meta = json.loads(p.read_text())
        out.append(RolloutInfo(
            episode=ep, detected=meta.get("success"), metrics={k: float(v) for k, v in meta.get("metrics", {}).items()
                                                              if isinstance(v, (int, float))},
            length=int(meta.get("length", 0)), failure_reason=str(meta.get("failure_reason", "") or ""),
        ))
    return out
