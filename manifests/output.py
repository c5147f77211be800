"""What a command writes at a path the user gives: one rule for every output (--out of a build or a
run, --plot, --out of select / show, subset files). A path is either a local path or an object-store
URL, decided once from the string the user typed (never from a `pathlib.Path`, which turns
`s3://b/x` into `s3:/b/x`); every write goes through `store.Store`.

  file outputs (a plot, a subset file, a drawn pair) may be URLs: written whole through the store
  folder outputs of training runs, ablations, benchmarks and imports are local folders: a URL is one
    line saying so (`local_out`), never a local folder literally named `s3:`
"""
from __future__ import annotations

from pathlib import Path

from .errors import DatasetError
from .store import Store, check_not_scheme_like, is_url


class OutputError(DatasetError):
    """An output path dcorr will not write to; the message says what to give instead."""


def local_out(value, what: str = "--out", remote_ok_for: str = "") -> Path:
    """A local output folder or file: a URL or a scheme-like path is refused with a hint."""
    s = str(value)
    if is_url(s):
        also = f"; {remote_ok_for} write to object stores" if remote_ok_for else ""
        raise OutputError(f"{what} {s}: this output is a local folder; give a local path and upload the result "
                          f"(e.g. with the store's own client){also}")
    try:
        check_not_scheme_like(s, what)
    except DatasetError as e:
        raise OutputError(str(e)) from None
    return Path(s)


def _split(value: str) -> tuple[Store, str]:
    parent, _, name = value.rstrip("/").rpartition("/")
    if not name or not parent or parent.endswith(":/"):
        raise OutputError(f"{value}: give a file name under a bucket, e.g. s3://BUCKET/PREFIX/file.png")
    return Store(parent), name


def write_file(value, data: bytes, what: str = "--out") -> str:
    """Write `data` to a local path (atomic: temp + rename, never through a symlink) or an object-store
    URL (an object is visible only once whole). Returns where it went."""
    s = str(value)
    if is_url(s):
        store, name = _split(s)
        store.write_bytes(name, data)
        return store.path(name)
    path = local_out(s, what)
    if path.is_dir():
        raise OutputError(f"{what} {s} is a folder: give a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file where a folder should be (/dev/full/x.png), a read-only parent
        raise OutputError(f"{what} {s}: cannot make its folder ({e.strerror or e})") from None
    Store(str(path.parent)).write_bytes(path.name, data)
    return str(path)


def join(folder, name: str) -> str:
    """`folder/name` for a local folder or an object-store prefix."""
    s = str(folder)
    return f"{s.rstrip('/')}/{name}" if is_url(s) else str(local_out(s) / name)


def figure_bytes(fig, **kw) -> bytes:
    """A matplotlib figure as PNG bytes (closed afterwards)."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", **kw)
    finally:
        plt.close(fig)
    return buf.getvalue()


__all__ = ["OutputError", "figure_bytes", "join", "local_out", "write_file"]
