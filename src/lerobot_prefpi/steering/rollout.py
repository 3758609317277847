"""Roll out N episodes of a policy on rollout targets, recording frames and per-episode metrics.

Episodes run ``len(targets)`` at a time in lockstep (one batched policy call per control step).
Each finished episode is written atomically to ``rollouts/ep_XXXX.npz`` + ``.json`` as soon as
its batch ends, so a killed run resumes without losing or duplicating episodes: episodes
already on disk are skipped, and episode ``i`` always uses env seed ``seed + i``. Batches are the
fixed blocks ``[jB, (j+1)B)``; torch's global generator (the policy's sampling noise) is seeded with
``seed + jB`` before each, so the same run with the same ``B`` rolls out the same episodes.

Past the first successful step (``info["is_success"]``) an episode goes on for
``post_success_steps`` more frames (the release and the retreat, as the demonstrations record
them), unless the target ends it first; its success and metrics are judged at the first success.
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from tqdm import tqdm

from lerobot_prefpi.io import atomic_write_json, atomic_write_npz, episode_json, episode_npz, render_npz

logger = logging.getLogger(__name__)


@dataclass
class EpisodeRecord:
    """One finished rollout.

    frames: LeRobot feature name -> (T, ...) array: ``observation.state`` (T, S) float32,
        ``observation.environment_state`` (T, E), ``observation.images.<cam>`` (T, H, W, 3)
        uint8, ``action`` (T, A) float32. Frame t holds the observation at t and the action
        taken from it.
    """

    episode: int
    seed: int
    frames: dict[str, np.ndarray]
    success: bool | None  # None: the target has no detector (a person marks it)
    metrics: dict[str, float]
    trajectory: dict[str, list]  # per-step info quantities for plots (the target's trajectory_keys)
    failure_reason: str = ""

    @property
    def length(self) -> int:
        return int(next(iter(self.frames.values())).shape[0])


def flatten_observation(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """Raw gym-convention obs of one env -> LeRobot feature names (images stay HWC uint8)."""
    out: dict[str, np.ndarray] = {}
    pixels = obs.get("pixels")
    if isinstance(pixels, dict):
        for cam, img in pixels.items():
            out[f"observation.images.{cam}"] = np.asarray(img)
    elif pixels is not None:
        out["observation.image"] = np.asarray(pixels)
    if "agent_pos" in obs:
        out["observation.state"] = np.asarray(obs["agent_pos"], dtype=np.float32)
    if "environment_state" in obs:
        out["observation.environment_state"] = np.asarray(obs["environment_state"], dtype=np.float32)
    return out


def stack_observations(observations: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack B raw gym observations (nested ``pixels`` dict kept) along a new batch axis."""
    first = observations[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        if isinstance(value, dict):
            out[key] = {k: np.stack([o[key][k] for o in observations]) for k in value}
        else:
            out[key] = np.stack([np.asarray(o[key]) for o in observations])
    return out


class PolicyRunner:
    """Batched raw observations -> actions through LeRobot's processors and a policy.

    Args:
        policy: a LeRobot policy (``select_action`` with internal action queues).
        preprocessor / postprocessor: the policy's LeRobot processor pipelines.
        task: the language prompt given to the policy (the *original* task; guidance builds
            the conditioned prompt itself).
    """

    def __init__(self, policy, preprocessor, postprocessor, task: str):
        self.policy, self.pre, self.post, self.task = policy, preprocessor, postprocessor, task

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def __call__(self, raw_batch: dict[str, Any]) -> np.ndarray:
        obs = preprocess_observation(raw_batch)
        batch_size = next(iter(obs.values())).shape[0]
        obs["task"] = [self.task] * batch_size
        action = self.post(self.policy.select_action(self.pre(obs)))
        return action.detach().to("cpu").numpy().astype(np.float32)  # (B, A)


def load_episode(rollout_dir: Path, episode: int) -> EpisodeRecord:
    npz_path, json_path = (episode_npz(rollout_dir, episode), episode_json(rollout_dir, episode))
    meta = json.loads(json_path.read_text())
    with np.load(npz_path) as data:
        frames = {k: data[k] for k in data.files}
    return EpisodeRecord(episode=episode, seed=meta["seed"], frames=frames, success=meta["success"],
                         metrics=meta["metrics"], trajectory=meta["trajectory"],
                         failure_reason=meta.get("failure_reason", ""))


def finished_episodes(rollout_dir: Path) -> list[int]:
    """Episodes completely and soundly on disk (the .json is written last, after the .npz).

    An episode whose files do not read back (edited, or damaged on disk) is moved to
    ``rollouts/damaged/`` — kept, never deleted — and counts as not finished, so it is rolled out
    again (same seed).
    """
    if not rollout_dir.is_dir():
        return []
    done = []
    for p in sorted(rollout_dir.glob("ep_*.json")):
        ep = int(p.stem.split("_")[1])
        npz = episode_npz(rollout_dir, ep)
        if not npz.is_file():
            continue
        problem = _unreadable(npz, p)
        if problem:
            damaged = rollout_dir / "damaged"
            damaged.mkdir(exist_ok=True)
            for f in (p, npz):
                os.replace(f, damaged / f.name)
            logger.warning("rollout %s is damaged (%s): moved to %s, it will be rolled out again", p.name, problem,
                           damaged)
            continue
        done.append(ep)
    return done


def _npz_lengths(path: Path) -> dict[str, int]:
    """Leading dimension of every array in an .npz, from the array headers (nothing else is read);
    checks the zip's CRCs on the way (``testzip``)."""
    out = {}
    with zipfile.ZipFile(path) as z:
        bad = z.testzip()
        if bad is not None:
            raise ValueError(f"corrupt member {bad}")
        for name in z.namelist():
            with z.open(name) as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, _ = read(f)
            out[name.removesuffix(".npy")] = int(shape[0]) if shape else 0
    return out


def _unreadable(npz: Path, meta: Path) -> str:
    """Why an episode's files do not read back ("" when they do)."""
    try:
        info = json.loads(meta.read_text())
        missing = [k for k in ("episode", "seed", "success", "metrics", "trajectory", "length") if k not in info]
        if missing:
            return f"{meta.name} lacks {missing}"
        lengths = _npz_lengths(npz)
    except Exception as e:  # any read error: a zip/JSON/array problem
        return f"{type(e).__name__}: {e}"
    if not lengths or set(lengths.values()) != {int(info["length"])}:
        return f"{npz.name} holds {lengths}, the record says {info['length']} frames"
    return ""


def _save_episode(rollout_dir: Path, rec: EpisodeRecord) -> None:
    npz_path, json_path = (episode_npz(rollout_dir, rec.episode), episode_json(rollout_dir, rec.episode))
    atomic_write_npz(npz_path, rec.frames)
    atomic_write_json(json_path, {
        "episode": rec.episode, "seed": rec.seed, "success": rec.success, "metrics": rec.metrics,
        "trajectory": rec.trajectory, "length": rec.length, "failure_reason": rec.failure_reason,
    })


def _trajectory(infos: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, list]:
    out: dict[str, list] = {}
    for key in keys:
        if all(key in i for i in infos):
            out[key] = [np.asarray(i[key]).tolist() for i in infos]
    return out


def rollout_episodes(
    targets: Sequence[Any],
    act: Callable[[dict[str, Any]], np.ndarray],
    n_episodes: int,
    rollout_dir: Path,
    *,
    seed: int,
    max_steps: int,
    reset_act: Callable[[], None] | None = None,
    progress: bool = True,
    desc: str = "rollouts",
    render: bool = False,
    post_success_steps: int = 0,
) -> list[EpisodeRecord]:
    """Roll out episodes ``0..n_episodes-1`` (skipping those already on disk); returns all of them.

    Args:
        targets: B rollout targets (``reset(seed) -> (obs, info)``, ``step(a) -> (obs, r, term, trunc, info)``,
            ``episode_metrics(infos)``, ``episode_success(infos)``).
        act: batched raw observation -> actions (B, A) (e.g. a :class:`PolicyRunner`).
        reset_act: called before each batch (clears the policy's action queues).
        max_steps: cap on control steps per episode (the target may end earlier).
        render: also record ``target.render()`` each step to :func:`~lerobot_prefpi.io.render_npz` (for people).
        post_success_steps: frames recorded past the first step whose info says ``is_success``
            (within ``max_steps``); success and metrics use the infos up to that step.
    """
    if post_success_steps < 0:
        raise ValueError(f"`post_success_steps` must be >= 0, got {post_success_steps}.")
    rollout_dir.mkdir(parents=True, exist_ok=True)
    for stale in rollout_dir.glob(".ep_*.tmp"):  # a write killed half-way: never read, now removed
        stale.unlink(missing_ok=True)
    done_before = set(finished_episodes(rollout_dir))
    bar = tqdm(total=n_episodes, initial=len(done_before & set(range(n_episodes))), desc=desc,
               disable=not progress, unit="ep")
    b = len(targets)
    # batches are fixed blocks of episodes [start, start + B), each with its own sampling seed, so
    # a run (or a resumed one) draws the same policy noise for the same episodes given the same B
    for start in range(0, n_episodes, b):
        chunk = [e for e in range(start, min(start + b, n_episodes)) if e not in done_before]
        if not chunk:
            continue
        active_targets = targets[: len(chunk)]
        if reset_act is not None:
            reset_act()
        torch.manual_seed(seed + start)  # the policy's sampling noise (torch's global generator)
        obs, infos = [], []
        for target, ep in zip(active_targets, chunk, strict=True):
            o, info = target.reset(seed=seed + ep)
            obs.append(o)
            infos.append([info])
        frames: list[list[dict[str, np.ndarray]]] = [[] for _ in chunk]
        rendered: list[list[dict[str, np.ndarray]]] = [[] for _ in chunk]
        done = [False] * len(chunk)
        judged = [0] * len(chunk)  # infos[: judged] decide success and metrics (0 = all of them)
        failure = [""] * len(chunk)
        for _ in range(max_steps):
            actions = act(stack_observations(obs))
            for j, target in enumerate(active_targets):
                if done[j]:
                    continue
                frames[j].append({**flatten_observation(obs[j]), "action": actions[j]})
                if render:
                    rendered[j].append(target.render_views())
                o, _, terminated, truncated, info = target.step(actions[j])
                obs[j] = o
                infos[j].append(info)
                failure[j] = str(info.get("failure_reason", "") or failure[j])
                done[j] = bool(terminated or truncated)
                if not judged[j] and info.get("is_success"):
                    judged[j] = len(infos[j])
                if judged[j] and len(infos[j]) - judged[j] >= post_success_steps:
                    done[j] = True
            if all(done):
                break
        for j, (target, ep) in enumerate(zip(active_targets, chunk, strict=True)):
            stacked = {k: np.stack([f[k] for f in frames[j]]) for k in frames[j][0]}
            scored = infos[j][: judged[j]] if judged[j] else infos[j]
            rec = EpisodeRecord(
                episode=ep, seed=seed + ep, frames=stacked, success=target.episode_success(scored),
                metrics=target.episode_metrics(scored), trajectory=_trajectory(infos[j], target.trajectory_keys),
                failure_reason="" if judged[j] else failure[j],
            )
            if render and rendered[j] and rendered[j][0]:
                atomic_write_npz(render_npz(rollout_dir, ep),
                                 {view: np.stack([f[view] for f in rendered[j]]) for view in rendered[j][0]})
            _save_episode(rollout_dir, rec)  # the .json last: it marks the episode complete
            bar.update(1)
    bar.close()
    return [load_episode(rollout_dir, e) for e in range(n_episodes)]
