"""``--preference.type=web`` and ``--preference.type=terminal``: a person ranks the rollouts.

Registered on import of :mod:`lerobot_prefpi.steering.preferences` (its last line imports this
module). Cheap: the server, PyAV and the sources themselves load in ``build()``.

    lerobot-prefpi-steer ... --preference.type=web                      # http://127.0.0.1:8765/
    lerobot-prefpi-steer ... --preference.type=web --preference.host=0.0.0.0 --preference.port=0
    lerobot-prefpi-steer ... --preference.type=terminal
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_prefpi.steering.preferences import PreferenceConfig, PreferenceSource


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
