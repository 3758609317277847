"""`lerobot-prefpi-train`: LeRobot's ``lerobot-train``, with a camera-free dataset served from memory.

    lerobot-prefpi-train --config_path=examples/configs/widowx_base.yaml --dataset.root=outputs/widowx_height/demos \
        --output_dir=outputs/widowx_height/base

The same command line, configuration, checkpoints, logs and resume as ``lerobot-train`` (it runs LeRobot's own
``lerobot.scripts.lerobot_train.main``). One thing differs: a dataset without cameras is read item by item once,
with LeRobot's own ``__getitem__``, and its items are then served from memory (``lerobot_prefpi/memory_dataset.py``),
so the data loader no longer costs more than the policy's update. A dataset with cameras, or one larger than
``PREFPI_MEMORY_DATASET_MB`` (default 2048) MiB of item tensors, is left as LeRobot builds it; the log says which.
"""

from __future__ import annotations

import os

from lerobot_prefpi.memory_dataset import DEFAULT_MAX_BYTES, serve_from_memory


def _max_bytes() -> int:
    raw = os.environ.get("PREFPI_MEMORY_DATASET_MB")
    if raw is None:
        return DEFAULT_MAX_BYTES
    try:
        mb = float(raw)
    except ValueError:
        mb = -1.0
    if not mb >= 0:
        raise SystemExit(f"lerobot-prefpi-train: error: PREFPI_MEMORY_DATASET_MB must be a number of MiB >= 0 "
                         f"(0 = never serve from memory), got {raw!r}")
    return int(mb * 2**20)


def in_memory_datasets(make_train_eval_datasets, max_bytes: int):
    """``make_train_eval_datasets`` (LeRobot's factory: cfg -> (train, eval or None)) whose datasets are served
    from memory where they qualify."""

    def make(cfg, *args, **kwargs):
        train, evaluation = make_train_eval_datasets(cfg, *args, **kwargs)
        return serve_from_memory(train, max_bytes), serve_from_memory(evaluation, max_bytes)

    return make


def main() -> None:
    from lerobot.scripts import lerobot_train

    max_bytes = _max_bytes()
    lerobot_train.make_train_eval_datasets = in_memory_datasets(lerobot_train.make_train_eval_datasets, max_bytes)
    lerobot_train.main()


if __name__ == "__main__":
    main()
