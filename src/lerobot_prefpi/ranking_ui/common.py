"""What the web and terminal sources share: the rollouts they show and the earlier-submission check."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from lerobot_prefpi.ranking import RolloutSummary
from lerobot_prefpi.ranking_ui.episodes import RolloutInfo, read_rollouts

logger = logging.getLogger(__name__)

DEFAULT_TOP_FRACTION = 0.4  # SteerConfig.top_fraction's default


def rollout_infos(rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> list[RolloutInfo]:
    """The driver's summaries, with the target's own verdict (None: no detector) read from disk."""
    on_disk = {}
    if (Path(iteration_dir) / "rollouts").is_dir():
        on_disk = {r.episode: r for r in read_rollouts(iteration_dir)}
    out = []
    for s in rollouts:
        disk = on_disk.get(s.episode)
        out.append(RolloutInfo(episode=s.episode, detected=disk.detected if disk else s.success,
                               metrics=dict(s.metrics), length=s.length,
                               failure_reason=disk.failure_reason if disk else ""))
    return out


def resolve_top_fraction(source) -> float:
    """The driver's ``top_fraction`` (it sets ``source.top_fraction``), else SteerConfig's default."""
    fraction = source.top_fraction
    if fraction is None:
        logger.warning("preference source %r: the driver did not pass its top_fraction; showing the count for "
                       "the default %.2f.", source.name, DEFAULT_TOP_FRACTION)
        return DEFAULT_TOP_FRACTION
    if not (0.0 < float(fraction) <= 1.0):
        raise ValueError(f"`top_fraction` must be in (0, 1], got {fraction}.")
    return float(fraction)
