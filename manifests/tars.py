"""Shard tars: writing encoded samples (rolled at a sample count or a byte size) and streaming a
tar's members back.

Writing: the member layout is webdataset's TarWriter's (member `<key>.<ext>` in sorted ext order,
mode 0444, owner bigdata:bigdata, a fixed mtime, a streamed uncompressed tar), so any WebDataset
reader reads the shards and a rebuild gives the same bytes. It lives here, not behind webdataset's
ShardWriter, because importing webdataset imports torch (about 1.3 s in every build process, most
of a short build's serial part).

Reading: `members` parses the 512-byte headers itself (POSIX ustar, PAX and GNU long names, gzip /
bzip2 / xz streams), about 3× faster than tarfile's stream mode, which was 40 % of the loader's
time. It is stricter than tarfile, which ends an archive silently at a header it cannot parse or at
an end of file between members: here a bad checksum, a truncated member or a missing end-of-archive
block is a TarFormatError, so a shard cut short is reported, never read as a shorter one.
"""
from __future__ import annotations

import bz2
import gzip
import io
import lzma
import tarfile
from collections.abc import Callable, Iterator

from .codec import TAR_MTIME

OWNER = "bigdata"
MODE = 0o444


def member_infos(sample: dict) -> list[tuple[tarfile.TarInfo, bytes]]:
    """A sample {"__key__": key, "<ext>": bytes, ...} → its tar members in write order."""
    key = sample["__key__"]
    out = []
    for ext in sorted(k for k in sample if not k.startswith("_")):
        data = sample[ext]
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"{key}.{ext}: members are bytes (got {type(data).__name__})")
        ti = tarfile.TarInfo(f"{key}.{ext}")
        ti.size, ti.mtime, ti.mode, ti.uname, ti.gname = len(data), TAR_MTIME, MODE, OWNER, OWNER
        out.append((ti, bytes(data)))
    return out


class ShardSink:
    """Tars named `pattern % index` (index 0, 1, ...): a new one once the open one holds maxcount
    samples or maxsize member bytes. on_close(path) is called as each tar is finished."""

    def __init__(self, pattern: str, maxcount: int, maxsize: float, on_close: Callable[[str], None]):
        self.pattern, self.maxcount, self.maxsize, self.on_close = pattern, maxcount, maxsize, on_close
        self.index = -1  # of the open tar
        self.file = self.tar = None
        self.count = self.size = 0

    def write(self, sample: dict) -> int:
        """Write one sample; returns the index of the tar it went into."""
        if self.tar is None or self.count >= self.maxcount or self.size >= self.maxsize:
            self._next()
        for ti, data in member_infos(sample):
            self.tar.addfile(ti, io.BytesIO(data))
            self.size += ti.size
        self.count += 1
        return self.index

    def _next(self) -> None:
        self.close()
        self.index += 1
        self.file = open(self.pattern % self.index, "xb")  # noqa: SIM115 - closed by close()
        self.tar = tarfile.open(fileobj=self.file, mode="w|")
        self.count = self.size = 0

    def close(self) -> None:
        if self.tar is None:
            return
        tar, f, self.tar, self.file = self.tar, self.file, None, None
        try:
            tar.close()
            f.close()
        except BaseException:  # a full disk at the end blocks: nothing may write again at exit
            _drop(tar, f)
            raise
        self.on_close(f.name)

    def discard(self) -> None:
        """After a failed write (disk full): drop the open tar without raising now or at exit."""
        tar, f, self.tar, self.file = self.tar, self.file, None, None
        _drop(tar, f)


def _drop(tar, f) -> None:
    """Mark a stream-mode tar and its internal _Stream closed (the _Stream's __del__ would otherwise
    flush its buffer into the closed file at exit: 'ValueError: write to closed file'), close `f`."""
    if tar is not None:
        tar.closed = True
        stream = getattr(tar, "fileobj", None)
        if stream is not None and hasattr(stream, "closed"):
            stream.closed = True
    if f is not None:
        try:
            f.close()
        except OSError:
            pass


class TarFormatError(ValueError):
    """The stream is not a well-formed tar (or ends before its end-of-archive block)."""


BLOCK = 512
_REGULAR = (b"0", b"\0", b"7")  # regular file (old and new style), contiguous file
_NO_DATA = (b"1", b"2", b"3", b"4", b"5", b"6")  # hard / symbolic link, char / block device, dir, FIFO
_COMPRESSED = ((b"\x1f\x8b", gzip.GzipFile), (b"BZh", bz2.BZ2File), (b"\xfd7zXZ\x00", lzma.LZMAFile))


