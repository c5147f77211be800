"""Users' own loaders: pad_collate against a hand-made batch, PairDataset over loader workers (every
committed pair once), and the docs' snippet run as written."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import REPO, dcorr, read_samples

from dcorr.model.pairs import PairDataset, pad_collate


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("loaders") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "6", "--unit-pairs", "2",
          "--quiet", "--workers", "1")
    return out


def test_pad_collate_pads_to_the_longest_pair_with_a_mask():
    a = {"corr": torch.ones(3, 4), "kept": torch.tensor([True, False, True]), "gt_err": torch.zeros(3), "key": "a"}
    b = {"corr": 2 * torch.ones(5, 4), "kept": torch.ones(5, dtype=torch.bool), "key": "b"}
    out = pad_collate([a, b])
    assert out["corr"].shape == (2, 5, 4)
    assert out["mask"].tolist() == [[True, True, True, False, False], [True] * 5]
    assert out["corr"][0, 3:].abs().sum() == 0 and (out["corr"][1] == 2).all()
    assert out["kept"].dtype == torch.bool and out["kept"][0].tolist() == [True, False, True, False, False]
    assert out["key"] == ["a", "b"]
    assert out["gt_err"][0].shape == (3,) and out["gt_err"][1] is None  # absent GT: not padded into zeros
    rows = [{"corr.npy": np.ones((2, 4)).tolist(), "__key__": "x"}, {"corr.npy": np.ones((4, 4)), "__key__": "y"}]
    got = pad_collate(rows)  # `datasets` rows: lists or arrays
    assert got["corr.npy"].shape == (2, 4, 4) and got["mask"].sum(1).tolist() == [2, 4]


def test_pair_dataset_gives_every_committed_pair_once_over_workers(ds):
    ours = read_samples(ds)
    loader = torch.utils.data.DataLoader(PairDataset(str(ds)), batch_size=None, num_workers=2)
    seen = [s["key"] for s in loader]
    assert sorted(seen) == sorted(ours) and len(seen) == len(set(seen))
    one = next(iter(PairDataset(str(ds))))
    np.testing.assert_array_equal(one["corr"].numpy(), ours[one["key"]]["corr"])


@pytest.mark.slow
def test_the_docs_collate_snippet_runs_as_written(ds):
    text = (REPO / "docs" / "storage.md").read_text()
    code = re.search(r"<!-- snippet:collate -->\n```python\n(.*?)```", text, re.S).group(1)
    code = code.replace('"out/demo"', repr(str(ds)))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    shape = re.search(r"torch.Size\(\[(\d+), (\d+), 4\]\)", p.stdout)
    counts = [int(x) for x in re.search(r"\) \[([\d, ]+)\]", p.stdout).group(1).split(",")]
    n = [len(s["corr"]) for s in read_samples(ds).values()]
    # a batch comes from one loader worker (here: its share of the shards), each pair's own N kept
    assert shape and int(shape.group(1)) == len(counts) <= 8 and int(shape.group(2)) == max(counts)
    assert all(c in n for c in counts)


def test_pad_collate_promotes_dtypes_and_copies_read_only_rows():
    """Regression: a bool first pair turned the next pair's floats into bools; `datasets` rows (read-only
    numpy) made torch warn on non-writable memory."""
    import warnings

    got = pad_collate([{"corr": np.ones((2, 4)), "x": np.array([True, False])},
                       {"corr": np.ones((3, 4)), "x": np.array([0.25, 0.5, 0.75])}])
    assert got["x"].dtype == torch.float64 and got["x"][1].tolist() == [0.25, 0.5, 0.75]
    ro = np.ones((2, 4), np.float32)
    ro.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = pad_collate([{"corr": ro}, {"corr": ro}])
    assert out["corr"].shape == (2, 2, 4)


def test_pair_dataset_shuffles_by_seed_and_epoch_and_still_partitions_over_workers(ds):
    """shuffle / seed / set_epoch: an epoch's order is fixed by (seed, epoch), another epoch gives another
    order, and two workers still see every pair exactly once."""
    plain = [s["key"] for s in PairDataset(str(ds))]

    def order(seed, epoch, workers=0):
        d = PairDataset(str(ds), shuffle=4, seed=seed)
        d.set_epoch(epoch)
        return [s["key"] for s in torch.utils.data.DataLoader(d, batch_size=None, num_workers=workers)]

    assert order(0, 0) == order(0, 0) and sorted(order(0, 0)) == sorted(plain)
    assert len({tuple(order(0, e)) for e in range(4)}) > 1 and order(0, 0) != plain
    two = order(1, 2, workers=2)
    assert sorted(two) == sorted(plain) and len(two) == len(set(two))
