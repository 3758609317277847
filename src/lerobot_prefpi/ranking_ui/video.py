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
        with np.load(render) as data:  # "frames": a target's render(); else one array per named view
            for key in data.files:
                out["render" if key == "frames" else key] = (render, key)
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


def encode_mp4(frames: np.ndarray, path: Path, fps: int = 10) -> Path:
    """Write (T, H, W, 3) uint8 frames as an H.264/yuv420p MP4 that a browser can start playing
    before it has the whole file; atomic.

    LeRobot's ``write_video`` encodes the (upscaled, even-sized) frames; the file is then remuxed
    with ``movflags=+faststart`` (the index moved to the front; no re-encode).
    """
    import av
    from lerobot.utils.io_utils import write_video

    frames = _even_upscaled(np.asarray(frames))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.stem}.") as tmp:
        raw, fast = Path(tmp) / "raw.mp4", Path(tmp) / "fast.mp4"
        write_video(raw, list(frames), fps=int(fps))
        with av.open(str(raw)) as src, av.open(str(fast), mode="w", format="mp4",
                                               options={"movflags": "+faststart"}) as dst:
            stream = dst.add_stream_from_template(src.streams.video[0])
            for packet in src.demux(src.streams.video[0]):
                if packet.dts is not None:
                    packet.stream = stream
                    dst.mux(packet)
        os.replace(fast, path)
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
