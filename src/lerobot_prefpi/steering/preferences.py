"""Preference sources and their configs (``--preference.type=...``).

A *preference source* orders an iteration's rollouts, best first. Only the order is used,
never a score's value (a person's ranking and a scorer's are interchangeable). Sources:

- scripted scorers for benchmarks (``height``, ``time``, ``direction``, ``throw``, ``success``);
- ``file``: a ranking produced elsewhere (another machine, a labelling tool);
- ``web`` and ``terminal``: a person ranks (the sources live in ``ranking_ui/``, loaded by ``build()``).

The ranking types and PrefPI's selection (the top ``fraction`` of the *successful* rollouts) are
in :mod:`lerobot_prefpi.ranking`.
"""

from __future__ import annotations

import abc
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import draccus

from lerobot_prefpi.ranking import PreferenceSource, Ranking, RolloutSummary, validate_ranking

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
        self.top_fraction: float | None = None
        self.wants_video = False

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
    """Any episode metric the target reports: higher preferred, or lower with ``lower=true``.

    ``height``, ``time``, ``direction`` and ``throw`` are this with the WidowX env's metrics as
    defaults (``time`` prefers lower values, i.e. faster).
    """

    metric: str = ""  # an episode metric of the target: return, episode_time, max_height_grasped, ...
    lower: bool = False  # true: lower values preferred

    def __post_init__(self) -> None:
        if not self.metric:
            raise ValueError("`preference.metric` must name an episode metric the target reports (e.g. return, "
                             "episode_time, max_height_grasped), got ''.")

    def build(self) -> PreferenceSource:
        sign = -1.0 if self.lower else 1.0
        name = f"metric:{self.metric}" if self.type == "metric" else self.type
        return ScriptedScorer(name, lambda r: sign * _metric(r, self.metric))


@PreferenceConfig.register_subclass("height")
@dataclass
class HeightPreference(MetricPreference):
    """Higher transport (max cube height while grasped) preferred."""

    metric: str = "max_height_grasped"  # the episode metric ranked


@PreferenceConfig.register_subclass("time")
@dataclass
class TimePreference(MetricPreference):
    """Faster completion preferred (``lower=false``: slower)."""

    metric: str = "completion_time"  # the episode metric ranked
    lower: bool = True  # true: lower values preferred (faster)


@PreferenceConfig.register_subclass("direction")
@dataclass
class DirectionPreference(MetricPreference):
    """Larger signed displacement of the transport path preferred (the WidowX env's signed lateral
    displacement of the grasped cube path, > 0 to the left of travel; ``lower=true``: to the right)."""

    metric: str = "lateral_displacement_signed"  # the episode metric ranked


@PreferenceConfig.register_subclass("throw")
@dataclass
class ThrowPreference(MetricPreference):
    """Farther throw (cube travel after release) preferred."""

    metric: str = "throw_distance"  # the episode metric ranked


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
        self.top_fraction: float | None = None
        self.wants_video = False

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

    path: str = "rankings/iter_{iteration:03d}.json"  # ranking file per iteration ({iteration}, {iteration_dir})
    wait_s: float = 0.0  # wait this long for the file to appear [s]; 0 = it must exist

    def build(self) -> PreferenceSource:
        return FileSource(self.path, self.wait_s)


# ---- a person ranks (the sources load the server / video encoding in build()) ----------------
#
#     lerobot-prefpi-steer ... --preference.type=web                      # http://127.0.0.1:8765/
#     lerobot-prefpi-steer ... --preference.type=web --preference.host=0.0.0.0 --preference.port=0
#     lerobot-prefpi-steer ... --preference.type=terminal


@PreferenceConfig.register_subclass("web")
@dataclass
class WebPreference(PreferenceConfig):
    """A local web page: watch every rollout, pick the preferred ones (or order them), submit.

    Attributes:
        host: interface to listen on. ``127.0.0.1`` is this machine only; ``0.0.0.0`` every
            interface (anyone who can reach the machine can then rank).
        port: TCP port (0: a free one; the URL is printed either way).
        timeout_s: how long the driver waits for a submission per iteration (0: no limit).
        fps: video playback rate (the target's control rate).
        open_browser: open the page in this machine's default browser.
    """

    host: str = "127.0.0.1"  # 0.0.0.0: listen on every interface
    port: int = 8765  # 0: a free port (the URL is printed)
    timeout_s: float = 0.0  # per iteration; 0: wait forever
    fps: int = 10  # video playback rate
    open_browser: bool = False  # open the page in this machine's browser

    def __post_init__(self) -> None:
        if not (0 <= self.port <= 65535):
            raise ValueError(f"`preference.port` must be in 0..65535 (0: a free port), got {self.port}.")
        if self.timeout_s < 0:
            raise ValueError(f"`preference.timeout_s` must be >= 0 (0: wait forever), got {self.timeout_s}.")
        if self.fps < 1:
            raise ValueError(f"`preference.fps` must be >= 1, got {self.fps}.")
        if not self.host:
            raise ValueError("`preference.host` must name an interface, e.g. 127.0.0.1 or 0.0.0.0.")

    def build(self) -> PreferenceSource:
        from lerobot_prefpi.ranking_ui.web import WebSource

        return WebSource(host=self.host, port=self.port, timeout_s=self.timeout_s, fps=self.fps,
                         open_browser=self.open_browser)


@PreferenceConfig.register_subclass("terminal")
@dataclass
class TerminalPreference(PreferenceConfig):
    """Keyboard ranking: lists rollouts (video file paths, metrics), reads ``pick 3 1`` or ``3 1 0 2``.

    Attributes:
        fps: frame rate of the MP4s it writes (``iter_KKK/videos/``).
        videos: encode MP4s of every view (off: list the metrics only).
        show_metrics: list the scripted metrics (off: rank by watching only).
        confirm: ask before accepting a ranking.
    """

    fps: int = 10  # frame rate of the MP4s
    videos: bool = True  # encode MP4s of every view and list their paths
    show_metrics: bool = True  # list the scripted metrics
    confirm: bool = True  # ask before accepting a ranking

    def __post_init__(self) -> None:
        if self.fps < 1:
            raise ValueError(f"`preference.fps` must be >= 1, got {self.fps}.")

    def build(self) -> PreferenceSource:
        from lerobot_prefpi.ranking_ui.terminal import TerminalSource

        return TerminalSource(fps=self.fps, videos=self.videos, show_metrics=self.show_metrics, confirm=self.confirm)
