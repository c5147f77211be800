"""The dataset format has one owner (manifests/): the codec against an independent tar + numpy read,
a stored hash that pins the bytes, compaction, and that nothing outside layout.py spells a path."""
from __future__ import annotations

import hashlib
import io
import json
import tarfile
import tokenize
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, dcorr, manifest, read_samples

# sha256 of `dcorr build --source synthetic:small --max-pairs 3 --workers 1`'s one shard. A change
# here is a change of the format or of what a build computes: update it on purpose, with a note.
SMALL_BUILD_SHA256 = "0573b151cff88020e629cd9e52b2c0c608b570de7d79a44114e714ca626d0c9d"


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmt") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "3", "--quiet", "--workers", "1")
    return out


def test_a_small_build_has_the_stored_bytes(small):
    (shard,) = (small / "shards").glob("*.tar")
    assert hashlib.sha256(shard.read_bytes()).hexdigest() == SMALL_BUILD_SHA256


def test_codec_agrees_with_plain_tarfile_and_numpy(small):
    """The one decoder (used by loader, show, verify and the tests' helpers) against a reading that
    shares no dcorr code."""
    plain: dict[str, dict] = {}
    for tar in sorted((small / "shards").glob("*.tar")):
        with tarfile.open(tar) as tf:
            for m in tf:
                key, _, ext = m.name.partition(".")
                data = tf.extractfile(m).read()
                plain.setdefault(key, {})[ext.rsplit(".", 1)[0]] = (
                    np.load(io.BytesIO(data), allow_pickle=False) if ext.endswith("npy") else json.loads(data))
    ours = read_samples(small)
    assert ours.keys() == plain.keys() and len(ours) == 3
    for k, s in ours.items():
        assert s.keys() == plain[k].keys() == {"corr", "kept", "score", "gt_err", "gt_reproj", "meta"}
        for m in ("corr", "kept", "score", "gt_err", "gt_reproj"):
            np.testing.assert_array_equal(s[m], plain[k][m])
            assert s[m].dtype == plain[k][m].dtype
        assert s["meta"] == plain[k]["meta"]
    rows = {r["pair_key"]: r for r in manifest(small)}
    for k, s in ours.items():
        assert rows[k]["n_putative"] == len(s["corr"]) and rows[k]["n_kept"] == s["kept"].sum()


def test_compaction_keeps_rows_and_resume(plane_video, tmp_path):
    out = tmp_path / "many"
    args = ["build", "--source", str(plane_video), "--out", str(out), "--unit-pairs", "1", "--quiet", "--workers", "1"]
    dcorr(*args)
    before = sorted(manifest(out), key=lambda r: r["pair_key"])
    assert len(list((out / "manifests").glob("*.parquet"))) == 8
    assert "8 unit manifests → 1 compacted file(s)" in dcorr("compact", str(out)).stdout
    assert [p.name for p in (out / "manifests").glob("*.parquet")] == ["compact-00000.parquet"]
    assert sorted(manifest(out), key=lambda r: r["pair_key"]) == before
    assert dcorr("verify", str(out)).stdout.startswith("ok: 8 units")
    shards = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")}
    dcorr(*args)  # resume after compaction: every unit is known to be done, nothing is rebuilt
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")} == shards
    assert sorted(manifest(out), key=lambda r: r["pair_key"]) == before
    # a crash between writing the compacted file and deleting its units leaves both: no row is seen twice
    import pyarrow.parquet as pq

    from dcorr.manifests.codec import table

    pq.write_table(table([before[0]]), out / "manifests" / f"{before[0]['unit']}.parquet")
    assert len(manifest(out)) == 8
    dcorr("compact", str(out))
    assert len(list((out / "manifests").glob("*.parquet"))) == 1


PATH_LITERALS = {'"manifests"', '"shards"', '"dataset.json"', "'manifests'", "'shards'", "'dataset.json'"}


def test_only_layout_spells_the_folder_names():
    hits = []
    for top in ("datagen", "manifests", "model", "pipelines", "bench"):
        for py in (REPO / top).rglob("*.py"):
            if py.name == "layout.py":
                continue
            with open(py, "rb") as f:
                for tok in tokenize.tokenize(f.readline):
                    if tok.type == tokenize.STRING and tok.string in PATH_LITERALS:
                        hits.append(f"{py.relative_to(REPO)}:{tok.start[0]} {tok.string}")
    assert not hits, hits


