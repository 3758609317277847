"""Which fine-tune each steering method runs: ``prefpi`` (the two branches), ``ifbc`` (behaviour cloning of
D+), ``dpo`` (Diffusion-DPO against the previous policy), on the iteration datasets the buffers name."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import torch

from lerobot_prefpi.memory_dataset import serve_from_memory
from lerobot_prefpi.steering.buffers import Buffers, EpisodeRef
from lerobot_prefpi.steering.train import (
    BranchedEpisodes,
    TrainResult,
    check_dataset_features,
    finetune,
    training_view,
)

if TYPE_CHECKING:
    from lerobot_prefpi.steering.config import SteerConfig


def finetune_method(method: str, policy, preprocessor, dataset_roots: dict[int, Path], buffers: Buffers,
                    cfg: SteerConfig, *, desc: str = "train", reference=None,
                    held_weights: dict[EpisodeRef, torch.Tensor] | None = None) -> TrainResult:
    """pi_{k+1} from pi_k (in place) by ``method``, on the iteration datasets at ``dataset_roots``.

    - ``prefpi``: uncond branch on D_acc, ``[cfg]`` branch on D+, mixed ``cfg.uncond_ratio`` : 1;
    - ``ifbc``: behaviour cloning of D+ alone, no condition (D_acc while D+ is empty);
    - ``dpo``: Diffusion-DPO of D+ against the negative FIFO (``steering/dpo.py``); like ifbc until
      both buffers hold episodes.

    ``reference``: the frozen starting policy for ``--train.reference_weight`` (every method: the baselines get
    the penalty PrefPI gets, on their own training frames).
    ``held_weights``: per episode, each frame's reference-penalty weight (``--train.reference_learned``).
    """
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    metas = {it: LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root) for it, root in dataset_roots.items()}
    for it, meta in metas.items():
        check_dataset_features(policy.config, meta.features, dataset_roots[it])
    delta = resolve_delta_timestamps(policy.config, metas[min(dataset_roots)])
    # camera-free iteration datasets are read in one pass and served from memory (the fine-tune draws ~2600 of
    # their items, ~6 ms each through LeRobot's __getitem__); with cameras, item by item, kept by BranchedEpisodes
    datasets = {it: serve_from_memory(LeRobotDataset(cfg.dataset.repo_id, root=root, delta_timestamps=delta),
                                      max_bytes=cfg.train.cache_mb * 2**20)
                for it, root in dataset_roots.items()}
    prefpi = method == "prefpi"
    episodes = BranchedEpisodes(datasets, policy.config.condition_token, cache_mb=cfg.train.cache_mb,
                                held_weights=held_weights if prefpi else None)
    with training_view(policy, cfg.train, desc) as model:
        return _finetune_method(method, model, preprocessor, episodes, buffers, cfg, desc, reference)


def _finetune_method(method, policy, preprocessor, episodes, buffers, cfg, desc, reference=None) -> TrainResult:
    if method == "dpo" and buffers.preferred and buffers.negative:
        from lerobot_prefpi.steering.dpo import dpo_finetune

        return dpo_finetune(policy, preprocessor, episodes, list(buffers.preferred), list(buffers.negative),
                            cfg.train, cfg.dpo, progress=cfg.progress, desc=desc, reference=reference)
    if method == "prefpi":
        uncond, cond = buffers.unconditional(cfg.uncond_window), list(buffers.preferred)
    else:
        uncond, cond = list(buffers.preferred) or buffers.accumulated, []
    return finetune(policy, preprocessor, episodes, uncond, cond, cfg.train, uncond_ratio=cfg.uncond_ratio,
                    mix=cfg.mix, progress=cfg.progress, desc=desc, reference=reference)
