"""Rollout frames -> MP4 files a browser plays (H.264, yuv420p, moov atom first).

PyAV is imported here only, when a video is encoded (``import lerobot_prefpi`` stays cheap).
Frames come from an iteration's ``rollouts/``: every camera the policy saw
(``observation.images.<cam>`` in ``ep_XXXX.npz``) and the recorded ``target.render()`` frames
(``ep_XXXX.render.npz``, key ``frames``). Videos go to ``iter_KKK/videos/ep_XXXX.<view>.mp4``
and are re-encoded only when their source is newer.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lerobot_prefpi.io import episode_npz, render_npz

logger = logging.getLogger(__name__)

MIN_SIDE_PX = 160  # tiny sim frames (64-128 px) are upscaled (nearest) so a person can see them
IMAGE_PREFIX = "observation.images."


def video_dir(iteration_dir: Path) -> Path:
    return Path(iteration_dir) / "videos"


def video_path(iteration_dir: Path, episode: int, view: str) -> Path:
    return video_dir(iteration_dir) / f"ep_{episode:04d}.{view}.mp4"


def views_in(rollout_dir: Path, episode: int) -> dict[str, tuple[Path, str]]:
    """view name -> (npz file, array key) for every watchable frame stream of an episode."""
    out: dict[str, tuple[Path, str]] = {}
    npz = episode_npz(rollout_dir, episode)
    if npz.is_file():
        with np.load(npz) as data:  # lists the keys only; arrays are read lazily
            for key in data.files:
                if key.startswith(IMAGE_PREFIX):
                    out[key[len(IMAGE_PREFIX):]] = (npz, key)
                elif key == "observation.image":
                    out["image"] = (npz, key)
    render = render_npz(rollout_dir, episode)
    if render.is_file():
        out["render"] = (render, "frames")
    return out


def _even_upscaled(frames: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 -> integer-upscaled to >= MIN_SIDE_PX, padded to even H and W (yuv420p)."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"video frames must be (T, H, W, 3) uint8, got shape {frames.shape}.")
    scale = max(1, math.ceil(MIN_SIDE_PX / max(1, min(frames.shape[1], frames.shape[2]))))
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frames.astype(np.uint8, copy=False))


def encode_mp4(frames: np.ndarray, path: Path, fps: int = 10, crf: int = 23) -> Path:
    """Write (T, H, W, 3) uint8 frames as an H.264/yuv420p MP4 with faststart; atomic."""
    try:
        import av
    except ImportError as e:  # pragma: no cover - av comes with LeRobot
        raise ImportError("encoding rollout videos needs PyAV: pip install av") from e
    frames = _even_upscaled(np.asarray(frames))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        with av.open(tmp, mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = container.add_stream("libx264", rate=int(fps))
            stream.width, stream.height = frames.shape[2], frames.shape[1]
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(crf), "preset": "veryfast", "tune": "animation"}
            for img in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def encode_episode_videos(iteration_dir: Path, episode: int, fps: int = 10) -> dict[str, Path]:
    """Encode (or reuse up-to-date) MP4s for every view of one episode; view -> path."""
    iteration_dir = Path(iteration_dir)
    out = {}
    for view, (src, key) in views_in(iteration_dir / "rollouts", episode).items():
        dst = video_path(iteration_dir, episode, view)
        if not dst.is_file() or dst.stat().st_mtime < src.stat().st_mtime:
            with np.load(src) as data:
                frames = data[key]
            encode_mp4(frames, dst, fps=fps)
        out[view] = dst
    return out


def encode_iteration_videos(iteration_dir: Path, episodes: Sequence[int], fps: int = 10,
                            progress: Callable[[int, int], None] | None = None) -> dict[int, dict[str, Path]]:
    """MP4s for all episodes of an iteration: episode -> view -> path. ``progress(done, total)``."""
    videos = {}
    for i, ep in enumerate(episodes):
        videos[ep] = encode_episode_videos(iteration_dir, ep, fps=fps)
        if progress is not None:
            progress(i + 1, len(episodes))
    return videos
