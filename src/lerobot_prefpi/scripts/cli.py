"""What every lerobot-prefpi CLI shares: a quiet start, one-line errors, and choices checked early.

- LeRobot warns on a CPU machine that no accelerator was found and that it switches a config's
  device ``None`` to ``cpu``, and logs that it imported this plugin: expected, and dropped from our
  CLIs' output. The SVT-AV1 encoder's info lines (camera videos) are silenced (``SVT_LOG=1``).
- A bad ``--x.type=`` value, a ``--policy.path`` that is no checkpoint, or any configuration error
  ends in one line on stderr (``<prog>: error: ...``) and exit code 2, not a traceback;
  ``PREFPI_DEBUG=1`` shows the traceback.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

# (message start) of LeRobot log records that say nothing a user of these CLIs can act on: the
# CPU-machine notices, and the plugin discovery reporting this very plugin
_EXPECTED_ON_CPU = ("No accelerated backend detected", "Device 'None' is not available",
                    "Imported third-party plugin: lerobot_policy_prefpi", "Using video codec:")


class _DropExpected(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(_EXPECTED_ON_CPU)


def init_quiet_logging() -> None:
    """LeRobot's ``init_logging``, without the CPU-machine notices (on every handler, LeRobot's too)."""
    import datasets
    from lerobot.utils.utils import init_logging

    init_logging()
    # LeRobot encodes camera frames with SVT-AV1, whose library prints ~40 "Svt[info]" lines per video it writes (a
    # camera dataset's every episode); errors only, unless the user set SVT_LOG
    os.environ.setdefault("SVT_LOG", "1")
    datasets.disable_progress_bars()  # LeRobot's dataset writes: one "Map" bar per episode otherwise
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL: "No OpenGL_accelerate module loaded"
    for handler in logging.getLogger().handlers:
        handler.addFilter(_DropExpected())
    if int(os.environ.get("RANK", "0")) > 0:  # another process of a multi-process run: warnings only
        logging.getLogger().setLevel(logging.WARNING)


def check_choices(argv: Sequence[str], choices: Mapping[str, Callable[[], Sequence[str]]], prog: str) -> None:
    """Exit with one line when ``--<flag>=<value>`` names no choice: ``choices[flag]()`` lists them."""
    for arg in argv:
        flag, eq, value = arg.partition("=")
        if not eq or flag.lstrip("-") not in choices:
            continue
        known = sorted(choices[flag.lstrip("-")]())
        if value not in known:
            fail(prog, f"{flag}={value!r} is not one of: {', '.join(known)}")


def check_policy_path(argv: Sequence[str], prog: str) -> None:
    """A ``--policy.path`` that is neither a checkpoint directory nor (online) a Hub repo id: one line."""
    for arg in argv:
        if not arg.startswith("--policy.path="):
            continue
        path = arg.split("=", 1)[1]
        local = Path(path).expanduser()
        if local.is_dir():
            if not (local / "config.json").is_file():
                fail(prog, f"--policy.path={path}: {local} has no config.json; give a checkpoint directory "
                           "(…/pretrained_model, as lerobot-train and lerobot-prefpi-steer write them)")
            return
        offline = os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes")
        looks_local = local.is_absolute() or path.startswith((".", "~")) or path.count("/") > 1 or offline
        if looks_local:
            fail(prog, f"--policy.path={path}: no checkpoint found at {local.resolve()}"
                       + (" (HF_HUB_OFFLINE is set, so Hub repo ids are not looked up)" if offline else
                          "; a Hub repo id (user/name) needs network"))


def fail(prog: str, message: str) -> None:
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def run(main: Callable[[], Any], prog: str) -> Any:
    """``main()``, with configuration errors as one line (``PREFPI_DEBUG=1``: the traceback)."""
    import errno

    from draccus.utils import DecodingError, ParsingError

    from lerobot_prefpi.steering.loop import PushError

    try:
        return main()
    except (ValueError, FileNotFoundError, FileExistsError, NotImplementedError, KeyError, ParsingError,
            DecodingError, PushError) as e:
        if os.environ.get("PREFPI_DEBUG"):
            raise
        fail(prog, _innermost(e))
    except OSError as e:
        if os.environ.get("PREFPI_DEBUG") or e.errno != errno.ENOSPC:
            raise
        fail(prog, f"no space left on device{f' writing {e.filename}' if e.filename else ''}. What was written "
                   "before is intact (every file is replaced atomically); free space, then rerun the same command "
                   "with --resume=true.")


def _innermost(e: BaseException) -> str:
    """The message of the error a user can act on: draccus wraps config errors in its own."""
    seen = e
    while seen.__cause__ is not None or (seen.__context__ is not None and not seen.__suppress_context__):
        nxt = seen.__cause__ or seen.__context__
        if not isinstance(nxt, (ValueError, FileNotFoundError, FileExistsError, KeyError, NotImplementedError)):
            break
        seen = nxt
    text = str(seen.args[0]) if isinstance(seen, KeyError) and seen.args else str(seen)
    return " ".join(text.split())
