"""The dataset format has one owner (manifests/): the codec against an independent tar + numpy read,
a stored hash that pins the bytes, compaction, and that nothing outside layout.py spells a path."""
from __future__ import annotations

import os

import hashlib
import io
import json
import tarfile
import tokenize
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, dcorr, manifest, read_samples

# sha256 of one tar the writer makes from fixed arrays (no float computation: the bytes pin the
# format — npy headers, meta.json, tar layout and mtime — not a CPU's float paths). A change here is
# a change of the format: update it on purpose, with a note. What a build computes is pinned per
# machine by the rebuild-identity tests instead (a stored build hash differs across CPUs: OpenCV's
# SIMD dispatch in SIFT and the BLAS kernels of the renderer change the last bits).
CODEC_TAR_SHA256 = "7302acdbfcbe90848aea2050f7aa22028b39ab9e2abd5aba30aa9d56f47ebb8a"


def fixed_sample(k: int) -> dict:
    from dcorr.manifests.codec import encode_sample

    n = 8 + k
    corr = (np.arange(4 * n, dtype=np.float32).reshape(n, 4) * 0.5 + k)
    arrays = {"corr": corr, "kept": np.arange(n) % 3 == 0, "score": np.linspace(0, 1, n, dtype=np.float32),
              "gt_err": np.full(n, 1e-3, np.float32), "gt_reproj": np.where(np.arange(n) % 4, 0.5, np.nan)
              .astype(np.float32)}
    frame = {"index": k, "name": f"f{k}", "timestamp": None, "size": [640, 480], "scale": 1.0,
             "K": [[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]], "dist": None, "gt_note": None}
    meta = {"key": f"s000-x-{k:06d}-{k + 1:06d}", "source": "x", "source_kind": "synthetic", "frames": [frame, frame],
            "matcher": {}, "filter": {}, "normalisation": {"kind": "intrinsics"},
            "gt": {"R": np.eye(3).tolist(), "t": [1.0, 0.0, 0.0]}, "seed": 0}
    return encode_sample(meta["key"], arrays, meta)


def test_the_writer_puts_fixed_arrays_into_the_stored_bytes(tmp_path):
    from dcorr.datagen.writer import UnitWriter
    from dcorr.manifests.codec import make_row

    w = UnitWriter(tmp_path / "ds", "s000-x-u00000", 1000, 5e8)
    rows = [make_row(pair_key=fixed_sample(k)["__key__"], unit="s000-x-u00000", status="ok",
                     shard=w.write(fixed_sample(k))) for k in range(3)]
    w.commit(rows)
    (shard,) = (tmp_path / "ds" / "shards").glob("*.tar")
    digest = hashlib.sha256(shard.read_bytes()).hexdigest()
    assert digest == CODEC_TAR_SHA256
    assert {r["shard_sha256"] for r in manifest(tmp_path / "ds")} == {digest}  # the manifest records it


@pytest.mark.parametrize("maxcount,maxsize", [(2, 5e8), (1000, 3000)])
def test_shard_tars_are_the_bytes_webdatasets_shardwriter_writes(tmp_path, maxcount, maxsize):
    """dcorr writes its tars itself (no torch import in a build); webdataset's ShardWriter is the
    independent truth for the bytes and for where a shard rolls over (by count, and by size)."""
    import webdataset as wds

    from dcorr.manifests.codec import TAR_MTIME
    from dcorr.manifests.tars import ShardSink

    samples = [fixed_sample(k) for k in range(5)]
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    ours.mkdir(), theirs.mkdir()
    sink = ShardSink(str(ours / "u-%03d.tar"), maxcount, maxsize, lambda f: None)
    where = [sink.write(s) for s in samples]
    sink.close()
    ref = wds.ShardWriter(str(theirs / "u-%03d.tar"), maxcount=maxcount, maxsize=maxsize, verbose=0, mtime=TAR_MTIME)
    for s in samples:
        ref.write(s)
    ref.close()
    names = sorted(p.name for p in theirs.iterdir())
    assert len(names) > 1 and sorted(p.name for p in ours.iterdir()) == names
    assert all((ours / n).read_bytes() == (theirs / n).read_bytes() for n in names)
    assert where == sorted(where) and len(set(where)) == len(names)


