"""Fast delta-timestamp queries for LeRobot's dataset reader (used by `lerobot-train`).

LeRobot 0.6's `DatasetReader._query_hf_dataset` fetches every chunk of future actions with
``hf_dataset[key][indices]``, which builds a `datasets` Column (a deep copy of the features)
and converts each row to a tensor: 3.6 ms per sample on this project's datasets, so one
data-loading worker builds a batch of 64 in ~0.3 s and `lerobot-train` waits on it (upstream:
huggingface/lerobot#2549, #2895). `install()` replaces that method with one that reads each
queried numeric column once into a tensor and indexes it (microseconds per sample). A reader
pickled for a data-loading worker (`lerobot-train` spawns them) is rebuilt there through
`_restore`, which installs the same replacement in the worker first; caches are not pickled.

The replacement returns exactly what LeRobot's would: on a column's first query it computes
both and keeps the cached column only if they are equal in dtype, shape and value; otherwise,
and for video keys, columns of non-numeric or ragged values and columns over
`MAX_COLUMN_BYTES`, LeRobot's own code answers. ``LEROBOT_ILSRD_COLUMN_CACHE=0`` turns it off.
"""

from __future__ import annotations

import os

import numpy as np
import torch

MAX_COLUMN_BYTES = 1 << 30
_UNCACHED = object()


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
    state = {k: v for k, v in reader.__dict__.items() if k not in ("_ilsrd_columns", "_ilsrd_verified")}
    return _restore, (type(reader), state)


def install(reader_class=None) -> None:
    """Patch `DatasetReader._query_hf_dataset` (once) unless LEROBOT_ILSRD_COLUMN_CACHE=0."""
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

    query.ilsrd_column_cache = True
    query.__doc__ = original.__doc__
    reader_class._query_hf_dataset = query
    reader_class.__reduce_ex__ = _reduce
