"""Read a `.npz` whose members include object arrays (LoFTR's MegaDepth-1500 scene-info files) without
unpickling: numpy stores an object array as a pickle, and `np.load(allow_pickle=True)` would run
whatever that pickle names. Here the pickle's opcodes are interpreted by a small stack machine that
knows only data — tuples, lists, dicts, str, bytes, numbers, None, bools — and the three numpy
constructors an array's pickle uses (`_reconstruct`, `dtype`, `scalar`), rebuilt from their
arguments without calling anything the file names. Any other global or opcode is refused with one
line. Plain numeric members are read with `np.load(allow_pickle=False)`.
"""
from __future__ import annotations

import io
import pickletools
import zipfile

import numpy as np

from dcorr.manifests.errors import DcorrError

ALLOWED = {("numpy.core.multiarray", "_reconstruct"): "reconstruct", ("numpy._core.multiarray", "_reconstruct"):
           "reconstruct", ("numpy", "ndarray"): "ndarray", ("numpy", "dtype"): "dtype",
           ("numpy.core.multiarray", "scalar"): "scalar", ("numpy._core.multiarray", "scalar"): "scalar"}
MAX_MEMBER = 256 << 20


class NpzError(DcorrError):
    pass


class _Mark:
    pass


class _Partial:
    """An array or dtype being rebuilt: REDUCE made it, BUILD gives its state."""

    def __init__(self, kind: str, args: tuple):
        self.kind, self.args, self.value = kind, args, None


def _dtype(args: tuple, state=None) -> np.dtype:
    dt = np.dtype(str(args[0]))
    if state is not None and len(state) > 1 and state[1] in ("<", ">") and dt.itemsize > 1:
        dt = dt.newbyteorder(state[1])
    return dt


def _array(state: tuple) -> np.ndarray:
    _, shape, dt, fortran, data = state
    dt = dt.value if isinstance(dt, _Partial) else dt
    if dt.hasobject:
        out = np.empty(len(data), dtype=object)
        out[:] = [_final(x) for x in data]
        return out.reshape(shape, order="F" if fortran else "C")
    return np.frombuffer(bytes(data), dtype=dt).reshape(shape, order="F" if fortran else "C").copy()


def _final(v):
    if isinstance(v, _Partial):
        return v.value
    if isinstance(v, tuple):
        return tuple(_final(x) for x in v)
    if isinstance(v, list):
        return [_final(x) for x in v]
    return v


def _reduce(fn, args):
    if fn == "dtype":
        p = _Partial("dtype", args)
        p.value = _dtype(args)
        return p
    if fn == "reconstruct":
        return _Partial("array", args)
    if fn == "scalar":
        dt = args[0].value if isinstance(args[0], _Partial) else args[0]
        return np.frombuffer(bytes(args[1]), dtype=dt)[0].item()
    raise NpzError(f"refused pickle call {fn!r}")


def _build(obj, state):
    if isinstance(obj, _Partial) and obj.kind == "dtype":
        obj.value = _dtype(obj.args, state)
    elif isinstance(obj, _Partial) and obj.kind == "array":
        obj.value = _array(state)
    else:
        raise NpzError("refused BUILD on a non-numpy object")
    return obj


_CONST = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False, "EMPTY_TUPLE": (), "EMPTY_LIST": None,
          "EMPTY_DICT": None}
_SKIP = {"PROTO", "FRAME", "MEMOIZE", "BINPUT", "LONG_BINPUT", "PUT", "STOP"}
_PUSH_ARG = {"BININT", "BININT1", "BININT2", "LONG1", "LONG4", "BINFLOAT", "SHORT_BINUNICODE", "BINUNICODE",
             "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8", "SHORT_BINSTRING", "BINSTRING", "INT", "LONG"}


def _pop_mark(stack: list) -> list:
    for k in range(len(stack) - 1, -1, -1):
        if isinstance(stack[k], _Mark):
            items = stack[k + 1:]
            del stack[k:]
            return items
    raise NpzError("malformed pickle (no MARK)")


def _push(name, arg, stack, memo):
    stack.append(arg.encode("latin-1") if name in ("SHORT_BINSTRING", "BINSTRING") else arg)


def _const(name, arg, stack, memo):
    stack.append([] if name == "EMPTY_LIST" else {} if name == "EMPTY_DICT" else _CONST[name])


def _mark(name, arg, stack, memo):
    stack.append(_Mark())


