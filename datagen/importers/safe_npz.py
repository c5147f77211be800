"""Read LoFTR's MegaDepth-1500 scene-info files without running anything they name.

The real files (`assets/megadepth_test_1500_scene_info/*.npz`) are not zip archives but raw
protocol-4 pickles of a dict of numpy object arrays (first bytes 80 04), which `np.load(...,
allow_pickle=True)` falls back to unpickling; numpy's own `.npz` (a zip of `.npy` members, object
members holding a pickle after their header) is read too. Either way a pickle goes through the
Python docs' "restricting globals" pattern, with limits:

- before unpickling, every opcode is listed (`pickletools.genops`, which reads lengths without
  allocating them): only data opcodes are allowed (no INST / OBJ / NEWOBJ / persistent ids / buffers),
  at most MAX_OPS of them, every length inside the file;
- `find_class` resolves only numpy's array and dtype reconstructors, each behind a check:
  `_reconstruct` only of a plain ndarray and of at most one element (its BUILD state then has to
  carry the data, which numpy checks against the header), `dtype` only of a type string, `scalar`
  only of bytes of the dtype's size; `ndarray` is a token that cannot be called;
- the file is at most MAX_FILE bytes, a zip's members together at most MAX_FILE decompressed, and
  a numeric member's header must claim exactly the bytes it holds.

Shared references stay shared (the unpickler's memo): a small file cannot expand into a large tree.
Every error is one line (NpzError).
"""
from __future__ import annotations

import io
import pickle
import pickletools
import zipfile

import numpy as np

from dcorr.manifests.errors import DcorrError

MAX_FILE = 256 << 20  # a scene-info file is ~0.3 MB
MAX_OPS = 4_000_000  # opcodes (≈ objects) of one pickle; the real files have ~60 000
DATA_OPS = frozenset({
    "PROTO", "FRAME", "STOP", "MARK", "POP", "POP_MARK", "DUP", "MEMOIZE", "PUT", "BINPUT", "LONG_BINPUT", "GET",
    "BINGET", "LONG_BINGET", "NONE", "NEWTRUE", "NEWFALSE", "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1",
    "LONG4", "FLOAT", "BINFLOAT", "STRING", "BINSTRING", "SHORT_BINSTRING", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8",
    "UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8", "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3",
    "EMPTY_LIST", "LIST", "APPEND", "APPENDS", "EMPTY_DICT", "DICT", "SETITEM", "SETITEMS", "GLOBAL", "STACK_GLOBAL",
    "REDUCE", "BUILD"})


class NpzError(DcorrError):
    pass


_NDARRAY = object()  # what `numpy.ndarray` resolves to: an argument of `_reconstruct`, never a callable
_REAL_RECONSTRUCT = np.empty(0).__reduce__()[0]  # numpy's own _reconstruct, wherever this numpy keeps it


def _reconstruct(subtype, shape, dtype):
    if subtype is not _NDARRAY or not isinstance(dtype, (bytes, str)) or not isinstance(shape, tuple):
        raise NpzError("refused pickle: _reconstruct of something other than a plain ndarray")
    if any(not isinstance(s, int) or s < 0 for s in shape) or int(np.prod(shape, dtype=np.int64)) > 1:
        raise NpzError(f"refused pickle: _reconstruct with shape {shape!r} (numpy writes (0,))")
    return _REAL_RECONSTRUCT(np.ndarray, shape, dtype)


def _dtype(spec, align=False, copy=False):
    if not isinstance(spec, str) or len(spec) > 16:
        raise NpzError(f"refused pickle: dtype({spec!r:.40})")
    return np.dtype(spec, align=bool(align), copy=bool(copy))


def _scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype) or dtype.hasobject or not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise NpzError("refused pickle: a numpy scalar that is not its dtype's bytes")
    return np.frombuffer(data, dtype)[0]


ALLOWED = {"_reconstruct": _reconstruct, "dtype": _dtype, "scalar": _scalar, "ndarray": _NDARRAY}
MODULES = ("numpy", "numpy.core.multiarray", "numpy._core.multiarray")


class _Restricted(pickle.Unpickler):
    def find_class(self, module, name):
        if module in MODULES and name in ALLOWED:
            return ALLOWED[name]
        raise NpzError(f"refused pickle global {module}.{name} (only numpy arrays and plain data are read)")


def _check_ops(data: bytes) -> None:
    n = 0
    try:
        for op, _, _ in pickletools.genops(data):
            n += 1
            if op.name not in DATA_OPS:
                raise NpzError(f"refused pickle opcode {op.name}")
            if n > MAX_OPS:
                raise NpzError(f"pickle has more than {MAX_OPS} opcodes")
    except (ValueError, EOFError) as e:  # a length past the end, an unknown opcode, a truncated stream
        raise NpzError(f"malformed pickle ({e})") from None


def load_pickle_data(data: bytes):
    """The value a pickle of numpy arrays and plain data describes, nothing else built or called."""
    _check_ops(data)
    try:
        return _Restricted(io.BytesIO(data)).load()
    except NpzError:
        raise
    except (pickle.UnpicklingError, ValueError, TypeError, KeyError, IndexError, AttributeError, EOFError,
            MemoryError, OverflowError, RecursionError) as e:
        raise NpzError(f"malformed pickle ({type(e).__name__}: {str(e)[:120]})") from None


def _member(raw: bytes, name: str):
    from dcorr.manifests.codec import npy_header

    try:
        shape, fortran, dtype, offset = npy_header(raw)
    except (ValueError, SyntaxError, UnicodeDecodeError) as e:
        raise NpzError(f"member {name}: bad .npy header ({e})") from None
    if dtype.hasobject:
        return load_pickle_data(raw[offset:])
    if int(np.prod(shape, dtype=np.float64)) * dtype.itemsize != len(raw) - offset:
        raise NpzError(f"member {name}: header claims {shape} {dtype}, the member holds {len(raw) - offset} bytes")
    a = np.frombuffer(raw, dtype, offset=offset).reshape(shape[::-1] if fortran else shape)
    return np.array(a.T if fortran else a)


def _zip(fh, path: str) -> dict:
    out, total = {}, 0
    with zipfile.ZipFile(fh) as z:
        for info in z.infolist():
            total += info.file_size
            if total > MAX_FILE:
                raise NpzError(f"{path}: members hold more than {MAX_FILE} bytes decompressed")
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            out[name] = _member(z.read(info), name)
    return out


def read_npz(path: str) -> dict:
    """{key: value} of a scene-info file (a raw pickle of a dict, or a numpy .npz), never unpickling
    anything but data."""
    from dcorr.manifests.store import open_regular

    try:
        with open_regular(path, follow=True) as fh:
            head = fh.read(MAX_FILE + 1)
        if len(head) > MAX_FILE:
            raise NpzError(f"{path}: larger than {MAX_FILE} bytes")
        if head[:2] == b"PK":
            return _zip(io.BytesIO(head), path)
        if head[:1] == b"\x80":
            doc = load_pickle_data(head)
            if not isinstance(doc, dict):
                raise NpzError(f"{path}: the pickle holds a {type(doc).__name__}, not a dict of arrays")
            return doc
        raise NpzError(f"{path}: neither an .npz (zip) nor a pickled dict (first bytes {head[:4]!r})")
    except zipfile.BadZipFile as e:
        raise NpzError(f"{path}: not an .npz ({e})") from None
    except NpzError as e:
        raise NpzError(e.args[0] if str(e).startswith(path) else f"{path}: {e}") from None


__all__ = ["NpzError", "load_pickle_data", "read_npz"]
