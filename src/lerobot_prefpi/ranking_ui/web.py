"""``WebSource``: a person ranks an iteration's rollouts on a local web page.

The page shows every rollout as video (each camera the policy saw, and the recorded
``target.render()`` frames), its episode number and success flag, and — hidden by default, to
avoid anchoring — the scripted metrics. The person picks the preferred rollouts (exactly the
count the driver will select) or orders all of them, can mark a rollout failed or succeeded,
and submits. :meth:`WebSource.rank` blocks until then.
"""

from __future__ import annotations

import logging
import sys
import webbrowser
from collections.abc import Sequence
from pathlib import Path

from lerobot_prefpi.ranking import Ranking, RolloutSummary
from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.common import resolve_top_fraction, rollout_infos
from lerobot_prefpi.ranking_ui.episodes import RolloutInfo
from lerobot_prefpi.ranking_ui.server import RankingServer, RankingSession

logger = logging.getLogger(__name__)


class WebSource:
    """Serves the ranking page from construction on (so a busy port fails before any rollout).

    Args:
        host: interface to listen on; ``127.0.0.1`` (default) is this machine only.
        port: TCP port; 0 picks a free one. The URL is printed.
        timeout_s: how long :meth:`rank` waits for a submission (0: no limit).
        fps: playback rate of the videos (the target's control rate).
        open_browser: open the page in this machine's browser when an iteration is ready.
        top_fraction: the driver's selection fraction (the count shown); the driver sets it.
    """

    name = "web"
    wants_video = True  # the driver records target.render() frames for the page

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, timeout_s: float = 0.0, fps: int = 10,
                 open_browser: bool = False, top_fraction: float | None = None):
        self.timeout_s, self.fps, self.open_browser, self.top_fraction = timeout_s, fps, open_browser, top_fraction
        self.server = RankingServer(host, port)
        if not self.server.loopback_only:
            logger.warning("the ranking page listens on %s: anyone who can reach this machine can submit rankings.",
                           host)
        _say(f"ranking page: {self.server.url} (each iteration's rollouts show there when they are ready)")

    @property
    def url(self) -> str:
        return self.server.url

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking:
        iteration_dir = Path(iteration_dir)
        earlier = core.read_pending(iteration_dir, iteration, [r.episode for r in rollouts])
        if earlier is not None:
            _say(f"iteration {iteration}: using the ranking already submitted ({core.pending_path(iteration_dir)})")
            return earlier
        session = self.show(iteration, rollout_infos(rollouts, iteration_dir), iteration_dir,
                            {r.episode: bool(r.success) for r in rollouts})
        _say(f"iteration {iteration}: rank its {len(rollouts)} rollouts at {self.server.url} — the driver waits")
        if self.open_browser:
            webbrowser.open(self.server.url)
        return self.server.wait(session, self.timeout_s)

    def show(self, iteration: int, infos: list[RolloutInfo], iteration_dir: Path,
             success: dict[int, bool]) -> RankingSession:
        """Put an iteration on the page without waiting (:meth:`rank` and ``lerobot-prefpi-rank``)."""
        session = RankingSession(iteration=iteration, iteration_dir=Path(iteration_dir), rollouts=infos,
                                 success=success, top_fraction=resolve_top_fraction(self), source=self.name)
        return self.server.show(session, fps=self.fps)

    def close(self) -> None:
        self.server.close()


def _say(msg: str) -> None:
    logger.info(msg)
    if not logging.getLogger().isEnabledFor(logging.INFO):
        print(msg, file=sys.stderr, flush=True)
