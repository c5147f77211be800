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


MARK = b"dcorr"  # in every file dcorr writes at a path a user names: a PNG tEXt, a JPEG comment, a JSON key


def mark_image(data: bytes) -> bytes:
    """PNG / JPEG bytes with dcorr's mark (a tEXt chunk `Software: dcorr`; a JPEG COM segment)."""
    import struct
    import zlib

    if data[:8] == b"\x89PNG\r\n\x1a\n":
        body = b"tEXt" + b"Software\x00" + MARK
        chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
        return data[:33] + chunk + data[33:]  # after the signature and IHDR (8 + 25 bytes)
    if data[:2] == b"\xff\xd8":
        return data[:2] + b"\xff\xfe" + struct.pack(">H", len(MARK) + 2) + MARK + data[2:]
    return data


def dcorr_wrote(path: Path) -> bool:
    """Does the file at `path` carry dcorr's mark (images: in their first 4 KiB; JSON: a top-level
    "dcorr" key, a `dcorr-…` format, or a dataset document's dcorr_version)?"""
    from .store import open_regular, parse_json

    try:
        with open_regular(str(path)) as f:
            head = f.read(64 << 20)
    except (OSError, DatasetError):
        return False
    if head[:4] == b"PAR1":
        return _parquet_marked(head)
    if head[:8] == b"\x89PNG\r\n\x1a\n" or head[:2] == b"\xff\xd8":
        return b"Software\x00" + MARK in head[:4096] or b"\xff\xfe\x00\x07" + MARK in head[:4096]
    try:
        doc = parse_json(head, str(path))
    except DatasetError:
        return False
    return isinstance(doc, dict) and ("dcorr" in doc or str(doc.get("format", "")).startswith("dcorr-")
                                      or "dcorr_version" in doc)


def _parquet_marked(data: bytes) -> bool:
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        md = pq.read_schema(io.BytesIO(data)).metadata or {}
    except (pa.ArrowException, OSError, ValueError):
        return False
    return b"dcorr" in md or b"dcorr_schema_version" in md


def _inside(path: Path, other: Path) -> bool:
    return path == other or other in path.parents


def _kind(path: Path) -> str:
    if path.is_dir():
        return "a folder"
    return "a file" if path.is_file() else "not a regular file (a device, FIFO or socket)"


def _not_over_inputs(here: Path, s: str, what: str, inputs, folder: bool) -> None:
    for i in inputs:
        if is_url(str(i)) or not Path(i).exists():  # a synthetic:… name, a URL: nothing local to overlap
            continue
        src = Path(i).resolve()
        if _inside(here, src) or (folder and _inside(src, here)):
            raise OutputError(f"{what} {s} {'is' if here == src else 'overlaps'} the input {src}: dcorr never writes "
                              "onto or into what a command reads")


def _not_nested(here: Path, s: str, what: str) -> None:
    from .layout import Layout, is_run

    for p in here.parents:
        if p.is_dir() and (Layout(p).is_dataset() or is_run(p)):
            raise OutputError(f"{what} {s} is inside the dcorr {'run' if is_run(p) else 'dataset'} {p}: outputs stay "
                              "outside datasets and run folders")


def check_output(value, what: str = "--out", inputs=(), folder: bool = False) -> Path:
    """The one rule for what a local output may replace, for every command's file and folder outputs:
    never a symlink, device, FIFO, socket (nor a folder where a file goes, nor a file where a folder
    goes); never an input of the command, nor inside one (a folder: nor around one); never inside a
    dcorr dataset or training run folder (datasets and runs are not nested, their files are their
    own); and a file only when dcorr wrote it (its mark). Returns the path."""
    path, s = local_out(value, what), str(value)
    if path.is_symlink():
        raise OutputError(f"{what} {s} is a symlink: dcorr never writes through one; give the path itself")
    if path.exists() and (not path.is_dir() if folder else not path.is_file()):
        raise OutputError(f"{what} {s} is {_kind(path)}: give {'a folder' if folder else 'a file name'}")
    here = path.resolve()
    _not_over_inputs(here, s, what, inputs, folder)
    _not_nested(here, s, what)
    if not folder and path.exists() and not dcorr_wrote(path):
        raise OutputError(f"{what} {s} exists and was not written by dcorr: move it, or give another path")
    return path


def write_file(value, data: bytes, what: str = "--out", inputs=()) -> str:
    """Write `data` to a local path (atomic: temp + rename, never through a symlink, only where
    `check_output` allows) or an object-store URL (an object is visible only once whole). Returns
    where it went."""
    s = str(value)
    if is_url(s):
        if s.startswith("memory://"):
            raise OutputError(f"{what} {s}: memory:// holds files only inside this process; give a path or a bucket")
        store, name = _split(s)
        store.write_bytes(name, data)
        return store.path(name)
    path = check_output(s, what, inputs)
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
    """A matplotlib figure as PNG bytes with dcorr's mark (closed afterwards)."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    kw.setdefault("metadata", {"Software": MARK.decode()})
    try:
        fig.savefig(buf, format="png", **kw)
    finally:
        plt.close(fig)
    return buf.getvalue()


__all__ = ["MARK", "OutputError", "check_output", "dcorr_wrote", "figure_bytes", "join", "local_out", "mark_image",
           "write_file"]
