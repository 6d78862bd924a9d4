"""The column cache answers LeRobot's delta-timestamp queries exactly as LeRobot's own code does."""

import json
import subprocess
import sys

import numpy as np
import torch

from lerobot_ilsrd.dataset_tools import column_cache

from conftest import ENV, REPO


def _items(root, reader_class, patched: bool):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    saved = _saved(reader_class)
    try:
        if patched:
            column_cache.install(reader_class)
        ds = LeRobotDataset(REPO, root=root, delta_timestamps={"action": [0.2 * i for i in range(8)],
                                                               "observation.state": [0.0, 0.5, 1.0]})
        picks = np.random.default_rng(0).integers(0, len(ds), 40).tolist() + [0, len(ds) - 1]
        return [ds[i] for i in picks]
    finally:
        _uninstall(reader_class, saved)


def _saved(reader_class):
    return reader_class._query_hf_dataset, reader_class.get_item, vars(reader_class).get("__reduce_ex__")


def _uninstall(reader_class, saved):
    reader_class._query_hf_dataset, reader_class.get_item = saved[:2]
    if saved[2] is None:
        vars(reader_class).get("__reduce_ex__") and delattr(reader_class, "__reduce_ex__")
    else:
        reader_class.__reduce_ex__ = saved[2]


def test_items_equal_lerobots_own(tiny_dataset):
    from lerobot.datasets.dataset_reader import DatasetReader

    plain, fast = _items(tiny_dataset, DatasetReader, False), _items(tiny_dataset, DatasetReader, True)
    assert len(plain) == len(fast)
    for a, b in zip(plain, fast):  # every key of the item: the frame's row, the chunks, the masks, the task
        assert list(a) == list(b)
        for key, x in a.items():
            if isinstance(x, torch.Tensor):
                assert x.dtype == b[key].dtype and x.shape == b[key].shape and torch.equal(x, b[key]), key
            else:
                assert x == b[key], key
    assert any(item["action_is_pad"].any() for item in fast)  # the episode-end padding is exercised


def test_items_come_from_the_cache_after_the_checked_ones(tiny_dataset, monkeypatch):
    """Past the first VERIFY_ITEMS items, LeRobot's own get_item is not called at all."""
    from lerobot.datasets.dataset_reader import DatasetReader

    calls = []
    original = DatasetReader.get_item
    monkeypatch.setattr(DatasetReader, "get_item", lambda self, idx: calls.append(idx) or original(self, idx))
    items = _items(tiny_dataset, DatasetReader, True)
    assert len(items) > column_cache.VERIFY_ITEMS and len(calls) == column_cache.VERIFY_ITEMS


def test_mismatch_falls_back_to_lerobot(tiny_dataset, monkeypatch):
    """A cached column that disagrees with LeRobot's answer is dropped on its first query."""
    from lerobot.datasets.dataset_reader import DatasetReader

    real = column_cache._column
    monkeypatch.setattr(column_cache, "_column", lambda reader, key: (
        v + 1 if (v := real(reader, key)) is not column_cache._UNCACHED else v))
    plain, fast = _items(tiny_dataset, DatasetReader, False), _items(tiny_dataset, DatasetReader, True)
    for a, b in zip(plain, fast):
        assert torch.equal(a["action"], b["action"])


def test_installed_by_the_plugin_and_switchable():
    code = ("import lerobot_policy_ilsrd; from lerobot.datasets.dataset_reader import DatasetReader; "
            "print(getattr(DatasetReader._query_hf_dataset, 'ilsrd_column_cache', False))")
    on = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, check=True)
    off = subprocess.run([sys.executable, "-c", code], env={**ENV, "LEROBOT_ILSRD_COLUMN_CACHE": "0"},
                         capture_output=True, text=True, check=True)
    assert on.stdout.split()[-1] == "True" and off.stdout.split()[-1] == "False"


def test_spawned_worker_gets_the_cache(tiny_dataset, tmp_path):
    """lerobot-train's data-loading workers are spawned: unpickling the dataset there (a fresh
    interpreter that never imported the plugin) installs the cache before the reader exists."""
    import pickle

    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    saved = _saved(DatasetReader)
    try:
        column_cache.install(DatasetReader)
        ds = LeRobotDataset(REPO, root=tiny_dataset, delta_timestamps={"action": [0.0, 0.2, 0.4]})
        expected = ds[3]["action"]
        (tmp_path / "ds.pkl").write_bytes(pickle.dumps(ds))
    finally:
        _uninstall(DatasetReader, saved)
    code = ("import pickle, sys, torch; ds = pickle.loads(open(sys.argv[1], 'rb').read()); "
            "from lerobot.datasets.dataset_reader import DatasetReader; "
            "print(getattr(DatasetReader._query_hf_dataset, 'ilsrd_column_cache', False), ds[3]['action'].tolist())")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "ds.pkl")], env=ENV, capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()[-1]
    flag, values = out.split(" ", 1)
    assert flag == "True" and torch.allclose(torch.tensor(json.loads(values)), expected)
