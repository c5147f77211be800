"""Where a dataset's bytes live: a local folder or an object store (any fsspec URL: s3://, gs://,
file://). Every reader and writer of the format goes through a Store, so the commit, resume and
safety rules are the same for both; only the primitives differ.

Local: files are opened without following symlinks and only when regular (a FIFO named x.tar never
blocks a reader); writes go to a temp name beside the target and are renamed over it, so a reader
sees the old file or the new one, never half of one and never through a planted symlink.
Remote: objects are written whole (an upload is visible only once complete, which is what makes
"the manifest is written last" a commit marker without a rename). Credentials and endpoints come
from the standard environment (AWS_* variables, AWS_ENDPOINT_URL, profiles, fsspec config), never
from dataset.json or the manifests.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
from functools import cached_property
from pathlib import Path

from .errors import DatasetError, StoreError

URL_RE = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]+)://")
REMOTE_SCHEMES = ("s3", "gs", "gcs", "az", "abfs", "memory")  # fsspec object stores dcorr writes to


SCHEME_PART = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:$")  # a first path part like "s3:" (a URL that lost its //)


def is_url(root) -> bool:
    return isinstance(root, str) and URL_RE.match(root) is not None and not root.startswith("file://")


def scheme_like(path) -> bool:
    """A local path whose first part looks like a URL scheme (`s3:/bkt/x`): pathlib turns
    `s3://bkt/x` into that, and writing there would make a local folder named `s3:`."""
    s = str(path)
    return not is_url(s) and SCHEME_PART.match(s.split("/", 1)[0]) is not None


def check_not_scheme_like(path, what: str = "path") -> None:
    if scheme_like(path):
        first, rest = str(path).split("/", 1)[0], str(path).split("/", 1)[-1].lstrip("/")
        url = f"file:///{rest}" if first == "file:" else f"{first}//{rest}"  # file: URLs keep the absolute path
        raise DatasetError(f"{what} {path}: its first part {first!r} looks like a URL scheme whose '//' was lost "
                           f"(pathlib does that to '{first}//…'): give the URL as a string, e.g. {url}, or ./{path} "
                           "for a local folder")


def _local(root) -> str:
    s = str(root)
    return s[len("file://"):] if s.startswith("file://") else s


class Store:
    """A dataset root. Paths inside it are relative, '/'-separated (e.g. "manifests/u.parquet")."""

    def __init__(self, root):
        self.url = str(root)
        self.remote = is_url(self.url)
        if self.remote:
            scheme = URL_RE.match(self.url).group("scheme")
            if scheme not in REMOTE_SCHEMES:
                raise DatasetError(f"{self.url}: dcorr reads and writes datasets on local paths and object stores "
                                   f"({', '.join(s + '://' for s in REMOTE_SCHEMES)}), not {scheme}://")
            self.root = self.url.rstrip("/")
            if not self.url.split("://", 1)[1].strip("/"):
                raise DatasetError(f"{self.url}: no bucket after {scheme}:// (e.g. {scheme}://BUCKET/PREFIX)")
        else:
            self.root = _local(self.url)
            check_not_scheme_like(self.root, "the path")

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    @cached_property
    def fs(self):
        """The fsspec filesystem of a remote root (imported and configured only then)."""
        import fsspec

        try:
            fs, _ = fsspec.core.url_to_fs(self.root)
        except ImportError as e:
            raise DatasetError(f"{self.url}: {e} (pip install 'dcorr[s3]' for s3://, 'dcorr[gcs]' for gs://)") from None
        return fs

    def path(self, *parts: str) -> str:
        """The full path / URL of a relative path."""
        rel = "/".join(p.strip("/") for p in parts if p)
        if not rel:
            return self.root
        return f"{self.root}/{rel}" if self.remote else os.path.join(self.root, *rel.split("/"))

    def _key(self, rel: str) -> str:
        return self.path(rel).split("://", 1)[1] if self.remote else self.path(rel)

    # --- reading -----------------------------------------------------------------------------------
    def exists(self, rel: str = "") -> bool:
        if self.remote:
            return self._remote(self.fs.exists, rel)
        return os.path.lexists(self.path(rel))

    def isdir(self, rel: str = "") -> bool:
        if self.remote:  # object stores have no folders: a prefix holding objects is one
            return self._remote(self.fs.isdir, rel)
        return os.path.isdir(self.path(rel)) and not os.path.islink(self.path(rel))

    def isfile(self, rel: str) -> bool:
        if self.remote:
            return self._remote(self.fs.isfile, rel)
        try:
            return stat.S_ISREG(os.lstat(self.path(rel)).st_mode)
        except OSError:
            return False

    def list(self, rel: str = "") -> list[str]:
        """Names of the entries directly under `rel` (sorted; [] when there is none)."""
        if self.remote:
            try:
                got = self._remote(self.fs.ls, rel, detail=False)
            except FileNotFoundError:
                return []
            base = self._key(rel).rstrip("/")
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in got if p.rstrip("/") != base)
        try:
            return sorted(os.listdir(self.path(rel)))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def open(self, rel: str):
        """A binary file object for reading a regular file (local: no symlinks, no FIFOs)."""
        if self.remote:
            return self._remote(self.fs.open, rel, "rb")
        return open_regular(self.path(rel))

    def read_bytes(self, rel: str, limit: int | None = None) -> bytes:
        with self.open(rel) as f:
            data = f.read(limit + 1 if limit else -1)
        if limit and len(data) > limit:
            raise DatasetError(f"{self.path(rel)}: larger than {limit} bytes")
        return data

    def size(self, rel: str) -> int:
        if self.remote:
            return int(self._remote(self.fs.size, rel))
        return os.lstat(self.path(rel)).st_size

    # --- writing -----------------------------------------------------------------------------------
    def write_bytes(self, rel: str, data: bytes) -> None:
        """Atomic: readers see the old content or the new, never part (local: temp + rename)."""
        if self.remote:
            self._write(self.fs.pipe_file, self._key(rel), data)
            return
        target = self.path(rel)
        tmp = os.path.join(os.path.dirname(target), f".{os.path.basename(target)}.tmp")
        not_special(target)
        try:
            with create_new(tmp) as f:
                f.write(data)
            os.replace(tmp, target)
        except OSError as e:  # a full disk, a read-only folder: one line, no temp file left, the old file kept
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise StoreError(f"{target}: cannot write ({e.strerror or e}); nothing was changed") from None

    def create_bytes(self, rel: str, data: bytes) -> bool:
        """Write `rel` only if it does not exist: True if written, False if something is there. Atomic
        where the store has a conditional write (S3 If-None-Match through s3fs mode="create"; local
        O_EXCL); a filesystem without one falls back to look-then-write."""
        if not self.remote:
            try:
                fd = os.open(self.path(rel), os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            return True
        try:
            self._write(self.fs.pipe_file, self._key(rel), data, mode="create")
        except FileExistsError:
            return False
        except TypeError:  # an fsspec filesystem without conditional writes
            if self.exists(rel):
                return False
            self.write_bytes(rel, data)
        return True

    def etag(self, rel: str) -> str | None:
        """The object's ETag (object stores); None where there is none."""
        if not self.remote:
            return None
        try:
            return self._remote(self.fs.info, rel).get("ETag")
        except FileNotFoundError:
            return None

    def replace_if(self, rel: str, data: bytes, etag: str | None) -> bool:
        """Overwrite `rel` only if it is still the version `etag` names (S3 If-Match): False when it
        changed in between (another writer won). Without an ETag: False."""
        if not self.remote or etag is None:
            return False
        try:
            self._call(self.fs.pipe_file, self._key(rel), data, IfMatch=etag)
        except (StoreError, OSError) as e:
            if "condition" in str(e).lower():  # 412 PreconditionFailed
                return False
            raise
        return True

    def put(self, local_file: str, rel: str) -> None:
        """Move (local) or upload (remote) a finished file to `rel`."""
        if self.remote:
            self._write(self.fs.put_file, local_file, self._key(rel))
            return
        os.replace(local_file, self.path(rel))

    def makedirs(self, rel: str) -> None:
        if not self.remote:
            os.makedirs(self.path(rel), exist_ok=True)

    def remove(self, rel: str) -> None:
        if self.remote:
            try:
                self._remote(self.fs.rm_file, rel)
            except FileNotFoundError:
                pass
            return
        p = self.path(rel)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        elif os.path.lexists(p):
            os.unlink(p)

    def rename(self, rel: str, new_rel: str) -> None:
        """Move an entry aside (local: rename; remote: copy, then delete)."""
        if self.remote:
            self._write(self.fs.copy, self._key(rel), self._key(new_rel))
            self.remove(rel)
        else:
            os.replace(self.path(rel), self.path(new_rel))

    def _remote(self, fn, rel, *args, **kw):
        """fn(key of rel, *args): an fsspec call; network and permission failures become one line."""
        return self._call(fn, self._key(rel), *args, **kw)

    def _write(self, fn, *args, **kw):
        """A write: a missing bucket or prefix is the store's refusal, not a missing object."""
        try:
            return self._call(fn, *args, **kw)
        except FileNotFoundError as e:
            raise StoreError(f"{self.url}: {_first(e)} (does the bucket exist?)") from None

    def _call(self, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except (FileNotFoundError, FileExistsError):
            raise
        except (OSError, PermissionError) as e:
            raise StoreError(f"{self.url}: {type(e).__name__}: {_first(e)}") from None
        except Exception as e:  # noqa: BLE001 - botocore / aiohttp errors of a store that is not there
            name = type(e).__name__
            if name in ("NoCredentialsError", "ClientError", "EndpointConnectionError", "ClientConnectorError",
                        "ServerDisconnectedError", "ConnectTimeoutError", "ReadTimeoutError", "ParamValidationError",
                        "ConnectionClosedError", "ClientOSError", "NoSuchBucket"):
                raise StoreError(f"{self.url}: {name}: {_first(e)}") from None
            raise


def _first(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


def open_regular(path: str, follow: bool = False):
    """Open a local file for reading only if it is a regular file, without blocking on a FIFO
    (O_NONBLOCK until the type is known), and — unless `follow` (a file the user names on the command
    line: their own link is theirs to give) — without following a symlink at the last component (a
    link planted inside a dataset or run)."""
    flags = os.O_RDONLY | (0 if follow else getattr(os, "O_NOFOLLOW", 0)) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        if e.errno == getattr(__import__("errno"), "ELOOP", -1):
            raise DatasetError(f"{path}: a symlink: not followed") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise DatasetError(f"{path}: not a regular file (a FIFO, socket or device): not opened")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path, limit: int = 256 << 20) -> bytes:
    """The bytes of a local regular file (never through a FIFO, socket or device: `open_regular`),
    at most `limit`. The one opener importers read their inputs with (a link the user names is
    followed; a FIFO never blocks)."""
    with open_regular(str(path), follow=True) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise DatasetError(f"{path}: larger than {limit} bytes")
    return data


def read_text(path, limit: int = 256 << 20) -> str:
    return read_regular(path, limit).decode("utf-8", errors="replace")


def check_regular(path) -> None:
    """For libraries that open a path themselves (h5py, pycolmap): refuse a FIFO or device first."""
    with open_regular(str(path), follow=True):
        pass


def not_special(path: str) -> None:
    """Refuse to replace anything at `path` but a regular file or a symlink (the link itself, never its
    target): a folder, device, FIFO or socket there is not dcorr's to replace (`/dev/full` stays)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        what = "a folder" if stat.S_ISDIR(mode) else "a device, FIFO or socket"
        raise DatasetError(f"{path}: {what} where dcorr writes a file; dcorr does not replace it")


def create_new(path: str):
    """A binary file object for a new file at `path`, never through a symlink: an entry already at
    `path` (a stale temp file, a planted link) is unlinked, then the file is created exclusively."""
    not_special(path)
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    return os.fdopen(fd, "wb")


def parse_json(data: bytes, origin: str, error=DatasetError, limit: int = 16 << 20):
    """JSON from a file dcorr reads, or one line naming it: too large, not UTF-8, not JSON, or nested
    so deeply that the parser would hit Python's recursion limit."""
    if len(data) > limit:
        raise error(f"{origin}: {len(data)} bytes (limit {limit})")
    try:
        return __import__("json").loads(data)
    except RecursionError:
        raise error(f"{origin}: JSON nested too deeply to read") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise error(f"{origin}: not valid JSON ({e})") from None


def local_root(root) -> Path | None:
    """The local folder of a root (None for an object-store URL)."""
    return None if is_url(str(root)) else Path(_local(root))


__all__ = ["Store", "check_not_scheme_like", "check_regular", "create_new", "is_url", "local_root", "open_regular",
           "parse_json", "read_regular", "read_text", "scheme_like"]
