"""PrefPI's data sets: D_acc (every successful rollout so far), the FIFO preferred buffer D+,
and the episode-level uncond : cond = 0.4 : 1 mix with frames uniform within an episode.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch


@dataclass(frozen=True, order=True)
class EpisodeRef:
    """One rollout: iteration ``k`` (``-1`` = the prior demonstrations), episode index in it."""

    iteration: int
    episode: int

    def to_json(self) -> list[int]:
        return [self.iteration, self.episode]

    @classmethod
    def from_json(cls, v: Sequence[int]) -> EpisodeRef:
        return cls(int(v[0]), int(v[1]))


@dataclass
class Buffers:
    """D_acc, the FIFO D+ (capacity ``preferred_size``) and, for the DPO baseline, a FIFO of the
    lowest-ranked rollouts (capacity ``negative_size``); serialisable for resume."""

    preferred_size: int  # --buffer_size
    negative_size: int  # --dpo.negative_buffer_size
    accumulated: list[EpisodeRef] = field(default_factory=list)
    preferred: deque[EpisodeRef] = field(default_factory=deque)
    negative: deque[EpisodeRef] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if self.preferred_size < 1:
            raise ValueError(f"`buffer_size` must be >= 1, got {self.preferred_size}.")
        if self.negative_size < 1:
            raise ValueError(f"`negative_buffer_size` must be >= 1, got {self.negative_size}.")
        self.preferred = deque(self.preferred, maxlen=self.preferred_size)
        self.negative = deque(self.negative, maxlen=self.negative_size)

    def add_iteration(self, successful: Iterable[EpisodeRef], preferred: Iterable[EpisodeRef],
                      negative: Iterable[EpisodeRef] = ()) -> None:
        """D_acc ∪= Success(D_k); D+ (and the negative FIFO) get the new ones appended, oldest
        evicted first."""
        known = set(self.accumulated)
        self.accumulated.extend(r for r in successful if r not in known)
        for fifo, new in ((self.preferred, preferred), (self.negative, negative)):
            for r in new:
                if r not in fifo:
                    fifo.append(r)

    def unconditional(self, window: int | None = None) -> list[EpisodeRef]:
        """The episodes the unconditional branch trains on: D_acc, or with ``window`` = N only its episodes
        from the newest N iterations D_acc holds (N = 1: the last policy's successful rollouts), in order."""
        if window is None:
            return list(self.accumulated)
        if window < 1:
            raise ValueError(f"`uncond_window` must be >= 1 (or None = all of D_acc), got {window}.")
        newest = set(sorted({r.iteration for r in self.accumulated})[-window:])
        return [r for r in self.accumulated if r.iteration in newest]

    def iterations(self) -> list[int]:
        """The iterations whose rollouts the buffers hold, in order."""
        return sorted({r.iteration for r in [*self.accumulated, *self.preferred, *self.negative]})

    def to_json(self) -> dict[str, Any]:
        return {
            "preferred_size": self.preferred_size,
            "accumulated": [r.to_json() for r in self.accumulated],
            "preferred": [r.to_json() for r in self.preferred],
            "negative_size": self.negative_size,
            "negative": [r.to_json() for r in self.negative],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Buffers:
        return cls(
            preferred_size=int(data["preferred_size"]),
            accumulated=[EpisodeRef.from_json(v) for v in data["accumulated"]],
            preferred=deque(EpisodeRef.from_json(v) for v in data["preferred"]),
            negative_size=int(data["negative_size"]),
            negative=deque(EpisodeRef.from_json(v) for v in data["negative"]),
        )


@dataclass(frozen=True)
class Draw:
    """One training sample's coordinates: which episode, which frame, which branch."""

    episode: EpisodeRef
    frame: int
    conditioned: bool


class BranchMixSampler(torch.utils.data.Sampler):
    """Infinite stream of :class:`Draw`: branch by episode-level ratio, then episode, then frame.

    ``mix="branch"``: P(uncond) = ratio / (1 + ratio) (ratio 0.4 → 0.2857) whatever the buffer
    sizes. ``mix="episode"``: every D_acc episode has weight ``ratio`` and every D+ episode weight
    1, so P(uncond) = ratio |D_acc| / (ratio |D_acc| + |D+|). Within a branch the episode is uniform
    over that branch's episodes, the frame uniform within the episode (so long and short episodes
    weigh the same). A branch with no episodes is skipped (the other one is used).

    Args:
        uncond: episodes of D_acc (trained with the original prompt).
        cond: episodes of D+ (trained with the ``[cfg]`` prompt).
        lengths: frames per episode.
        ratio: uncond : cond episode draw ratio (0.4 in the paper).
        mix: ``"branch"`` or ``"episode"`` (above).
    """

    def __init__(self, uncond: Sequence[EpisodeRef], cond: Sequence[EpisodeRef], lengths: dict[EpisodeRef, int],
                 ratio: float = 0.4, seed: int = 0, mix: str = "branch"):
        if ratio < 0:
            raise ValueError(f"`uncond_ratio` must be >= 0, got {ratio}.")
        if mix not in ("branch", "episode"):
            raise ValueError(f"`mix` must be 'branch' or 'episode', got {mix!r}.")
        if not uncond and not cond:
            raise ValueError("BranchMixSampler needs at least one episode (D_acc and D+ are both empty).")
        missing = [r for r in [*uncond, *cond] if lengths.get(r, 0) < 1]
        if missing:
            raise ValueError(f"episodes without frames: {missing[:5]}")
        self.uncond, self.cond, self.lengths = list(uncond), list(cond), lengths
        if not (uncond and cond):
            self.p_uncond = 1.0 if uncond else 0.0
        elif mix == "branch":
            self.p_uncond = ratio / (1.0 + ratio)
        else:
            self.p_uncond = ratio * len(uncond) / (ratio * len(uncond) + len(cond))
        self.rng = np.random.default_rng(seed)

    def __iter__(self) -> Iterator[Draw]:
        while True:
            cond = self.rng.random() >= self.p_uncond
            pool = self.cond if cond else self.uncond
            ep = pool[int(self.rng.integers(len(pool)))]
            yield Draw(ep, int(self.rng.integers(self.lengths[ep])), cond)

    def __len__(self) -> int:  # infinite; DataLoader only needs it for len(loader)
        return 2**31 - 1
