"""``TerminalSource``: rank an iteration's rollouts from the keyboard (machines without a browser).

It lists the rollouts with their video files (MP4s it encodes, to open in any player) and
metrics, then reads commands, one per line (several on a line separated by ``;``)::

    pick 3 1        the preferred rollouts, most preferred first (exactly the count shown)
    3 1 0 2         a full ranking, best first (every episode once)
    fail 2 5        mark rollouts failed      ok 4     mark one succeeded      unmark 4
    list            show the table again      help     this text

Bad input is explained and asked again; the accepted ranking is confirmed, then saved
atomically (``ranking.pending.json``) before :meth:`TerminalSource.rank` returns.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from lerobot_prefpi.ranking import Ranking, RolloutSummary, effective_success, select_top_successful
from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.common import resolve_top_fraction, rollout_infos
from lerobot_prefpi.ranking_ui.episodes import RolloutInfo

HELP = """commands (several on one line: separate with ';'):
  pick 3 1       the preferred rollouts, most preferred first (exactly {need} now)
  3 1 0 2        a full ranking of all {n} rollouts, best first
  fail 2 5       mark rollouts failed;  ok 4: mark succeeded;  unmark 4: back to the detector's verdict
  list           show the rollouts again;  help: this text"""


class TerminalSource:
    """Reads a ranking or a selection from ``input_stream`` (default: stdin), writes to ``output_stream``.

    Args:
        fps: frame rate of the encoded MP4s.
        videos: encode MP4s of every view and list their paths.
        show_metrics: list the scripted metrics (off: rank by watching only).
        confirm: ask "submit? [Y/n]" before accepting.
        top_fraction: the driver's selection fraction (the count shown); the driver sets it.
    """

    name = "terminal"
    wants_video = True

    def __init__(self, input_stream: TextIO | None = None, output_stream: TextIO | None = None, fps: int = 10,
                 videos: bool = True, show_metrics: bool = True, confirm: bool = True,
                 top_fraction: float | None = None):
        self.input_stream, self.output_stream = input_stream, output_stream
        self.fps, self.videos, self.show_metrics, self.confirm = fps, videos, show_metrics, confirm
        self.top_fraction = top_fraction

    # ---- io --------------------------------------------------------------------------------

    def _print(self, *lines: str) -> None:
        out = self.output_stream or sys.stdout
        for line in lines:
            out.write(line + "\n")
        out.flush()

    def _read(self, prompt: str) -> str:
        out = self.output_stream or sys.stdout
        out.write(prompt)
        out.flush()
        line = (self.input_stream or sys.stdin).readline()
        if line == "":
            raise EOFError("the terminal preference source reached the end of its input before a ranking was "
                           "entered; run the driver in an interactive terminal, or use --preference.type=web/file.")
        return line.strip()

    # ---- rank ------------------------------------------------------------------------------

    def rank(self, iteration: int, rollouts: Sequence[RolloutSummary], iteration_dir: Path) -> Ranking:
        iteration_dir = Path(iteration_dir)
        episodes = [r.episode for r in rollouts]
        earlier = core.read_pending(iteration_dir, iteration, episodes)
        if earlier is not None:
            self._print(f"iteration {iteration}: using the ranking already submitted "
                        f"({core.pending_path(iteration_dir)})")
            return earlier
        fraction = resolve_top_fraction(self)
        infos = rollout_infos(rollouts, iteration_dir)
        if self.videos:
            self._encode(infos, iteration_dir)
        success = {r.episode: bool(r.success) for r in rollouts}
        marks: dict[int, bool] = {}
        self._table(iteration, infos, success, marks, fraction)
        self._print(HELP.format(need=core.needed_count(success, marks, fraction), n=len(episodes)))
        while True:
            line = self._read(f"iteration {iteration}> ")
            try:
                ranking = self._apply(line, infos, success, marks, fraction, iteration)
            except core.SubmissionError as e:
                self._print(f"  not accepted: {e}")
                continue
            if ranking is None:
                continue
            preferred = select_top_successful(ranking, success, fraction)
            self._print(f"  order (best first): {' '.join(map(str, ranking.order))}",
                        f"  the driver will prefer: {preferred or 'none (no successful rollout)'}",
                        *( [f"  success marks: {ranking.success_overrides}"] if ranking.success_overrides else []))
            if self.confirm and self._read("  submit? [Y/n] ").lower() not in ("", "y", "yes"):
                self._print("  not submitted; enter it again.")
                continue
            path = core.write_pending(iteration_dir, iteration, ranking)
            self._print(f"  saved {path}")
            return ranking

    def _apply(self, line: str, infos: list[RolloutInfo], success: dict[int, bool], marks: dict[int, bool],
               fraction: float, iteration: int) -> Ranking | None:
        """Run the commands on one line; returns a Ranking once one is entered (marks are applied first)."""
        ranking_cmd = None
        for cmd in [c.strip() for c in line.split(";") if c.strip()]:
            word, _, rest = cmd.partition(" ")
            word = word.lower()
            if word in ("help", "?", "h"):
                self._print(HELP.format(need=core.needed_count(success, marks, fraction), n=len(infos)))
            elif word in ("list", "ls", "show"):
                self._table(iteration, infos, success, marks, fraction)
            elif word in ("fail", "ok", "success", "unmark"):
                eps = _numbers(rest, word)
                core.parse_overrides({e: True for e in eps}, list(success))  # unknown episodes -> error
                for e in eps:
                    if word == "unmark":
                        marks.pop(e, None)
                    else:
                        marks[e] = word != "fail"
                need = core.needed_count(success, marks, fraction)
                n_ok = sum(effective_success(success, marks).values())
                self._print(f"  {n_ok} successful now: pick {need}.")
            elif word == "pick":
                ranking_cmd = ("pick", _numbers(rest, "pick"))
            elif word == "order":
                ranking_cmd = ("order", _numbers(rest, "order"))
            elif re.fullmatch(r"[\d\s,]+", cmd):
                ranking_cmd = ("order", _numbers(cmd, "a ranking"))
            else:
                raise core.SubmissionError(f"unknown command {word!r}; type 'help'.")
        if ranking_cmd is None:
            return None
        mode, eps = ranking_cmd
        if mode == "pick":
            return core.ranking_from_pick(eps, success, marks, fraction, source=self.name)
        need = core.needed_count(success, marks, fraction)
        try:
            return core.ranking_from_order(eps, success, marks, source=self.name)
        except core.SubmissionError as e:
            if len(eps) == need and len(eps) < len(infos):
                hint = f"To pick the preferred subset instead, type: pick {' '.join(map(str, eps))}"
                raise core.SubmissionError(f"{e} {hint}") from None
            raise

    def _encode(self, infos: list[RolloutInfo], iteration_dir: Path) -> None:
        from lerobot_prefpi.ranking_ui.video import encode_episode_videos

        out = self.output_stream or sys.stdout
        tty = bool(getattr(out, "isatty", lambda: False)())
        for i, r in enumerate(infos):
            if tty:
                out.write(f"\rencoding videos {i + 1}/{len(infos)}")
                out.flush()
            r.videos = encode_episode_videos(iteration_dir, r.episode, fps=self.fps)
        n = sum(len(r.videos) for r in infos)
        out.write(("\n" if tty else "") + f"{n} videos in {Path(iteration_dir) / 'videos'} (open them in any player)\n")

    def _table(self, iteration: int, infos: list[RolloutInfo], success: dict[int, bool], marks: dict[int, bool],
               fraction: float) -> None:
        need = core.needed_count(success, marks, fraction)
        n_ok = sum(effective_success(success, marks).values())
        keys = sorted({k for r in infos for k in r.metrics}) if self.show_metrics else []
        self._print(f"iteration {iteration}: {len(infos)} rollouts, {n_ok} successful; the driver uses the top "
                    f"{fraction:g} of the successful = {need}.")
        widths = [max(len(k), 9) for k in keys]
        head = f"{'ep':>4}  {'success':<14}{'steps':>6}  " + "  ".join(f"{k:>{w}}" for k, w in zip(keys, widths))
        self._print(head)
        for r in infos:
            verdict = "yes" if success[r.episode] else ("no" if r.detected is not None else "no detector")
            if r.episode in marks:
                verdict = ("yes" if marks[r.episode] else "no") + " (marked)"
            row = f"{r.episode:>4}  {verdict:<14}{r.length:>6}  " + "  ".join(
                f"{r.metrics.get(k, float('nan')):>{w}.4g}" for k, w in zip(keys, widths))
            self._print(row)
            for view, path in r.videos.items():
                self._print(f"        {view}: {path}")


def _numbers(text: str, what: str) -> list[int]:
    parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
    if not parts and what not in ("pick",):
        raise core.SubmissionError(f"{what}: give episode numbers, e.g. '{what} 3 1'.")
    try:
        return [int(p) for p in parts]
    except ValueError:
        raise core.SubmissionError(f"{what}: episode numbers must be integers, got {text.strip()!r}.") from None
