"""An iteration's rollouts -> a LeRobot v3 dataset with per-episode PrefPI columns -> the Hub.

Per-episode columns (in ``meta/episodes/*.parquet``; they survive LeRobot loading and
``episode_filter``): ``prefpi/iteration``, ``prefpi/score``, ``prefpi/rank`` (0 = most
preferred), ``prefpi/preferred`` (selected into D+), ``prefpi/success``, and every episode metric
as ``prefpi/<metric>`` (``prefpi/max_height_grasped`` ...).

Hub layout: one repo for the whole run, **one branch per iteration** (``iter_000``,
``iter_001``...). Read an iteration back with
``LeRobotDataset(repo_id, revision="iter_001")``.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_prefpi.io import atomic_replace_dir, write_episode_columns
from lerobot_prefpi.steering.rollout import EpisodeRecord

logger = logging.getLogger(__name__)

def branch_name(iteration: int) -> str:
    return f"iter_{iteration:03d}"


def dataset_features(record: EpisodeRecord, use_videos: bool = True) -> dict[str, dict]:
    """LeRobot feature spec from one recorded episode's frames."""
    feats: dict[str, dict] = {}
    for key, arr in record.frames.items():
        if key.startswith("observation.image"):
            h, w, c = arr.shape[1:]
            feats[key] = {"dtype": "video" if use_videos else "image", "shape": (h, w, c),
                          "names": ["height", "width", "channels"]}
        else:
            feats[key] = {"dtype": "float32", "shape": tuple(arr.shape[1:]), "names": None}
    return feats


def episode_rows(records: Sequence[EpisodeRecord], iteration: int, ranking, preferred: Sequence[int],
                 success: dict[int, bool]) -> dict[int, dict[str, Any]]:
    ranks = ranking.rank_of()
    chosen = set(preferred)
    rows = {}
    for rec in records:
        row: dict[str, Any] = {
            "iteration": iteration,
            "score": float(ranking.scores.get(rec.episode, np.nan)),
            "rank": int(ranks[rec.episode]),
            "preferred": rec.episode in chosen,
            "success": bool(success[rec.episode]),
            "seed": rec.seed,
        }
        row.update({k: float(v) for k, v in rec.metrics.items() if k not in row})
        rows[rec.episode] = row
    return rows


def write_iteration_dataset(
    records: Sequence[EpisodeRecord],
    root: Path,
    *,
    repo_id: str,
    task: str,
    fps: int,
    rows: dict[int, dict[str, Any]],
    robot_type: str | None = None,
    use_videos: bool = True,
):
    """Write ``records`` (episode i -> dataset episode i) as a LeRobot dataset at ``root``.

    Written to a sibling temp dir and moved into place, so ``root`` is complete or absent.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    tmp = root.with_name(f".{root.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    feats = dataset_features(records[0], use_videos)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=feats, root=tmp, robot_type=robot_type,
                               use_videos=use_videos)
    for rec in sorted(records, key=lambda r: r.episode):
        for t in range(rec.length):
            ds.add_frame({**{k: rec.frames[k][t] for k in feats}, "task": task})
        ds.save_episode()
    ds.finalize()
    write_episode_columns(tmp, rows)
    atomic_replace_dir(tmp, root)
    return LeRobotDataset(repo_id, root=root)


def push_iteration(root: Path, repo_id: str, iteration: int, private: bool | None = None) -> str:
    """Push an iteration's dataset to ``repo_id`` on branch ``iter_KKK``; returns the branch."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    branch = branch_name(iteration)

    def push() -> None:
        ds = LeRobotDataset(repo_id, root=root)
        # A loaded dataset pins revision "v3.0" (the codebase tag), which a fresh repo lacks; push_to_hub
        # would branch from it. Branch from the repo's current head instead (the previous push).
        ds.revision = None
        ds.push_to_hub(branch=branch, private=private, tags=["lerobot-prefpi", "prefpi-rollouts"])

    with_hub_retries(push, what=f"push of {root} to {repo_id}@{branch}")
    return branch


HUB_RETRY_DELAYS_S = (2.0, 8.0, 30.0)  # waits before the 2nd, 3rd, 4th try (a 429's Retry-After wins)


def with_hub_retries(fn, *, what: str, delays_s: tuple[float, ...] | None = None):
    """``fn()``, tried again after a transient Hub failure: HTTP 429 (after its ``Retry-After``), 5xx,
    or a dropped / refused / timed-out connection. huggingface_hub does not retry a failed commit
    itself (measured against the loopback Hub: one 500, 429 or dropped connection fails the push).
    A push repeated after a commit that did land only commits the same files again."""
    import time

    import httpx
    from huggingface_hub.errors import HfHubHTTPError

    delays_s = HUB_RETRY_DELAYS_S if delays_s is None else delays_s
    for attempt in range(len(delays_s) + 1):
        try:
            return fn()
        except (HfHubHTTPError, httpx.TransportError) as e:
            response = getattr(e, "response", None)
            status = getattr(response, "status_code", None)
            transient = status is None or status == 429 or status >= 500
            if not transient or attempt == len(delays_s):
                raise
            delay = delays_s[attempt]
            retry_after = response.headers.get("Retry-After") if response is not None else None
            if status == 429 and retry_after and retry_after.strip().isdigit():
                delay = float(retry_after)
            logger.warning("%s: %s (try %d of %d); trying again in %.0f s", what, f"HTTP {status}" if status else
                           type(e).__name__, attempt + 1, len(delays_s) + 1, delay)
            time.sleep(delay)