@pytest.mark.slow
def test_rebuilds_on_one_machine_are_byte_identical_whatever_workers_and_threads(tmp_path):
    """The determinism a build promises: same machine type, same library versions, same seed → the
    same bytes, whatever --workers or the BLAS / OpenMP thread count."""
    import os

    runs = {}
    for name, workers, threads in (("w1t1", "1", "1"), ("w2t2", "2", "2")):
        out = tmp_path / name
        dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "6", "--unit-pairs", "3",
              "--quiet", "--workers", workers, env={**os.environ, "OMP_NUM_THREADS": threads,
                                                    "OPENBLAS_NUM_THREADS": threads})
        runs[name] = {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.tar"))}
    assert len(runs["w1t1"]) == 2 and runs["w1t1"] == runs["w2t2"]


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmt") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "3", "--quiet", "--workers", "1")
    return out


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


@pytest.mark.slow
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

    from dcorr.pipelines.conf import BuildConf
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


def test_the_docs_generated_tables_are_the_generated_ones():
    """Every command's option table and the manifest schema, in README.md or docs/*.md, are what the
    dataclasses and manifests/schema.py generate; each sits in exactly one file."""
    from dcorr.pipelines.doc_blocks import blocks, body

    files = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    texts = {f.name: f.read_text() for f in files}
    for name, want in blocks().items():
        where = [f for f, t in texts.items() if body(t, name) is not None]
        assert len(where) == 1, f"the {name} table should be in exactly one doc file, found in {where}"
        assert body(texts[where[0]], name) == want, f"{where[0]}'s {name} table is stale: run python -m " \
            "dcorr.pipelines.doc_blocks README.md docs/*.md"


def test_every_command_has_a_table_and_its_rows_are_its_help():
    """Every command (imports, exports, weights included) has a generated table; each row's flag is in
    the command's --help, the help keeps `[poselib]` (Rich ate it as markup), and a default the
    tables state is what runs (pretrain's --batch: the default preset's 64, not the dataclass's 32)."""
    import re

    from dcorr.pipelines.doc_blocks import blocks, commands
    from dcorr.pipelines.presets import train_conf

    tables = blocks()
    os.environ["COLUMNS"] = "300"  # Rich wraps the help to the terminal: wide enough for whole flags
    try:
        for name in commands():
            table = tables[f"cmd-{name.replace(' ', '-')}"]
            out = dcorr(*name.split(), "--help").stdout
            for flag in re.findall(r"^\| `(--[a-z0-9-]+)`", table, re.M):
                assert flag in out, (name, flag)
        assert "dcorr[poselib]" in dcorr("eval", "--help").stdout
    finally:
        os.environ.pop("COLUMNS")
    row = next(r for r in tables["cmd-pretrain"].splitlines() if r.startswith("| `--batch`"))
    assert row.split("|")[2].strip() == "64 (the default preset's)" == \
        f"{train_conf('pretrain', 'default', 'x', (), {}).loader.batch} (the default preset's)"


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


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to '-'."""
    import re

    h = heading.strip().lower()
    h = re.sub(r"[^\w\- ]", "", h)
    return h.replace(" ", "-")


def test_the_readme_is_a_front_door_and_every_link_resolves():
    """README.md ≤ 350 lines; every relative link in it and in docs/*.md points at a file that exists
    and, with a #fragment, at a heading that exists in it."""
    import re

    readme = REPO / "README.md"
    assert len(readme.read_text().splitlines()) <= 350
    files = [readme, *sorted((REPO / "docs").glob("*.md"))]
    assert len(files) >= 8
    checked = 0
    for f in files:
        for target in re.findall(r"\]\(([^)\s]+)\)", f.read_text()):
            if re.match(r"^[a-z]+://", target) or target.startswith("mailto:"):
                continue
            path, _, frag = target.partition("#")
            dest = (f.parent / path).resolve() if path else f
            assert dest.exists(), f"{f.name}: link {target!r} → {dest} does not exist"
            if frag:
                heads = [_anchor(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), re.M)]
                assert frag in heads, f"{f.name}: link {target!r}: no heading #{frag} in {dest.name} ({heads})"
            checked += 1
    assert checked >= 20
