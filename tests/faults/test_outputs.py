"""Every output a user names goes through one rule (manifests/output.py): a URL is written through
the store or refused with one line, never turned into a local folder named `s3:`; a file dcorr did
not write is never replaced; an output inside its input is refused; nothing is half-written."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from helpers import REPO, copy_dataset, dcorr, one_line, tmpfs

pytestmark = pytest.mark.faults


def _no_scheme_folder(where: Path) -> None:
    assert not any(p.name.endswith(":") for p in where.iterdir()), sorted(p.name for p in where.iterdir())


@pytest.mark.parametrize("args,needle", [
    (["pretrain", "--shards", "{ds}", "--out", "s3://bkt/run1", "--preset", "tiny"], "this output is a local folder"),
    (["finetune", "--shards", "{ds}", "--out", "s3:/bkt/run1", "--preset", "tiny"], "looks like a URL scheme"),
    (["ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2", "--eval-source",
      "synthetic:small@3", "--matchers", "sift-nn", "--out", "gs://b/abl"], "this output is a local folder"),
    (["benchmark", "--source", "x.json", "--matcher", "sift-nn", "--out", "s3://b/bench"], "local folder"),
    (["import", "pairs", "{ds}/dataset.json", "--images", "{ds}", "--out", "s3://b/p.json"], "local folder"),
    (["select", "{ds}", "--select", "count=2", "--out", "s3:/bkt/sub.json"], "looks like a URL scheme"),
    (["stats", "{ds}", "--plot", "s3:/bkt/p.png"], "looks like a URL scheme"),
    (["show", "{ds}", "--worst", "1", "--out", "s3:/bkt/worst"], "looks like a URL scheme"),
    (["build", "--source", "synthetic:small", "--out", "s3://", "--max-pairs", "2"], "no bucket after s3://"),
    (["build", "--source", "synthetic:small", "--out", "s3:/bkt/ds", "--max-pairs", "2"], "looks like a URL scheme"),
])
def test_a_url_output_never_becomes_a_local_folder(small, tmp_path, args, needle):
    """Regression: `pretrain --out s3://bkt/run1` ended "checkpoint: s3:/bkt/run1/last.ckpt" (a local
    folder literally named s3:), select / stats / show wrote locally, `--out s3://` was an IndexError."""
    p = dcorr(*[a.replace("{ds}", str(small)) for a in args], check=False, cwd=tmp_path)
    one_line(p, 2, needle)
    _no_scheme_folder(tmp_path)


def test_the_python_api_refuses_a_pathlib_url(tmp_path):
    """`build.main(conf, Path("s3://bkt/ds"))` built into ./s3:/bkt/ds: pathlib had eaten the //."""
    from dcorr.manifests.errors import DcorrError
    from dcorr.pipelines.build import main
    from dcorr.pipelines.spec import make_conf

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        with pytest.raises(DcorrError, match="looks like a URL scheme"):
            main(make_conf(["synthetic:small"], max_pairs=2), Path("s3://bkt/ds"), quiet=True)
    finally:
        os.chdir(cwd)
    _no_scheme_folder(tmp_path)


def test_the_repository_holds_no_scheme_named_folder():
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    assert not [f for f in files if f.split("/")[0].endswith(":")]


def test_card_refuses_a_dataset_with_no_pairs(tmp_path):
    pytest.importorskip("datasets")
    ds = tmp_path / "empty"
    dcorr("build", "--source", "synthetic:small", "--out", str(ds), "--max-pairs", "2", "--min-gt-inliers", "100000",
          "--quiet", "--workers", "1", "--gaps", "1")
    one_line(dcorr("card", str(ds), check=False), 2, "no ok pairs")
    assert not (ds / "README.md").exists()


def test_refilter_refuses_an_output_inside_its_source_and_writes_nothing_for_a_bad_source(small, tmp_path):
    """Regression: `refilter SRC --out SRC/sub` was accepted; `--out SRC` gave the wrong reason; a bad
    source left .lock, .tmp and dataset.json in DST before refusing."""
    src = copy_dataset(small, tmp_path / "src")
    before = sorted(p.name for p in src.iterdir())
    for out in (src / "sub", src):
        p = dcorr("refilter", str(src), "--out", str(out), "--filter", "none", check=False)
        one_line(p, 2, "overlaps the source")
    assert sorted(p.name for p in src.iterdir()) == before
    bad = tmp_path / "notads"
    bad.mkdir()
    dst = tmp_path / "dst"
    one_line(dcorr("refilter", str(bad), "--out", str(dst), "--filter", "none", check=False), 2, "not a dcorr dataset")
    assert not dst.exists()


