"""Fast delta-timestamp queries for LeRobot's dataset reader (used by `lerobot-train`).

LeRobot 0.6's `DatasetReader._query_hf_dataset` fetches every chunk of future actions with
``hf_dataset[key][indices]``, which builds a `datasets` Column (a deep copy of the features)
and converts each row to a tensor: 3.6 ms per sample on this project's datasets, so one
data-loading worker builds a batch of 64 in ~0.3 s and `lerobot-train` waits on it (upstream:
huggingface/lerobot#2549, #2895). `install()` replaces that method with one that reads each
queried numeric column once into a tensor and indexes it (microseconds per sample). A reader
pickled for a data-loading worker (`lerobot-train` spawns them) is rebuilt there through
`_restore`, which installs the same replacement in the worker first; caches are not pickled.

The same cache then serves the rest of `DatasetReader.get_item` for state-only datasets: the
frame's own row (`hf_dataset[idx]`, 0.35 ms) and the delta indices with their padding masks
(Python lists over every delta, 0.45 ms), so a sample costs ~0.1 ms and `lerobot-train` can
load in-process (``--num_workers=0``) while both cores train.

The replacements return exactly what LeRobot's would: on a column's first query the query
computes both and keeps the cached column only if they are equal in dtype, shape and value;
`get_item` compares its first `VERIFY_ITEMS` items key by key with LeRobot's. Otherwise, and
for video keys, image transforms, depth maps, episode-filtered readers, columns of non-numeric
or ragged values and columns over `MAX_COLUMN_BYTES`, LeRobot's own code answers.
``LEROBOT_ILSRD_COLUMN_CACHE=0`` turns it off.
"""

from __future__ import annotations

import os

import numpy as np
import torch

MAX_COLUMN_BYTES = 1 << 30
VERIFY_ITEMS = 8
_UNCACHED = object()
_PRIVATE = ("_ilsrd_columns", "_ilsrd_verified", "_ilsrd_items")


def _column(reader, key: str):
    """`key`'s values as one tensor (rows in the reader's hf_dataset order), or _UNCACHED."""
    cache = reader.__dict__.get("_ilsrd_columns")
    if cache is None or cache[0] is not reader.hf_dataset:  # the reader's dataset was reloaded
        cache = reader.__dict__["_ilsrd_columns"] = (reader.hf_dataset, {})
    columns = cache[1]
    if key not in columns:
        columns[key] = _UNCACHED
        try:
            values = reader.hf_dataset.with_format("numpy", columns=[key])[:][key]
        except (TypeError, ValueError):
            return _UNCACHED
        if isinstance(values, np.ndarray) and values.dtype != object and values.nbytes <= MAX_COLUMN_BYTES:
            columns[key] = torch.from_numpy(np.ascontiguousarray(values))
    return columns[key]


def _restore(reader_class, state: dict):
    """Unpickle a reader (the default protocol's result) with the cache installed in this process."""
    install(reader_class)
    reader = reader_class.__new__(reader_class)
    reader.__dict__.update(state)
    return reader


def _reduce(reader, protocol):
    state = {k: v for k, v in reader.__dict__.items() if k not in _PRIVATE}
    return _restore, (type(reader), state)


class _ItemSource:
    """What `get_item` needs beyond the columns: episode bounds, tasks, delta offsets."""

    def __init__(self, reader):
        bounds = reader._meta.episodes.with_format("numpy", columns=["dataset_from_index", "dataset_to_index"])[:]
        self.start, self.end = bounds["dataset_from_index"].tolist(), bounds["dataset_to_index"].tolist()
        self.tasks = list(reader._meta.tasks.index)
        self.deltas = {k: torch.tensor(v) for k, v in (reader.delta_indices or {}).items()}
        self.checked = 0  # items compared with LeRobot's so far
        self.usable = not (reader._meta.video_keys or reader._image_transforms is not None
                           or reader._absolute_to_relative_idx is not None
                           or any(u is not None for u in reader._image_depth_units.values()))


def _fast_item(reader, source: _ItemSource, idx: int) -> dict | None:
    """LeRobot's `get_item(idx)` from the cached columns, or None where a column is not cached."""
    names = reader.hf_dataset.column_names
    columns = [_column(reader, k) for k in names]
    if any(c is _UNCACHED for c in columns):
        return None
    item = {k: c[idx].clone() for k, c in zip(names, columns)}
    ep, abs_idx = int(item["episode_index"]), int(item["index"])
    start, end = source.start[ep], source.end[ep]
    for key, deltas in source.deltas.items():
        column = _column(reader, key)
        if column is _UNCACHED:
            return None
        wanted = abs_idx + deltas
        item[f"{key}_is_pad"] = (wanted < start) | (wanted >= end)
        item[key] = column[wanted.clamp(start, end - 1)]
    item["task"] = source.tasks[int(item["task_index"])]
    return item


def _same_item(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for key, x in a.items():
        y = b[key]
        if isinstance(x, torch.Tensor) != isinstance(y, torch.Tensor):
            return False
        if isinstance(x, torch.Tensor):
            if x.dtype != y.dtype or x.shape != y.shape or not torch.equal(x, y):
                return False
        elif x != y:
            return False
    return True


def install(reader_class=None) -> None:
    """Patch `DatasetReader._query_hf_dataset` and `get_item` (once) unless
    LEROBOT_ILSRD_COLUMN_CACHE=0."""
    if os.environ.get("LEROBOT_ILSRD_COLUMN_CACHE", "1") == "0":
        return
    if reader_class is None:
        from lerobot.datasets.dataset_reader import DatasetReader as reader_class
    original = reader_class._query_hf_dataset
    if getattr(original, "ilsrd_column_cache", False):
        return

    def query(self, query_indices: dict[str, list[int]]) -> dict:
        result, rest = {}, {}
        for key, q_idx in query_indices.items():
            if key in self._meta.video_keys:
                continue
            column = _column(self, key)
            if column is _UNCACHED:
                rest[key] = q_idx
                continue
            rows = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
            fast = column[rows]
            verified = self.__dict__.setdefault("_ilsrd_verified", set())
            if key not in verified:  # first use: it must be what LeRobot's code returns
                slow = original(self, {key: q_idx})[key]
                if slow.dtype != fast.dtype or slow.shape != fast.shape or not torch.equal(slow, fast):
                    self._ilsrd_columns[1][key] = _UNCACHED
                    fast = slow
                verified.add(key)
            result[key] = fast
        if rest:
            result.update(original(self, rest))
        return result

    original_item = reader_class.get_item

    def get_item(self, idx) -> dict:
        source = self.__dict__.get("_ilsrd_items")
        if source is None or source[0] is not self.hf_dataset:
            source = self.__dict__["_ilsrd_items"] = (self.hf_dataset, _ItemSource(self))
        source = source[1]
        try:
            item = _fast_item(self, source, int(idx)) if source.usable else None
        except (IndexError, KeyError, RuntimeError):  # a cache that disagrees with the dataset
            source.usable, item = False, None
        if item is None:
            return original_item(self, idx)
        if source.checked < VERIFY_ITEMS:  # the first items must be what LeRobot's code returns
            slow = original_item(self, idx)
            if not _same_item(item, slow):
                source.usable = False
                return slow
            source.checked += 1
        return item

    query.ilsrd_column_cache = get_item.ilsrd_column_cache = True
    query.__doc__, get_item.__doc__ = original.__doc__, original_item.__doc__
    reader_class._query_hf_dataset = query
    reader_class.get_item = get_item
    reader_class.__reduce_ex__ = _reduce
