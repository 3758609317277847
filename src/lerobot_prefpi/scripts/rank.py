"""`lerobot-prefpi-rank DIR`: serve the ranking page for one iteration directory on its own.

For ranking on another machine than the driver's (the laptop next to the robot), or after the
driver was stopped while it waited. The accepted ranking goes to ``DIR/ranking.pending.json``
(atomically), which ``--preference.type=web``/``terminal`` pick up on ``--resume=true`` without
asking again, and which ``--preference.type=file --preference.path='{iteration_dir}/ranking.pending.json'``
reads (with ``--preference.wait_s`` it waits for it).

Examples:

    lerobot-prefpi-rank outputs/steer/iter_002                  # http://127.0.0.1:8765/
    lerobot-prefpi-rank outputs/steer                           # the iteration waiting for a ranking
    lerobot-prefpi-rank outputs/steer/iter_000 --port=0 --top_fraction=0.3 --output=rankings/iter_000.json
    lerobot-prefpi-rank outputs/steer/iter_000 --host=0.0.0.0   # reachable from other machines
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.common import DEFAULT_TOP_FRACTION


def resolve_iteration_dir(path: Path) -> tuple[Path, int]:
    """An ``iter_KKK`` directory as given, or the first unranked one of a steering run's output_dir."""
    path = Path(path)
    if (path / "rollouts").is_dir():
        m = re.search(r"iter_(\d+)$", path.resolve().name)
        return path, int(m.group(1)) if m else 0
    candidates = sorted(p for p in path.glob("iter_[0-9]*") if (p / "rollouts").is_dir())
    for p in candidates:
        if not (p / "ranking.json").is_file() and not core.pending_path(p).is_file():
            return p, int(p.name.split("_")[1])
    raise FileNotFoundError(
        f"{path} is neither an iteration directory (with rollouts/) nor a steering run with an unranked iteration "
        f"(found {[p.name for p in candidates] or 'no iter_* with rollouts'}).")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="lerobot-prefpi-rank", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("dir", type=Path, help="iteration directory (output_dir/iter_KKK) or a steering run's output_dir")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (0: a free one)")
    p.add_argument("--top_fraction", type=float, default=DEFAULT_TOP_FRACTION,
                   help="the driver's --top_fraction (how many the person picks)")
    p.add_argument("--iteration", type=int, default=None, help="iteration number (default: from the dir name)")
    p.add_argument("--fps", type=int, default=10, help="video playback rate")
    p.add_argument("--timeout_s", type=float, default=0.0, help="give up after this long (0: wait forever)")
    p.add_argument("--output", type=Path, default=None, help="also write the ranking here (JSON)")
    p.add_argument("--open_browser", action="store_true", help="open the page in this machine's browser")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from lerobot_prefpi.scripts import cli

    cli.init_quiet_logging()
    args = parse_args(argv)
    from lerobot_prefpi.io import atomic_write_json
    from lerobot_prefpi.ranking_ui.episodes import read_rollouts
    from lerobot_prefpi.ranking_ui.web import WebSource

    try:
        iteration_dir, iteration = resolve_iteration_dir(args.dir)
    except FileNotFoundError as e:
        print(f"lerobot-prefpi-rank: {e}", file=sys.stderr)
        return 2
    if args.iteration is not None:
        iteration = args.iteration
    for done in (iteration_dir / "ranking.json", core.pending_path(iteration_dir)):
        if done.is_file():
            print(f"lerobot-prefpi-rank: {iteration_dir} is already ranked ({done}); the driver will not ask again. "
                  "Remove that file first to rank it anew (before the driver's select phase).", file=sys.stderr)
            return 2
    infos = read_rollouts(iteration_dir)
    if not infos:
        print(f"lerobot-prefpi-rank: {iteration_dir}/rollouts holds no finished episode yet.", file=sys.stderr)
        return 2
    from lerobot_prefpi.ranking_ui.video import views_in

    if not any(views_in(iteration_dir / "rollouts", r.episode) for r in infos):
        print(f"lerobot-prefpi-rank: the rollouts in {iteration_dir} have no frames to watch (state observations, "
              "ranked by a scorer); steer with --record_video=true to watch them here.",
              file=sys.stderr)
    source = WebSource(host=args.host, port=args.port, timeout_s=args.timeout_s, fps=args.fps,
                       open_browser=args.open_browser, top_fraction=args.top_fraction)
    try:
        session = source.show(iteration, infos, iteration_dir, {r.episode: r.success for r in infos})
        print(f"rank iteration {iteration} ({len(infos)} rollouts) at {source.url}", flush=True)
        if args.open_browser:
            import webbrowser

            webbrowser.open(source.url)
        ranking = source.server.wait(session, args.timeout_s)
    except KeyboardInterrupt:
        print(f"\nstopped; the draft is kept in {core.draft_path(iteration_dir)}.", file=sys.stderr)
        return 130
    except TimeoutError as e:
        print(f"lerobot-prefpi-rank: {e}", file=sys.stderr)
        return 3
    finally:
        source.close()
    if args.output is not None:
        atomic_write_json(args.output, {**ranking.to_json(), "iteration": iteration})
    print(f"saved {core.pending_path(iteration_dir)}" + (f" and {args.output}" if args.output else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
