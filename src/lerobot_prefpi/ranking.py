"""Rankings and PrefPI's selection: what a preference source sees, what it returns, what is chosen.

A torch-free leaf that the driver (``steering/``) and the ranking page (``ranking_ui/``) both import.

- :class:`RolloutSummary`: what a preference source sees of one rollout.
- :class:`Ranking`: an iteration's rollouts ordered best first (only the order is used), plus a
  person's success marks.
- :class:`PreferenceSource`: anything that ranks (a scripted scorer, a file, a person).
- :func:`select_top_successful`: PrefPI's D+_k, the top ``fraction`` of the successful rollouts;
  :func:`top_m` is its count, :func:`effective_success` the detector's verdicts with the marks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol


@dataclass(frozen=True)
class RolloutSummary:
    """What a preference source sees of one rollout."""

    episode: int  # index within the iteration, 0..N-1
    success: bool
    metrics: dict[str, float]
    length: int  # frames
    videos: dict[str, str] = field(default_factory=dict)  # camera -> path (for people)


@dataclass
class Ranking:
    """An iteration's rollouts ordered best first, plus optional success overrides.

    Attributes:
        order: every episode index of the iteration exactly once, best first.
        scores: optional per-episode score (provenance only; selection uses ``order``).
        success_overrides: episode -> success judged by a person (hardware without a detector).
        source: the preference source's name.
    """

    order: list[int]
    scores: dict[int, float] = field(default_factory=dict)
    success_overrides: dict[int, bool] = field(default_factory=dict)
    source: str = ""

    def rank_of(self) -> dict[int, int]:
        """episode -> rank (0 = most preferred)."""
        return {ep: r for r, ep in enumerate(self.order)}

    def to_json(self) -> dict[str, Any]:
        return {
            "order": self.order,
            "scores": {str(k): v for k, v in self.scores.items()},
            "success_overrides": {str(k): v for k, v in self.success_overrides.items()},
            "source": self.source,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Ranking:
        return cls(
            order=[int(e) for e in data["order"]],
            scores={int(k): float(v) for k, v in data.get("scores", {}).items()},
            success_overrides={int(k): bool(v) for k, v in data.get("success_overrides", {}).items()},
            source=str(data.get("source", "")),
        )


class PreferenceSource(Protocol):
    """Orders an iteration's rollouts. May block (a person ranking them).

    Attributes:
        name: shown in logs and recorded as ``Ranking.source``.
        top_fraction: the driver sets it to its selection fraction before the first ``rank`` (a
            person's page shows how many rollouts the driver will use); scorers ignore it.
        wants_video: True asks the driver to record each step's ``target.render()`` frame
            (``rollouts/ep_XXXX.render.npz``), so there is something to watch even when the policy
            sees no cameras. ``RolloutSummary.videos`` lists what exists.
    """

    name: str
    top_fraction: float | None
    wants_video: bool

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking: ...


def validate_ranking(order: Sequence[Any], episodes: Sequence[int], *, what: str = "ranking") -> list[int]:
    """Check that ``order`` lists every episode exactly once; returns it as ints.

    Raises ValueError naming duplicates, unknown ids and missing ids.
    """
    try:
        ints = [int(e) for e in order]
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: episode ids must be integers, got {list(order)[:10]}") from e
    known = set(episodes)
    seen: set[int] = set()
    dupes = sorted({e for e in ints if e in seen or seen.add(e)})  # type: ignore[func-returns-value]
    unknown = sorted(set(ints) - known)
    missing = sorted(known - set(ints))
    if dupes or unknown or missing:
        raise ValueError(
            f"{what} must list each of the {len(known)} rollouts {sorted(known)[:3]}...{sorted(known)[-1:]} "
            f"exactly once: duplicates {dupes}, unknown ids {unknown}, missing ids {missing}."
        )
    return ints


def effective_success(success: Mapping[int, bool], overrides: Mapping[int, bool]) -> dict[int, bool]:
    """Each episode's success: a person's mark where there is one, else the detector's verdict."""
    return {**{int(ep): bool(ok) for ep, ok in success.items()}, **{int(ep): bool(ok) for ep, ok in overrides.items()}}


def top_m(n_successful: int, fraction: float) -> int:
    """How many rollouts D+_k takes: ``ceil(fraction * n_successful)``, at least 1 when any succeeded.

    (The ``1e-9`` keeps ``0.4 * 5`` from rounding up to 3.)
    """
    if not (0.0 < fraction <= 1.0):
        raise ValueError(f"`top_fraction` must be in (0, 1], got {fraction}.")
    return 0 if n_successful <= 0 else max(1, math.ceil(fraction * n_successful - 1e-9))


def select_top_successful(ranking: Ranking, success: Mapping[int, bool], fraction: float) -> list[int]:
    """PrefPI's D+_k: the top ``fraction`` of the successful rollouts, in ranking order.

    ``success`` is the detector's verdicts; the ranking's ``success_overrides`` take precedence.
    Returns [] when none succeeded.
    """
    ok = effective_success(success, ranking.success_overrides)
    successful = [ep for ep in ranking.order if ok.get(ep, False)]
    return successful[: top_m(len(successful), fraction)]
