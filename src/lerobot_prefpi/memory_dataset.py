"""A camera-free LeRobot dataset served from memory: every item read once by LeRobot's own ``__getitem__``.

``LeRobotDataset.__getitem__`` goes through Hugging Face ``datasets`` once per column and per observation /
action window, and each access copies the dataset's feature spec: about 6 ms per item for the WidowX demos
(2 observation steps, a 16-step action chunk, 3347 frames). Training the main job's base reads every frame
~75 times (4000 steps at batch 64), so the data loader's workers take both CPU cores while the 1.1 M-parameter
UNet's own step is a small part of the time (``benchmarks/bench_base_train.py``).

:class:`InMemoryDataset` reads every item once, stores one tensor per key, and then serves each item as views
into those: the same windows, padding flags and task strings as the wrapped dataset's own ``__getitem__``, bit
for bit. It reads the table in one pass (:func:`read_columns`: LeRobot's window and padding rule over whole
columns; about 1 s for the demos, the check included, against 20-30 s item by item) and checks that pass
against ``__getitem__`` on a spread of items (every episode's first and last frame, and a random draw); where
they differ, or the pass cannot run on this LeRobot, it reads item by item with ``__getitem__`` (logged).
Everything else (``meta``, ``episodes``, ``num_frames``, ``hf_dataset`` ...) is the wrapped dataset's, so
LeRobot's sampler, collate and training loop see the dataset they expect. Only datasets without cameras qualify
(their items are small and do not change between reads; images would be decoded and transformed afresh on
each read); :func:`serve_from_memory` says in one line why a dataset stays as it is.
"""

from __future__ import annotations

import logging
import time

import numpy as np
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


def read_columns(dataset) -> dict[str, torch.Tensor | list]:
    """Every item of a camera-free ``LeRobotDataset``, as columns: key -> (N, ...) tensor (a list for the task
    strings), the values ``dataset[i]`` returns for i = 0..N-1.

    One read of the Hugging Face table, then LeRobot 0.6.1's rule of ``DatasetReader.get_item`` over whole
    columns: for each windowed key, the frame indices ``index + delta`` clamped to the frame's episode, the
    ``{key}_is_pad`` flags where they fall outside it, the task string of ``task_index``. Reads LeRobot's
    reader (``_ensure_reader()``, its ``hf_dataset``, ``delta_indices`` and index mapping); :class:`InMemoryDataset`
    checks the result against ``__getitem__``.
    """
    reader = dataset._ensure_reader()
    rows = reader.hf_dataset[:]
    base = {key: torch.stack(values) if values and isinstance(values[0], torch.Tensor) else list(values)
            for key, values in rows.items()}
    index, episode = base["index"].long(), base["episode_index"].long()
    columns = dict(base)
    if reader.delta_indices:
        episodes = reader._meta.episodes
        ep_ids = np.asarray(episodes["episode_index"], dtype=np.int64)
        lookup = np.full(int(ep_ids.max()) + 1, -1, dtype=np.int64)
        lookup[ep_ids] = np.arange(len(ep_ids))
        row = torch.from_numpy(lookup)[episode]
        start = torch.as_tensor(np.asarray(episodes["dataset_from_index"], dtype=np.int64))[row][:, None]
        end = torch.as_tensor(np.asarray(episodes["dataset_to_index"], dtype=np.int64))[row][:, None]
        mapping = reader._absolute_to_relative_idx
        if mapping is None:  # every frame loaded: absolute index i is row i
            relative = None
        else:
            relative = torch.full((int(max(mapping)) + 1,), -1, dtype=torch.long)
            relative[torch.tensor(list(mapping))] = torch.tensor(list(mapping.values()))
        for key, deltas in reader.delta_indices.items():
            query = index[:, None] + torch.as_tensor(deltas, dtype=torch.long)[None]  # (N, window)
            clamped = torch.maximum(start, torch.minimum(end - 1, query))
            rows_of = clamped if relative is None else relative[clamped]
            columns[f"{key}_is_pad"] = (query < start) | (query >= end)
            columns[key] = base[key][rows_of]
    tasks = reader._meta.tasks
    names = {int(i): tasks.iloc[int(i)].name for i in torch.unique(base["task_index"])}
    columns["task"] = [names[int(i)] for i in base["task_index"]]
    return columns


