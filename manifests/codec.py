"""The sample contract and the manifest row: encoding, decoding and the checks both sides share.

One WebDataset sample per ok pair, key without dots (`s001-visp_cube-000010-000030`):

    member         dtype     shape   content
    corr.npy       float32   (N, 4)  x1, y1, x2, y2 in original-image pixels, every putative match
    kept.npy       bool      (N,)    the filter's decision (the putative set is never reduced)
    score.npy      float32   (N,)    matcher confidence, higher = better
    gt_err.npy     float32   (N,)    symmetric epipolar distance, normalised coords (pose known)
    gt_reproj.npy  float32   (N,)    reprojection error px; NaN unlabelled, inf occluded (depth known)
    gt_px.npy      float32   (N,)    homography transfer / disparity error px; NaN unlabelled
    meta.json      object            frames (index, name, size, K, dist), matcher / filter conf, GT
                                     pose or H, normalisation, resize, seed

Only these members are accepted. `.npy` headers are parsed and checked (dtype, shape, byte length)
before any array is built, and arrays load with allow_pickle=False: nothing unpickles, and a header
that claims more data than it holds is refused instead of allocated.
"""
from __future__ import annotations

import io
import json
import re
import struct

import numpy as np
import pyarrow as pa
from numpy.lib import format as npformat

from .errors import SampleError
from .store import parse_json
from .values import check_arrays, check_meta
from .layout import KEY_RE
from .schema import MANIFEST_SCHEMA, schema_metadata

TAR_MTIME = 0  # fixed so the same input and seed give byte-identical tars; an int: a float mtime
# makes tarfile add a PAX header to every member, which doubles the cost of reading the shards