def test_build_flags_and_spec_keys_come_from_the_dataclasses():
    import dataclasses

    from dcorr.pipelines.build import BuildConf
    from dcorr.pipelines.options import collect
    from dcorr.pipelines.spec import OPTIONS

    opts = collect(BuildConf)
    assert {o.key for o in opts if o.spec} == set(OPTIONS)
    conf = BuildConf(("x",))
    for o in opts:  # each option's default is the dataclass field's
        obj = conf
        for name in o.path:
            obj = getattr(obj, name)
        assert obj == o.default, o.key
    text = dcorr("build", "--help", env={**__import__("os").environ, "COLUMNS": "250"}).stdout
    for o in opts:
        if o.cli:
            assert o.flag in text, o.flag
    assert "(default 2000)" in text and "(default 1600)" in text  # num_corr, resize: from the fields
    assert dataclasses.fields(BuildConf)  # (a frozen dataclass tree)


def test_readme_option_tables_are_the_generated_ones():
    from dcorr.pipelines.build import BuildConf, ExecConf
    from dcorr.pipelines.options import collect, table

    text = (REPO / "README.md").read_text()
    for name, cls in (("build-options", BuildConf), ("exec-options", ExecConf)):
        body = text.split(f"<!-- {name}:start -->\n")[1].split(f"\n<!-- {name}:end -->")[0]
        assert body == table(collect(cls)), f"README's {name} table is stale: regenerate it from the dataclasses"


def test_many_unit_manifests_read_as_one_table_with_old_files_and_filters(tmp_path):
    """Unit files are read file by file (at 20 000 files a pyarrow.dataset scan took 38 s and 3.2 GB in
    `stats`, most of it group-bys over 20 000 chunks): values, old-schema nulls, filters, and the hint."""
    import pyarrow as pa
    import pyarrow.dataset as pads
    import pyarrow.parquet as pq

    from dcorr.manifests.codec import table
    from dcorr.manifests.compact import COMPACT_AT
    from dcorr.manifests.layout import Layout, write_json
    from dcorr.manifests.reader import Dataset

    lay = Layout(tmp_path / "ds")
    lay.manifests.mkdir(parents=True)
    write_json(lay.dataset_json, {"config": {}, "complete": True})
    rows = [{"pair_key": f"s000-u{i:04d}-0", "unit": f"s000-u{i:04d}", "matcher": "sift-nn" if i % 3 else "sift-ratio",
             "status": "ok" if i % 5 else "skipped", "n_putative": 100 + i, "n_kept": i % 50,
             "source": f"/data/clip{i % 4}.mp4", "gate": "gt"} for i in range(COMPACT_AT)]
    for r in rows[1:]:
        pq.write_table(table([r]), lay.manifest(r["unit"]))
    old = pa.table({k: [v] for k, v in rows[0].items() if k != "gate"})  # a v1 manifest: no `gate` column
    pq.write_table(old, lay.manifest(rows[0]["unit"]))
    t = Dataset(lay.root).manifests(["pair_key", "n_putative", "gate"])
    assert all(t[c].num_chunks == 1 for c in t.column_names)
    got = {k: (n, g) for k, n, g in zip(*(t[c].to_pylist() for c in ("pair_key", "n_putative", "gate")), strict=True)}
    assert got == {r["pair_key"]: (r["n_putative"], None if r is rows[0] else "gt") for r in rows}
    ok = Dataset(lay.root).manifests(["pair_key"], filter=pads.field("status") == "ok", filter_on=["status"])
    assert sorted(ok["pair_key"].to_pylist()) == sorted(r["pair_key"] for r in rows if r["status"] == "ok")
    rep = json.loads(dcorr("stats", str(lay.root), "--json").stdout)
    assert rep["overall"]["pairs_attempted"] == COMPACT_AT
    assert rep["overall"]["pairs_ok"] == sum(r["status"] == "ok" for r in rows)
    hint = dcorr("stats", str(lay.root))
    assert f"{COMPACT_AT} unit manifests not compacted" in hint.stderr and "dcorr compact" in hint.stderr