class _Prefixed(io.RawIOBase):
    """`head` (bytes already read) then the rest of `f`: lets a decompressor see the magic bytes."""

    def __init__(self, head: bytes, f):
        self.head, self.f = head, f

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        if self.head:
            n = min(len(b), len(self.head))
            b[:n], self.head = self.head[:n], self.head[n:]
            return n
        data = self.f.read(len(b))
        b[:len(data)] = data
        return len(data)


def _read_exact(f, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise TarFormatError(f"unexpected end of data in {what} ({len(data)} of {n} bytes)")
    return data


def _number(field: bytes) -> int:
    if field[:1] and field[0] & 0x80:  # GNU base-256 (0x40 set: negative, never valid here)
        if field[0] & 0x40:
            raise TarFormatError(f"negative number field {field!r}")
        return int.from_bytes(field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise TarFormatError(f"bad number field {field!r}") from None


def _checksum_ok(block: bytes) -> bool:
    stored = _number(block[148:156])
    unsigned = sum(block[:148]) + 8 * 32 + sum(block[156:])
    signed = unsigned - 2 * sum(x for x in block[:148] + block[156:] if x > 127)
    return stored in (unsigned, signed)


def _pax(data: bytes) -> dict[str, str]:
    """PAX extended-header records 'LEN key=value\n' → {key: value}."""
    out, pos = {}, 0
    while pos < len(data):
        sp = data.find(b" ", pos)
        if sp < 0:
            break
        length = int(data[pos:sp])
        key, _, value = data[sp + 1:pos + length - 1].partition(b"=")
        out[key.decode("utf-8", "replace")] = value.decode("utf-8", "replace")
        pos += length
    return out


def _skip(f, n: int) -> None:
    while n > 0:
        chunk = f.read(min(n, 1 << 20))
        if not chunk:
            raise TarFormatError("unexpected end of data in a skipped member")
        n -= len(chunk)


def _decompressed(fileobj) -> tuple[object, bytes]:
    """(stream, its first block): gzip / bzip2 / xz recognised by their magic bytes, as tarfile's r|*."""
    first = fileobj.read(BLOCK)
    for magic, opener in _COMPRESSED:
        if first.startswith(magic):
            raw = io.BufferedReader(_Prefixed(first, fileobj))
            f = opener(fileobj=raw) if opener is gzip.GzipFile else opener(raw)
            return f, f.read(BLOCK)
    return fileobj, first


def _header(block: bytes) -> tuple[str, bytes, int]:
    """(name, type flag, size) of one 512-byte header block."""
    if not _checksum_ok(block):
        raise TarFormatError("bad header checksum")
    name = block[:100].split(b"\0", 1)[0]
    if block[257:262] == b"ustar" and block[345:346] != b"\0":
        name = block[345:500].split(b"\0", 1)[0] + b"/" + name
    kind = block[156:157]
    if kind == b"5":
        name = name.rstrip(b"/")  # as tarfile names directories
    return name.decode("utf-8", "replace"), kind, _number(block[124:136])


def _extended(fileobj, kind: bytes, size: int, ext: dict) -> None:
    """Fold a PAX ('x') or GNU long-name ('L') header into `ext`, for the next member; 'g' is ignored."""
    data = _read_exact(fileobj, size, "an extended header")
    _skip(fileobj, -size % BLOCK)
    if kind == b"x":
        ext.update(_pax(data))
    elif kind == b"L":
        ext["path"] = data.split(b"\0", 1)[0].decode("utf-8", "replace")


def members(fileobj, max_size: int) -> Iterator[tuple[str, bool, int, bytes | None]]:
    """(name, is_regular, size, data) per member, in order; data is None for a non-regular member
    or one over max_size bytes (skipped without being held in memory)."""
    fileobj, block = _decompressed(fileobj)
    ext: dict = {}
    while True:
        if len(block) < BLOCK:
            raise TarFormatError("the archive ends without its end-of-archive block")
        if block == bytes(BLOCK):
            return  # end of archive (what follows is padding)
        name, kind, size = _header(block)
        if kind in (b"x", b"g", b"L"):
            _extended(fileobj, kind, size, ext)
        else:
            size, name = int(ext.get("size", size)), ext.get("path", name)
            ext = {}
            regular = kind in _REGULAR
            data = _read_exact(fileobj, size, name) if regular and size <= max_size else None
            # as tarfile: links, directories and devices carry no data blocks; other kinds do
            _skip(fileobj, -size % BLOCK if data is not None else 0 if kind in _NO_DATA else size + (-size % BLOCK))
            yield name, regular, size, data
        block = fileobj.read(BLOCK)


__all__ = ["ShardSink", "TarFormatError", "member_infos", "members"]
