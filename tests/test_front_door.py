"""The front door's last steps (issue 35): why a pair was skipped is visible through dcorr, brace patterns
obey the committed-shard rule, the card's upload never sends an uncommitted tar, compaction merges the
small compacted files, and only layout.py spells layout paths."""
from __future__ import annotations

import json
import shutil

import pytest

from helpers import copy_dataset, dcorr, one_line


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("front") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "6", "--unit-pairs", "2",
          "--quiet", "--workers", "1")
    return out


def test_a_broken_video_says_why_and_fails(tmp_path):
    """Regression: a broken video built `0 ok pairs of 1 attempted; skipped: {"decode_error": 1}` with rc 0
    and the sentence only in the manifest's error column."""
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 400)
    out = tmp_path / "o"
    p = dcorr("build", "--source", str(bad), "--out", str(out), "--quiet", "--workers", "1", check=False)
    assert p.returncode == 1 and "no pair was built" in p.stderr and "0 ok pairs of 1 attempted" in p.stdout
    why = p.stderr.split("(", 1)[1]
    rows = dcorr("show", str(out), "--status", p.stderr.split("every one is ")[1].split()[0]).stdout
    assert why.rstrip(")\n")[:20] in rows  # `show --status S` lists each skipped pair with its reason
    rep = json.loads(dcorr("stats", str(out), "--by", "status,error", "--json").stdout)
    assert [g["key"]["error"] for g in rep["groups"]][0][:20] == why[:20]


def test_brace_patterns_read_committed_shards_only(ds, tmp_path):
    """Regression: `--shards …-u{00000..00099}-000.tar` (webdataset's idiom) skipped the committed-shard
    rule globs obey: uncommitted and missing tars passed."""
    from dcorr.model.data import expand_shards

    d = copy_dataset(ds, tmp_path / "d")
    shards = sorted((d / "shards").glob("*.tar"))
    orphan = d / "shards" / "s000-synthetic-small-u00007-000.tar"
    shutil.copy(shards[0], orphan)
    got = expand_shards([str(d / "shards" / "s000-synthetic-small-u{00000..00009}-000.tar")])
    assert got == [str(s) for s in shards]  # the three committed ones; no orphan, no missing u00003…u00009


def test_the_card_refuses_a_stray_tar_its_upload_would_send(ds, tmp_path):
    d = copy_dataset(ds, tmp_path / "d")
    shutil.copy(sorted((d / "shards").glob("*.tar"))[0], d / "shards" / "s000-synthetic-small-u00009-000.tar")
    one_line(dcorr("card", str(d), check=False), 2, "uncommitted tar")
    assert not (d / "README.md").exists()


@pytest.mark.slow
def test_compact_merges_the_small_compacted_files_of_a_compact_every_1_build(tmp_path):
    """Regression: `dcorr compact` never merged the compact-*.parquet files --compact-every 1 leaves."""
    out = tmp_path / "o"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "8", "--unit-pairs", "2",
          "--compact-every", "1", "--quiet", "--workers", "1")
    before = sorted(p.name for p in (out / "manifests").glob("*.parquet"))
    rows = sorted(r["pair_key"] for r in __import__("helpers").manifest(out))
    assert len(before) > 1
    p = dcorr("compact", str(out))
    assert "merged into one" in p.stdout
    assert len(list((out / "manifests").glob("*.parquet"))) == 1
    assert sorted(r["pair_key"] for r in __import__("helpers").manifest(out)) == rows
    assert dcorr("verify", str(out)).returncode == 0