def _sequence(name, arg, stack, memo):
    items = _pop_mark(stack)
    stack.append(tuple(items) if name == "TUPLE" else list(items))


def _tuple_n(name, arg, stack, memo):
    n = int(name[-1])
    items = stack[-n:]
    del stack[-n:]
    stack.append(tuple(items))


def _append(name, arg, stack, memo):
    items = [stack.pop()] if name == "APPEND" else _pop_mark(stack)
    stack[-1].extend(items)


def _setitems(name, arg, stack, memo):
    items = stack[-2:] if name == "SETITEM" else _pop_mark(stack)
    if name == "SETITEM":
        del stack[-2:]
    stack[-1].update(zip(items[::2], items[1::2], strict=True))


def _global(name, arg, stack, memo):
    mod, attr = arg.split(" ", 1) if name == "GLOBAL" else stack[-2:]
    if name == "STACK_GLOBAL":
        del stack[-2:]
    if (mod, attr) not in ALLOWED:
        raise NpzError(f"refused pickle global {mod}.{attr} (only numpy arrays and plain data are read)")
    stack.append(ALLOWED[(mod, attr)])


def _reduce_op(name, arg, stack, memo):
    args = stack.pop()
    stack.append(_reduce(stack.pop(), args))


def _build_op(name, arg, stack, memo):
    state = stack.pop()
    stack.append(_build(stack.pop(), state))


def _get(name, arg, stack, memo):
    stack.append(memo[arg])


# the opcodes a numpy object array's pickle uses, each rebuilding data only; any other is refused
OPS = {**dict.fromkeys(_PUSH_ARG, _push), **dict.fromkeys(_CONST, _const), "MARK": _mark,
       **dict.fromkeys(("TUPLE", "LIST"), _sequence), **dict.fromkeys(("TUPLE1", "TUPLE2", "TUPLE3"), _tuple_n),
       **dict.fromkeys(("APPEND", "APPENDS"), _append), **dict.fromkeys(("SETITEM", "SETITEMS"), _setitems),
       **dict.fromkeys(("GLOBAL", "STACK_GLOBAL"), _global), "REDUCE": _reduce_op, "BUILD": _build_op,
       **dict.fromkeys(("BINGET", "LONG_BINGET", "GET"), _get)}


def _step(name: str, arg, stack: list, memo: dict) -> None:
    if name not in OPS:
        raise NpzError(f"refused pickle opcode {name}")
    OPS[name](name, arg, stack, memo)


def load_pickle_data(data: bytes):
    """The value a numpy object-array pickle describes, built from data only."""
    stack: list = []
    memo: dict = {}
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name in _SKIP:
                if op.name == "MEMOIZE":
                    memo[len(memo)] = stack[-1]
                elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
                    memo[arg] = stack[-1]
                continue
            _step(op.name, arg, stack, memo)
    except (ValueError, IndexError, KeyError, TypeError, AttributeError) as e:
        raise NpzError(f"malformed pickle ({type(e).__name__}: {e})") from None
    if len(stack) != 1:
        raise NpzError("malformed pickle (stack)")
    return _final(stack[0])


def _member(raw: bytes, name: str):
    f = io.BytesIO(raw)
    version = np.lib.format.read_magic(f)
    if version not in ((1, 0), (2, 0)):
        raise NpzError(f"member {name}: .npy format {version} is not read")
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    _, _, dtype = read(f)  # the header only
    if not dtype.hasobject:
        return np.load(io.BytesIO(raw), allow_pickle=False)
    return load_pickle_data(raw[f.tell():])


def read_npz(path: str) -> dict:
    """{member name: array or object} of an .npz, never unpickling."""
    from dcorr.manifests.store import open_regular

    out = {}
    try:
        with open_regular(path) as fh, zipfile.ZipFile(fh) as z:
            for info in z.infolist():
                if info.file_size > MAX_MEMBER:
                    raise NpzError(f"{path}: member {info.filename} is {info.file_size} bytes (limit {MAX_MEMBER})")
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                out[name] = _member(z.read(info), name)
    except zipfile.BadZipFile as e:
        raise NpzError(f"{path}: not an .npz ({e})") from None
    except NpzError as e:
        raise NpzError(f"{path}: {e}") from None
    except ValueError as e:
        raise NpzError(f"{path}: unreadable member ({e})") from None
    return out


__all__ = ["NpzError", "load_pickle_data", "read_npz"]