ARRAYS: dict[str, tuple[str, int]] = {  # member → (dtype, columns: 0 for (N,), 4 for (N, 4))
    "corr": ("float32", 4), "kept": ("bool", 0), "score": ("float32", 0),
    "gt_err": ("float32", 0), "gt_reproj": ("float32", 0), "gt_px": ("float32", 0),
}
REQUIRED = ("corr", "kept", "score")
META = "meta"
META_KEYS = ("key", "source", "source_kind", "frames", "matcher", "filter", "normalisation", "gt", "seed")
MAX_META_BYTES = 1 << 20
MEMBERS = frozenset({f"{k}.npy" for k in ARRAYS} | {f"{META}.json"})


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def json_bytes(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def encode_sample(key: str, arrays: dict[str, np.ndarray], meta: dict) -> dict:
    """arrays: contract members (corr, kept, score, gt_*) → the dict `tars.ShardSink` writes."""
    if not KEY_RE.match(key):
        raise SampleError(f"{key!r}: keys are letters, digits, '-' and '_' (webdataset splits at dots)")
    unknown = set(arrays) - set(ARRAYS)
    if unknown:
        raise SampleError(f"{key}: {sorted(unknown)} are not contract members")
    check_meta(key, meta)
    check_arrays(key, arrays, meta)
    sample = {"__key__": key}
    sample.update({f"{k}.npy": npy_bytes(v) for k, v in arrays.items()})
    sample[f"{META}.json"] = json_bytes(meta)
    return sample


# numpy's own header layout ({'descr': …, 'fortran_order': …, 'shape': (…), } padded with spaces):
# matched directly, so a sample's members cost no ast.literal_eval; anything else goes through numpy's
# parser (any valid header is read, none is trusted)
_HEADER = re.compile(r"\{'descr': '([<>|=][a-z]\d+)', 'fortran_order': (False|True), "
                     r"'shape': \((\d+),(?: (\d+))?\), \} *\n")
_HEADER_LEN = {(1, 0): ("<H", 10), (2, 0): ("<I", 12)}  # version → (length field, offset of the header)


def npy_header(data: bytes) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, offset of the data) of an .npy member; ValueError if malformed."""
    version = (data[6], data[7]) if data[:6] == b"\x93NUMPY" and len(data) >= 10 else None
    if version not in _HEADER_LEN:
        raise ValueError(f"not an npy format 1.0 / 2.0 header (magic {data[:8]!r})")
    fmt, start = _HEADER_LEN[version]
    end = start + struct.unpack_from(fmt, data, start - struct.calcsize(fmt))[0]
    m = _HEADER.fullmatch(data[start:end].decode("latin1"))
    if m is not None:
        shape = tuple(int(g) for g in (m.group(3), m.group(4)) if g is not None)
        return shape, m.group(2) == "True", np.dtype(m.group(1)), end
    buf = io.BytesIO(data)
    npformat.read_magic(buf)
    read = npformat.read_array_header_1_0 if version == (1, 0) else npformat.read_array_header_2_0
    shape, fortran, dtype = read(buf)
    return shape, fortran, dtype, buf.tell()


def _npy(key: str, name: str, data: bytes, rows: int | None) -> np.ndarray:
    """Parse the header, check it against the contract, then copy the data out of the member (no
    pickle, nothing allocated before the header's claim is checked against the member's size)."""
    want, cols = ARRAYS[name]
    try:
        shape, fortran, dtype, offset = npy_header(data)
    except (ValueError, SyntaxError, struct.error, UnicodeDecodeError) as e:
        raise SampleError(f"{key}: {name}.npy: bad header ({e})") from None
    if dtype.hasobject or dtype != np.dtype(want):
        raise SampleError(f"{key}: {name}.npy: dtype {dtype} (contract: {want})")
    if len(shape) != (2 if cols else 1) or (cols and shape[1] != cols):
        raise SampleError(f"{key}: {name}.npy: shape {shape} (contract: {'(N, 4)' if cols else '(N,)'})")
    if int(np.prod(shape)) * dtype.itemsize != len(data) - offset:
        raise SampleError(f"{key}: {name}.npy: header claims {shape}, the member holds {len(data) - offset} bytes")
    if rows is not None and shape[0] != rows:
        raise SampleError(f"{key}: {name}.npy: {shape[0]} rows, corr.npy has {rows}")
    a = np.frombuffer(data, dtype, offset=offset).reshape(shape[::-1] if fortran else shape)
    return np.array(a.T if fortran else a, order="C")  # a writable copy, not a view of the tar's bytes


def _meta(key: str, data: bytes) -> dict:
    if len(data) > MAX_META_BYTES:
        raise SampleError(f"{key}: meta.json is {len(data)} bytes (limit {MAX_META_BYTES})")
    meta = parse_json(data, f"{key}: meta.json", SampleError, MAX_META_BYTES)
    if not isinstance(meta, dict):
        raise SampleError(f"{key}: meta.json is not an object")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise SampleError(f"{key}: meta.json lacks {', '.join(missing)}")
    frames = meta["frames"]
    if not (isinstance(frames, list) and len(frames) == 2 and all(isinstance(f, dict) for f in frames)):
        raise SampleError(f"{key}: meta.json frames is not a list of two objects")
    if not isinstance(meta["normalisation"], dict) or not isinstance(meta["gt"], dict):
        raise SampleError(f"{key}: meta.json normalisation / gt are not objects")
    check_meta(key, meta)
    return meta


def decode_sample(raw: dict) -> dict:
    """Raw members {'__key__', 'corr.npy': bytes, …} → {'__key__', 'corr': array, …, 'meta': dict}.
    Raises SampleError for anything outside the contract."""
    key = raw.get("__key__", "?")
    members = {k: v for k, v in raw.items() if not k.startswith("__")}
    bad = sorted(set(members) - MEMBERS)
    if bad:
        raise SampleError(f"{key}: refusing member {bad[0]!r} (only the contract's .npy members and meta.json)")
    missing = [m for m in (*REQUIRED, META) if f"{m}.{'json' if m == META else 'npy'}" not in members]
    if missing:
        raise SampleError(f"{key}: missing member(s) {', '.join(missing)}")
    out = {"__key__": key, "__url__": raw.get("__url__")}
    out["corr"] = _npy(key, "corr", members["corr.npy"], None)
    n = len(out["corr"])
    for name in ARRAYS:
        if name != "corr" and f"{name}.npy" in members:
            out[name] = _npy(key, name, members[f"{name}.npy"], n)
    out[META] = _meta(key, members[f"{META}.json"])
    check_arrays(key, out, out[META])
    return out


def make_row(**fields) -> dict:
    """A manifest row; unknown column names are a programming error caught here, not a null column."""
    unknown = set(fields) - set(MANIFEST_SCHEMA.names)
    if unknown:
        raise KeyError(f"not manifest columns: {sorted(unknown)}")
    return fields


def table(rows: list[dict]) -> pa.Table:
    """Rows → a Parquet-ready table with the schema and the version metadata."""
    cols = {f.name: [r.get(f.name) for r in rows] for f in MANIFEST_SCHEMA}
    return pa.table(cols, schema=MANIFEST_SCHEMA).replace_schema_metadata(schema_metadata())
