"""A camera-free LeRobot dataset served from memory: every item read once by LeRobot's own ``__getitem__``.

``LeRobotDataset.__getitem__`` goes through Hugging Face ``datasets`` once per column and per observation /
action window, and each access copies the dataset's feature spec: about 6 ms per item for the WidowX demos
(2 observation steps, a 16-step action chunk, 3347 frames). Training the main job's base reads every frame
~75 times (4000 steps at batch 64), so the data loader's workers take both CPU cores while the 1.1 M-parameter
UNet's own step is a small part of the time (``benchmarks/bench_base_train.py``).

:class:`InMemoryDataset` reads each item once, with the wrapped dataset's own ``__getitem__`` (the same
windows, padding flags and task strings, bit for bit), stacks them into one tensor per key, and then serves
each item as views into those. Everything
else (``meta``, ``episodes``, ``num_frames``, ``hf_dataset`` ...) is the wrapped dataset's, so LeRobot's
sampler, collate and training loop see the dataset they expect. Only datasets without cameras qualify
(their items are small and do not change between reads; images would be decoded and transformed afresh on
each read); :func:`serve_from_memory` says in one line why a dataset stays as it is.
"""

from __future__ import annotations

import logging
import time

import torch

logger = logging.getLogger(__name__)

DEFAULT_MAX_BYTES = 2 * 2**30  # 2 GiB of item tensors


def _item_bytes(item: dict) -> int:
    return sum(v.nbytes for v in item.values() if isinstance(v, torch.Tensor))


def why_not_in_memory(dataset, max_bytes: int = DEFAULT_MAX_BYTES) -> str | None:
    """None when ``dataset`` can be served from memory; else the reason, one line."""
    meta = getattr(dataset, "meta", None)
    if meta is None or not hasattr(dataset, "__len__"):
        return f"a {type(dataset).__name__} is not a LeRobotDataset"
    cameras = list(getattr(meta, "camera_keys", []) or [])
    if cameras:
        return f"it has cameras ({', '.join(cameras)}): their frames are decoded and transformed on each read"
    if len(dataset) == 0:
        return "it has no frames"
    estimate = _item_bytes(dataset[0]) * len(dataset)
    if estimate > max_bytes:
        return f"its items would take ~{estimate / 2**20:.0f} MiB, over the {max_bytes / 2**20:.0f} MiB allowed"
    return None


class InMemoryDataset(torch.utils.data.Dataset):
    """``dataset``'s items, each read once with its own ``__getitem__`` and kept; every other attribute is
    ``dataset``'s.

    Args:
        dataset: a camera-free ``LeRobotDataset`` (its items: small tensors and strings).

    Each ``__getitem__`` returns a new dict of views into the stored tensors (LeRobot's collate stacks them into
    new batch tensors; nothing writes into an item in place).
    """

    def __init__(self, dataset):
        why = why_not_in_memory(dataset, max_bytes=2**63)
        if why is not None:
            raise ValueError(f"InMemoryDataset: the dataset cannot be served from memory: {why}.")
        self.dataset = dataset
        t0 = time.perf_counter()
        items = [dataset[i] for i in range(len(dataset))]
        self.read_s = time.perf_counter() - t0
        # one tensor (N, ...) per key where every item's has the same shape and dtype, else a list: a few large
        # tensors, so that loader workers started with "spawn" receive a few shared-memory handles, not one per item
        self.columns: dict[str, torch.Tensor | list] = {}
        for key in items[0]:
            values = [item[key] for item in items]
            first = values[0]
            same = isinstance(first, torch.Tensor) and all(
                isinstance(v, torch.Tensor) and v.shape == first.shape and v.dtype == first.dtype for v in values)
            self.columns[key] = torch.stack(values) if same else values
        self.length = len(items)
        self.nbytes = sum(v.nbytes for v in self.columns.values() if isinstance(v, torch.Tensor))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        return {key: column[idx] for key, column in self.columns.items()}

    def __getattr__(self, name: str):
        # Only reached when normal lookup fails: the wrapped dataset's attributes (meta, episodes, ...).
        if name.startswith("__") or name in ("dataset", "columns", "length"):
            raise AttributeError(name)
        return getattr(self.dataset, name)


def serve_from_memory(dataset, max_bytes: int = DEFAULT_MAX_BYTES):
    """``InMemoryDataset(dataset)`` where it qualifies (logged with its size and read time), else ``dataset``
    itself (logged with the reason). None stays None."""
    if dataset is None:
        return None
    why = why_not_in_memory(dataset, max_bytes)
    if why is not None:
        logger.info("dataset read by LeRobot on each access: %s", why)
        return dataset
    served = InMemoryDataset(dataset)
    logger.info("dataset served from memory: %d items, %.1f MiB, read in %.1f s", len(served),
                served.nbytes / 2**20, served.read_s)
    return served