def _same_item(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for key, value in a.items():
        other = b[key]
        if isinstance(value, torch.Tensor):
            if not (isinstance(other, torch.Tensor) and value.dtype == other.dtype and value.shape == other.shape
                    and torch.equal(value, other)):
                return False
        elif value != other:
            return False
    return True


def _check_indices(dataset, n: int, seed: int = 0) -> list[int]:
    """Where :func:`read_columns` is checked against ``__getitem__``: every episode's first and last frame
    (the windows' padding) and 32 random frames."""
    starts = [int(v) for v in dataset.meta.episodes["dataset_from_index"]]
    ends = [int(v) for v in dataset.meta.episodes["dataset_to_index"]]
    offset = starts[0] if starts else 0
    edges = {i - offset for s, e in zip(starts, ends, strict=True) for i in (s, e - 1)}
    draws = np.random.default_rng(seed).choice(n, size=min(n, 32), replace=False).tolist()
    return sorted(i for i in edges | set(draws) if 0 <= i < n)


class InMemoryDataset(torch.utils.data.Dataset):
    """``dataset``'s items, read once and kept, equal to its own ``__getitem__``'s; every other attribute is
    ``dataset``'s.

    Args:
        dataset: a camera-free ``LeRobotDataset`` (its items: small tensors and strings).

    ``read`` says how the items were read: ``"columns"`` (:func:`read_columns`, checked against
    ``__getitem__``) or ``"items"`` (one ``__getitem__`` per item). Each ``__getitem__`` returns a new dict of
    views into the stored tensors (LeRobot's collate stacks them into new batch tensors; nothing writes into an
    item in place).
    """

    def __init__(self, dataset):
        why = why_not_in_memory(dataset, max_bytes=2**63)
        if why is not None:
            raise ValueError(f"InMemoryDataset: the dataset cannot be served from memory: {why}.")
        self.dataset = dataset
        self.length = len(dataset)
        t0 = time.perf_counter()
        self.columns, self.read = self._read_columns(dataset), "columns"
        if self.columns is None:
            self.columns, self.read = self._read_items(dataset), "items"
        self.read_s = time.perf_counter() - t0
        self.nbytes = sum(v.nbytes for v in self.columns.values() if isinstance(v, torch.Tensor))

    def _read_columns(self, dataset) -> dict | None:
        """:func:`read_columns`, or None (logged) where it fails or differs from ``__getitem__`` anywhere checked."""
        try:
            columns = read_columns(dataset)
        except Exception as exc:  # a LeRobot whose reader differs from 0.6.1's: read item by item
            logger.info("dataset read item by item: the one-pass read failed (%s: %s)", type(exc).__name__, exc)
            return None
        lengths = {len(v) for v in columns.values()}
        if lengths != {self.length}:
            logger.info("dataset read item by item: the one-pass read gave %s rows, not %d", sorted(lengths),
                        self.length)
            return None
        for i in _check_indices(dataset, self.length):
            if not _same_item({key: column[i] for key, column in columns.items()}, dataset[i]):
                logger.info("dataset read item by item: the one-pass read differs from LeRobot's item %d", i)
                return None
        return columns

    @staticmethod
    def _read_items(dataset) -> dict:
        items = [dataset[i] for i in range(len(dataset))]
        # one tensor (N, ...) per key where every item's has the same shape and dtype, else a list: a few large
        # tensors, so that loader workers started with "spawn" receive a few shared-memory handles, not one per item
        columns: dict[str, torch.Tensor | list] = {}
        for key in items[0]:
            values = [item[key] for item in items]
            first = values[0]
            same = isinstance(first, torch.Tensor) and all(
                isinstance(v, torch.Tensor) and v.shape == first.shape and v.dtype == first.dtype for v in values)
            columns[key] = torch.stack(values) if same else values
        return columns

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        return {key: column[idx] for key, column in self.columns.items()}

    def __getattr__(self, name: str):
        # Only reached when normal lookup fails: the wrapped dataset's attributes (meta, episodes, ...).
        if name.startswith("__") or name in ("dataset", "columns", "length", "read"):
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
    logger.info("dataset served from memory: %d items, %.1f MiB, read in %.1f s (%s)", len(served),
                served.nbytes / 2**20, served.read_s, "one pass" if served.read == "columns" else "item by item")
    return served