def test_import_mvimgnet_refuses_an_output_inside_its_root(tmp_path):
    root = tmp_path / "mv"
    (root / "cat" / "obj" / "sparse" / "0").mkdir(parents=True)
    one_line(dcorr("import", "mvimgnet", str(root), "--out", str(root / "cat"), check=False), 2, "overlaps the input")
    assert sorted(p.name for p in (root / "cat").iterdir()) == ["obj"]


def test_a_full_disk_on_a_file_output_is_one_line_and_the_old_file_is_kept(small, tmp_path):
    """Regression: `select --out` / `show --out` on a full disk were an OSError traceback."""
    with tmpfs(tmp_path / "fs", "size=64k") as fs:
        keep = fs / "sub.json"
        dcorr("select", str(small), "--select", "count=1", "--out", str(keep))  # dcorr's own: may be replaced
        old = keep.read_bytes()
        (fs / "fill").write_bytes(b"\0" * (60 << 10))
        p = dcorr("select", str(small), "--select", "count=4", "--out", str(keep), check=False)
        one_line(p, 2, "No space left on device")
        assert keep.read_bytes() == old and not list(fs.glob(".*.tmp"))


def test_a_full_disk_during_a_build_leaves_no_exit_traceback(tmp_path):
    """Regression: the right line, then 'Exception ignored … write to closed file' from tarfile's
    stream at exit (the failed tar's buffer flushed into its closed file)."""
    with tmpfs(tmp_path / "small", "size=300k") as fs:
        p = dcorr("build", "--out", str(fs / "ds"), "--source", "synthetic:small", "--max-pairs", "24",
                  "--unit-pairs", "4", "--workers", "1", check=False, timeout=300)
        assert p.returncode == 2 and "No space left on device" in p.stderr
        assert "Exception ignored" not in p.stderr and "Traceback" not in p.stderr, p.stderr[-1500:]


def test_gpu_prepare_refuses_a_folder_it_did_not_make(tmp_path):
    """Regression: bench/gpu_prepare.sh ran `rm -rf` on its argument unchecked."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    p = subprocess.run(["bash", str(REPO / "bench" / "gpu_prepare.sh"), str(mine)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "was not made by gpu_prepare.sh" in p.stdout
    assert (mine / "thesis.tex").read_text() == "years of work"
    for bad in ("/", ".", ".."):
        assert subprocess.run(["bash", str(REPO / "bench" / "gpu_prepare.sh"), bad], cwd=REPO, capture_output=True,
                              timeout=60).returncode == 2


def test_object_store_staging_is_private_and_never_follows_a_planted_link(tmp_path, monkeypatch):
    """Regression: staging was <tmp>/dcorr-staging/<sha1(url)[:16]>, a predictable shared path, and a
    `.tmp` symlink planted there was followed (folders created and removed in its target)."""
    import hashlib
    import stat

    from dcorr.manifests.layout import Layout, staging_root

    monkeypatch.setenv("DCORR_STAGING", str(tmp_path / "shared-tmp"))
    monkeypatch.delenv("DCORR_STAGING_SESSION", raising=False)
    url = "memory://dcorr-staging-test/ds"
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious").write_text("keep")
    h = hashlib.sha1(url.encode()).hexdigest()[:16]
    olds = (tmp_path / "shared-tmp" / h, tmp_path / "shared-tmp" / "dcorr-staging" / h)  # the old code's paths
    for old in olds:
        old.mkdir(parents=True)
        (old / ".tmp").symlink_to(victim)  # a link an attacker planted where the old code staged
    dcorr("build", "--source", "synthetic:small", "--max-pairs", "2", "--out", url, "--quiet", "--workers", "1")
    assert sorted(p.name for p in victim.iterdir()) == ["precious"]
    work = staging_root(url)
    assert work not in olds and not any(str(work).startswith(str(o)) for o in olds)
    st = os.stat(work.parent)
    assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()
    assert Layout(url).work == work  # the same folder for the build's own processes
