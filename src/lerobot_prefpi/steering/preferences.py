"""Preference sources, rankings, and top-m-of-successful selection.

A *preference source* orders an iteration's rollouts, best first. Only the order is used,
never a score's value (a person's ranking and a scorer's are interchangeable). Sources:

- scripted scorers for benchmarks (``height``, ``time``, ``direction``, ``throw``, ``success``);
- ``file``: a ranking produced elsewhere (another machine, a labelling tool);
- sources that wait for a person (``web``, ``terminal``) implement the same protocol.

Selection (PrefPI step 3): the top ``fraction`` of the *successful* rollouts, in ranking order.
"""

from __future__ import annotations

import abc
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import draccus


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


def select_top_successful(ranking: Ranking, success: dict[int, bool], fraction: float) -> list[int]:
    """PrefPI's D+_k: the top ``fraction`` of the successful rollouts, in ranking order.

    ``m = ceil(fraction * n_successful)`` (at least 1 when any rollout succeeded). Returns [] when
    none succeeded.
    """
    if not (0.0 < fraction <= 1.0):
        raise ValueError(f"`top_fraction` must be in (0, 1], got {fraction}.")
    ok = {**success, **ranking.success_overrides}
    successful = [ep for ep in ranking.order if ok.get(ep, False)]
    if not successful:
        return []
    m = max(1, math.ceil(fraction * len(successful) - 1e-9))
    return successful[:m]


class PreferenceSource(Protocol):
    """Orders an iteration's rollouts. May block (a person ranking them).

    A source for people may set ``wants_video = True``: the driver then also records each
    step's ``target.render()`` frame (``rollouts/ep_XXXX.render.npz``) so there is something to
    watch even when the policy sees no cameras. ``RolloutSummary.videos`` lists what exists.
    """

    name: str

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking: ...


# ---- configs (draccus choices: --preference.type=...) ----------------------------------------


@dataclass
class PreferenceConfig(draccus.ChoiceRegistry, abc.ABC):
    """``--preference.type=height|time|direction|throw|success|file`` (people: ``web``, ``terminal``)."""

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @abc.abstractmethod
    def build(self) -> PreferenceSource: ...


class ScriptedScorer:
    """Ranks by a scripted score, highest first; ties keep episode order. Failed rollouts last.

    Args:
        score_fn: RolloutSummary -> float (higher = more preferred).
    """

    def __init__(self, name: str, score_fn):
        self.name = name
        self.score_fn = score_fn

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking:
        scores = {r.episode: float(self.score_fn(r)) for r in rollouts}
        by_success = {r.episode: r.success for r in rollouts}
        order = sorted(scores, key=lambda e: (not by_success[e], -scores[e], e))
        return Ranking(order=order, scores=scores, source=self.name)


def _metric(r: RolloutSummary, key: str) -> float:
    if key not in r.metrics:
        raise ValueError(
            f"preference scorer needs the episode metric {key!r}; this target reports {sorted(r.metrics)}."
        )
    return float(r.metrics[key])


@PreferenceConfig.register_subclass("metric")
@dataclass
class MetricPreference(PreferenceConfig):
    """Any episode metric the target reports, higher (or ``lower=true``) preferred."""

    metric: str = "max_height_grasped"
    lower: bool = False

    def build(self) -> PreferenceSource:
        sign = -1.0 if self.lower else 1.0
        return ScriptedScorer(f"metric:{self.metric}", lambda r: sign * _metric(r, self.metric))


@PreferenceConfig.register_subclass("height")
@dataclass
class HeightPreference(MetricPreference):
    """Higher transport (max cube height while grasped) preferred. ``lower=true`` inverts it."""

    metric: str = "max_height_grasped"

    def build(self) -> PreferenceSource:
        source = super().build()
        source.name = self.type
        return source


@PreferenceConfig.register_subclass("time")
@dataclass
class TimePreference(PreferenceConfig):
    """Faster completion preferred (``slower=true`` inverts it)."""

    metric: str = "completion_time"
    slower: bool = False

    def build(self) -> PreferenceSource:
        sign = 1.0 if self.slower else -1.0
        return ScriptedScorer(self.type, lambda r: sign * _metric(r, self.metric))


@PreferenceConfig.register_subclass("direction")
@dataclass
class DirectionPreference(PreferenceConfig):
    """Larger displacement of the transport path along a direction preferred.

    ``metric`` must be a signed per-episode displacement (default: the WidowX env's signed
    lateral displacement of the grasped cube path; negative direction: ``sign=-1``).
    """

    metric: str = "lateral_displacement_signed"
    sign: float = 1.0

    def __post_init__(self) -> None:
        if self.sign not in (1.0, -1.0):
            raise ValueError(f"`preference.sign` must be 1 or -1, got {self.sign}.")

    def build(self) -> PreferenceSource:
        return ScriptedScorer(self.type, lambda r: self.sign * _metric(r, self.metric))


@PreferenceConfig.register_subclass("throw")
@dataclass
class ThrowPreference(PreferenceConfig):
    """Farther throw (cube travel after release) preferred."""

    metric: str = "throw_distance"

    def build(self) -> PreferenceSource:
        return ScriptedScorer(self.type, lambda r: _metric(r, self.metric))


@PreferenceConfig.register_subclass("success")
@dataclass
class SuccessPreference(PreferenceConfig):
    """Success only: successful rollouts first, in episode order (no other preference)."""

    def build(self) -> PreferenceSource:
        return ScriptedScorer(self.type, lambda r: 0.0)




class FileSource:
    """Reads a ranking produced elsewhere: ``path`` (``{iteration}`` is formatted) holds
    ``{"order": [best, ..., worst]}`` (optionally ``"success_overrides": {"3": false}``).

    With ``wait_s > 0`` it polls for the file until it appears (a labeller working elsewhere).
    """

    name = "file"

    def __init__(self, path: str, wait_s: float = 0.0, poll_s: float = 1.0):
        self.path, self.wait_s, self.poll_s = path, wait_s, poll_s

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking:
        path = Path(self.path.format(iteration=iteration, iteration_dir=iteration_dir))
        deadline = time.monotonic() + self.wait_s
        while not path.is_file():
            if time.monotonic() >= deadline:
                raise FileNotFoundError(
                    f"`preference.path`: no ranking file at {path} for iteration {iteration}. Write "
                    '{"order": [best, ..., worst]} listing every episode index of that iteration.'
                )
            time.sleep(self.poll_s)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"`preference.path`: {path} is not valid JSON ({e}).") from e
        if not isinstance(data, dict) or "order" not in data:
            raise ValueError(f'`preference.path`: {path} must hold {{"order": [...]}}, got {str(data)[:200]}')
        episodes = [r.episode for r in rollouts]
        order = validate_ranking(data["order"], episodes, what=f"ranking file {path}")
        overrides = {int(k): bool(v) for k, v in data.get("success_overrides", {}).items()}
        bad = sorted(set(overrides) - set(episodes))
        if bad:
            raise ValueError(f"ranking file {path}: success_overrides name unknown episodes {bad}.")
        return Ranking(order=order, success_overrides=overrides, source="file")


@PreferenceConfig.register_subclass("file")
@dataclass
class FilePreference(PreferenceConfig):
    """A ranking written elsewhere; ``path`` may contain ``{iteration}``."""

    path: str = "rankings/iter_{iteration:03d}.json"
    wait_s: float = 0.0

    def build(self) -> PreferenceSource:
        return FileSource(self.path, self.wait_s)


from lerobot_prefpi.ranking_ui import sources as _human_sources  # noqa: E402, F401  (registers web, terminal)
