"""Turning what a person submitted into a :class:`Ranking` the driver can use, with the checks.

A person either *picks* the preferred rollouts (exactly the count the driver will use) or
*orders* all of them. A pick becomes a full best-first order — the picked episodes in the
person's order, then the other successful ones, then the failed ones (each group by episode) —
so :func:`select_top_successful` with the same fraction and the same success marks returns
exactly the picked episodes. Both are checked here, server side, before anything is saved.

The submitted ranking is written atomically to ``iter_KKK/ranking.pending.json`` the moment it
is accepted; a source asked again for that iteration (the driver crashed before writing its
``ranking.json``) returns it instead of asking the person twice.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lerobot_prefpi.io import atomic_write_json, read_json
from lerobot_prefpi.ranking import Ranking, effective_success, select_top_successful, top_m, validate_ranking

PENDING_NAME = "ranking.pending.json"
DRAFT_NAME = "ranking.draft.json"
MODES = ("pick", "order")


class SubmissionError(ValueError):
    """A submission the person must fix (shown to them as is)."""


def pending_path(iteration_dir: Path) -> Path:
    return Path(iteration_dir) / PENDING_NAME


def draft_path(iteration_dir: Path) -> Path:
    return Path(iteration_dir) / DRAFT_NAME


def needed_count(success: Mapping[int, bool], overrides: Mapping[int, bool], fraction: float) -> int:
    """How many rollouts the driver will select with these success marks (:func:`top_m`)."""
    return top_m(sum(effective_success(success, overrides).values()), fraction)


def _episode_list(values: Any, what: str) -> list[int]:
    if not isinstance(values, (list, tuple)):
        raise SubmissionError(f"{what} must be a list of episode numbers, got {type(values).__name__}.")
    try:
        return [int(v) for v in values]
    except (TypeError, ValueError):
        raise SubmissionError(f"{what} must hold episode numbers, got {list(values)[:10]}.") from None


def parse_overrides(raw: Any, episodes: Sequence[int]) -> dict[int, bool]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise SubmissionError(f"success marks must map episode -> true/false, got {type(raw).__name__}.")
    try:
        out = {int(k): bool(v) for k, v in raw.items()}
    except (TypeError, ValueError):
        raise SubmissionError(f"success marks must be keyed by episode number, got {list(raw)[:10]}.") from None
    unknown = sorted(set(out) - set(episodes))
    if unknown:
        raise SubmissionError(f"success marks name unknown episodes {unknown}; this iteration has {sorted(episodes)}.")
    return out


def ranking_from_pick(picked: Sequence[int], success: Mapping[int, bool], overrides: Mapping[int, bool],
                      fraction: float, *, source: str) -> Ranking:
    """A "preferred subset" -> a full best-first :class:`Ranking` whose top selection is ``picked``.

    Args:
        picked: the preferred episodes, most preferred first.
        success: episode -> the target's verdict (every episode of the iteration).
        overrides: episode -> success as marked by the person (kept only where it differs).
    Raises:
        SubmissionError: unknown/duplicate episodes, a failed rollout picked, or the wrong count.
    """
    episodes = sorted(success)
    picked = _episode_list(list(picked), "the preferred rollouts")
    dupes = sorted({e for e in picked if picked.count(e) > 1})
    unknown = sorted(set(picked) - set(episodes))
    if dupes or unknown:
        raise SubmissionError(f"the preferred rollouts list unknown episodes {unknown} or repeat {dupes}; "
                              f"this iteration has episodes {episodes[0]}..{episodes[-1]}.")
    ok = effective_success(success, overrides)
    failed = [e for e in picked if not ok[e]]
    if failed:
        raise SubmissionError(f"episodes {failed} are marked failed: only successful rollouts can be preferred "
                              "(mark them succeeded if they did succeed, or pick others).")
    need = needed_count(success, overrides, fraction)
    if len(picked) != need:
        n_ok = sum(ok.values())
        raise SubmissionError(f"pick exactly {need} rollouts (top {fraction:g} of the {n_ok} successful, rounded up); "
                              f"you picked {len(picked)}.")
    rest_ok = [e for e in episodes if ok[e] and e not in picked]
    rest_failed = [e for e in episodes if not ok[e]]
    ranking = Ranking(order=[*picked, *rest_ok, *rest_failed],
                      success_overrides=_changed(success, overrides), source=source)
    selected = select_top_successful(ranking, dict(success), fraction)
    if selected != picked:  # the contract this function exists for; never expected to fire
        raise AssertionError(f"pick {picked} would select {selected}")
    return ranking


def ranking_from_order(order: Sequence[int], success: Mapping[int, bool], overrides: Mapping[int, bool],
                       *, source: str) -> Ranking:
    """A full best-first order of every episode -> :class:`Ranking` (validated)."""
    episodes = sorted(success)
    order = _episode_list(list(order), "the ranking")
    try:
        order = validate_ranking(order, episodes, what="the ranking")
    except ValueError as e:
        raise SubmissionError(str(e)) from None
    return Ranking(order=order, success_overrides=_changed(success, overrides), source=source)


def _changed(success: Mapping[int, bool], overrides: Mapping[int, bool]) -> dict[int, bool]:
    """Only the marks that change the target's verdict (what ``Ranking.success_overrides`` means)."""
    return {e: bool(v) for e, v in sorted(overrides.items()) if bool(v) != bool(success[e])}


def ranking_from_submission(data: Mapping[str, Any], success: Mapping[int, bool], fraction: float,
                            *, source: str) -> Ranking:
    """``{"mode": "pick"|"order", "picked"|"order": [...], "success_overrides": {...}}`` -> Ranking."""
    mode = data.get("mode", "pick")
    if mode not in MODES:
        raise SubmissionError(f"mode must be one of {MODES}, got {mode!r}.")
    overrides = parse_overrides(data.get("success_overrides"), list(success))
    if mode == "pick":
        return ranking_from_pick(data.get("picked", []), success, overrides, fraction, source=source)
    return ranking_from_order(data.get("order", []), success, overrides, source=source)


def write_pending(iteration_dir: Path, iteration: int, ranking: Ranking, **extra: Any) -> Path:
    """Save an accepted ranking atomically (``FileSource`` can read this file too)."""
    path = pending_path(iteration_dir)
    atomic_write_json(path, {**ranking.to_json(), "iteration": int(iteration),
                             "submitted_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **extra})
    return path


def read_pending(iteration_dir: Path, iteration: int, episodes: Sequence[int]) -> Ranking | None:
    """A ranking submitted earlier for this iteration, validated; None if there is none."""
    data = read_json(pending_path(iteration_dir))
    if data is None:
        return None
    if int(data.get("iteration", iteration)) != int(iteration):
        raise ValueError(f"{pending_path(iteration_dir)} is for iteration {data.get('iteration')}, not {iteration}; "
                         "remove it to rank this iteration again.")
    ranking = Ranking.from_json(data)
    ranking.order = validate_ranking(ranking.order, episodes, what=f"submitted ranking {pending_path(iteration_dir)}")
    return ranking
