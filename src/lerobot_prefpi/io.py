"""Files on disk: atomic writes (a crash leaves either the old file or the new one, never a torn
one) and where a steering run's rollouts lie. A torch-free leaf: the driver, the ranking page and
the demo recorder all use it.

Rollouts: ``iter_KKK/rollouts/ep_XXXX.npz`` (feature arrays), ``ep_XXXX.json`` (episode, seed,
success, metrics, length; written last, so it marks the episode complete), ``ep_XXXX.render.npz``
(what people watch: one array per view the target names, e.g. ``side`` and ``agentview`` for the
WidowX sim, or ``frames`` for a target's ``render()``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _atomic(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename is None:
            e.filename = str(path)  # name the file an ENOSPC / EIO was writing
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    _atomic(path, lambda f: f.write(json.dumps(data, indent=2, sort_keys=False).encode()))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    _atomic(path, lambda f: f.write(data))


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    _atomic(path, lambda f: np.savez(f, **arrays))


def read_json(path: Path, default: Any = None) -> Any:
    """The JSON in ``path``; ``default`` when there is no such file; a clear error when it is damaged."""
    path = Path(path)
    if not path.is_file():
        return default
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(
            f"{path} is damaged: not valid JSON ({e}). lerobot-prefpi replaces its files atomically, so it was "
            "edited or the disk lost it; restore or fix it (deleting it redoes the phase that wrote it)."
        ) from None


def atomic_replace_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Move a fully written ``tmp_dir`` to ``final_dir`` (replacing an old one)."""
    final_dir = Path(final_dir)
    if final_dir.exists():
        trash = final_dir.with_name(f".{final_dir.name}.old")
        shutil.rmtree(trash, ignore_errors=True)
        os.replace(final_dir, trash)
        os.replace(tmp_dir, final_dir)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp_dir, final_dir)


def episode_npz(rollout_dir: Path, episode: int) -> Path:
    return Path(rollout_dir) / f"ep_{episode:04d}.npz"


def episode_json(rollout_dir: Path, episode: int) -> Path:
    return Path(rollout_dir) / f"ep_{episode:04d}.json"


def render_npz(rollout_dir: Path, episode: int) -> Path:
    return Path(rollout_dir) / f"ep_{episode:04d}.render.npz"


EPISODE_COLUMN_PREFIX = "prefpi/"


def write_episode_columns(dataset_root: Path, rows: dict[int, dict[str, Any]]) -> None:
    """Add ``prefpi/<name>`` columns, one value per episode, to a LeRobot dataset's
    ``meta/episodes/*.parquet`` (extra columns survive LeRobot loading and ``episode_filter``)."""
    import pandas as pd

    names = sorted({k for row in rows.values() for k in row})
    for path in sorted((Path(dataset_root) / "meta" / "episodes").rglob("*.parquet")):
        df = pd.read_parquet(path)
        for name in names:
            df[EPISODE_COLUMN_PREFIX + name] = [rows[int(i)].get(name) for i in df["episode_index"]]
        df.to_parquet(path, index=False)
