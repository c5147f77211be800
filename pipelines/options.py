"""Options, stated once: on the config dataclasses' fields (`metadata={"flag": …, "help": …}`) of
`datagen/conf.py`, `model/conf.py` and `pipelines/conf.py`.

From those fields come every command's flags (Typer: `dcorr build`, `pretrain`, `finetune`, `eval`,
`ablate`), the spec file's keys, their types, ranges and defaults, the README's option tables, and
the nested config a flat {key: value} set of options makes. A field without a "flag" is not an
option (it keeps its default). Metadata keys: flag, help, min, max, min_nonzero, choices, pattern
(a regex accepted besides the choices), off (the negative of a bool flag), kind (override), cli /
spec (where the option appears), cmds (the commands that take it; on a nested config, its whole
subtree). Every value is checked here, whether it comes from the command line, a preset or a TOML
spec, so all refuse the same nonsense with the same sentence.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Optional

from dcorr.manifests.errors import DcorrError


class OptionError(DcorrError):
    """A value that does not fit its option; the message names the option (and the file)."""


@dataclass(frozen=True)
class Option:
    key: str  # spec key and Python name: num_corr
    path: tuple[str, ...]  # where the value lives in the config tree: ("unit", "matcher", "num_corr")
    kind: str  # int | float | str | bool | ints | range
    default: Any
    help: str
    optional: bool = False  # None allowed (the default is None)
    min: float | None = None
    max: float | None = None
    min_nonzero: float | None = None  # 0 (= off) or at least this
    choices: tuple[str, ...] | None = None
    cli: bool = True  # a command-line flag
    spec: bool = True  # a spec-file key
    off: str | None = None  # bools: the negative flag's name (default no-FLAG)
    pattern: Any = None  # strings: a compiled regex accepted besides `choices`
    cmds: tuple[str, ...] | None = None  # the commands that take it (None: every command of its tree)
    multiple: int | None = None  # ints: must be a multiple of this (what the model needs)

    def help_why(self) -> str:
        return " (the attention splits the channels over 4 heads)" if self.key == "channels" else ""

    @property
    def flag(self) -> str:
        return "--" + self.key.replace("_", "-")


def _kind(annotation: str) -> tuple[str, bool]:
    a = annotation.replace(" ", "")
    optional = "None" in a.split("|")
    if a.startswith("tuple[int"):
        return "ints", optional
    if a.startswith("tuple[float,float]"):
        return "range", optional
    if a.startswith("tuple[str"):
        return "strs", optional
    return a.split("|")[0], optional


def _for(md, cmd: str | None) -> bool:
    return cmd is None or "cmds" not in md or cmd in md["cmds"]


def collect(cls, path: tuple[str, ...] = (), cmd: str | None = None) -> list[Option]:
    """Options of a config dataclass tree, in field order (only those `cmd` takes, when given)."""
    hints = typing.get_type_hints(cls)
    out: list[Option] = []
    for f in dataclasses.fields(cls):
        md = f.metadata
        if not _for(md, cmd):
            continue
        if "flag" in md:
            kind, optional = _kind(f.type if isinstance(f.type, str) else str(f.type))
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            out.append(Option(md["flag"].replace("-", "_"), (*path, f.name), md.get("kind", kind), default, md["help"],
                              optional, md.get("min"), md.get("max"), md.get("min_nonzero"), md.get("choices"),
                              md.get("cli", True), md.get("spec", True), md.get("off"), md.get("pattern"),
                              md.get("cmds"), md.get("multiple")))
        elif dataclasses.is_dataclass(hints.get(f.name)):
            out += collect(hints[f.name], (*path, f.name), cmd)
    return out


def _number(opt: Option, v, where: str):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (opt.kind == "int" and isinstance(v, float)):
        raise OptionError(f"{where}{opt.key}: expected {'an integer' if opt.kind == 'int' else 'a number'}, got {v!r}")
    if not math.isfinite(v):
        raise OptionError(f"{where}{opt.key}: expected a finite number, got {v!r}")
    if (opt.min is not None and v < opt.min) or (opt.max is not None and v > opt.max):
        lo = "" if opt.min is None else f"≥ {opt.min:g}"
        hi = "" if opt.max is None else f"≤ {opt.max:g}"
        raise OptionError(f"{where}{opt.key}: {v!r} is out of range ({' and '.join(x for x in (lo, hi) if x)})")
    if opt.min_nonzero is not None and v != 0 and v < opt.min_nonzero:
        raise OptionError(f"{where}{opt.key}: {v!r} is out of range (0 for off, or ≥ {opt.min_nonzero:g})")
    if opt.multiple and v % opt.multiple:
        raise OptionError(f"{where}{opt.key}: {v!r} is not a multiple of {opt.multiple}{opt.help_why()}")
    return float(v) if opt.kind == "float" else int(v)


def _ints(opt: Option, v, where: str) -> tuple[int, ...]:
    if isinstance(v, str):
        if any(not x.strip() for x in v.split(",")):
            raise OptionError(f"{where}{opt.key}: an empty entry in {v!r} (comma-separated integers, e.g. 10,20,40)")
        try:
            v = [int(x) for x in v.split(",")]
        except ValueError:
            raise OptionError(f"{where}{opt.key}: expected comma-separated integers, got {v!r}") from None
    if not isinstance(v, (list, tuple)) or not v:
        raise OptionError(f"{where}{opt.key}: expected a non-empty list of integers, got {v!r}")
    return tuple(_number(dataclasses.replace(opt, kind="int"), x, where) for x in v)


def _range(opt: Option, v, where: str) -> tuple[float, float]:
    if isinstance(v, str):
        lo, colon, hi = v.partition(":")
        try:
            v = [float(lo), float(hi)] if colon else None
        except ValueError:
            v = None
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise OptionError(f"{where}{opt.key}: expected LO:HI, got {v!r}")
    lo, hi = (_number(dataclasses.replace(opt, kind="float"), x, where) for x in v)
    if lo > hi:
        raise OptionError(f"{where}{opt.key}: LO {lo:g} is above HI {hi:g}")
    return lo, hi


def check(opt: Option, v, where: str = ""):
    """A value for `opt` (from the CLI or a spec), converted, or OptionError. where: 'FILE: ' prefix."""
    if v is None:
        if opt.optional:
            return None
        raise OptionError(f"{where}{opt.key}: a value is required")
    if opt.kind in ("int", "float"):
        return _number(opt, v, where)
    if opt.kind == "bool":
        if not isinstance(v, bool):
            raise OptionError(f"{where}{opt.key}: expected true or false, got {v!r}")
        return v
    if opt.kind == "ints":
        return _ints(opt, v, where)
    if opt.kind == "range":
        return _range(opt, v, where)
    if opt.kind == "strs":
        return _strs(opt, v, where)
    return _str(opt, v, where)


def _strs(opt: Option, v, where: str) -> tuple[str, ...]:
    v = [v] if isinstance(v, str) else v
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) and x for x in v):
        raise OptionError(f"{where}{opt.key}: expected strings, got {v!r}")
    return tuple(v)


def _str(opt: Option, v, where: str) -> str:
    if not isinstance(v, str):
        raise OptionError(f"{where}{opt.key}: expected a string, got {v!r}")
    if opt.choices and v not in opt.choices and not (opt.pattern is not None and opt.pattern.match(v)):
        more = f" (or {opt.pattern.pattern})" if opt.pattern is not None else ""
        raise OptionError(f"{where}{opt.key}: {v!r} is not one of {', '.join(opt.choices)}{more}")
    return v


def make(cls, values: dict, path: tuple[str, ...] = (), cmd: str | None = None, **fixed):
    """The config dataclass tree for flat option values (keys of `collect(cls, cmd=cmd)`), defaults
    elsewhere. fixed: fields given directly (e.g. sources); dotted names reach nested configs
    (`**{"loader.mode": "finetune"}`)."""
    hints = typing.get_type_hints(cls)
    kw = {k: v for k, v in fixed.items() if "." not in k}
    for f in dataclasses.fields(cls):
        if f.name in kw or not _for(f.metadata, cmd):
            continue
        if "flag" in f.metadata:
            key = f.metadata["flag"].replace("-", "_")
            if key in values:
                kw[f.name] = values[key]
        elif dataclasses.is_dataclass(hints.get(f.name)):
            sub = {k.split(".", 1)[1]: v for k, v in fixed.items() if k.startswith(f"{f.name}.")}
            kw[f.name] = make(hints[f.name], values, (*path, f.name), cmd, **sub)
    return cls(**kw)


def checked(options: list[Option], values: dict, where: str = "") -> dict:
    """{key: value} → the same keys, each value checked and converted; an unknown key is one line."""
    by = {o.key: o for o in options}
    unknown = sorted(set(values) - set(by))
    if unknown:
        raise OptionError(f"{where}unknown option {unknown[0]!r}; known: {', '.join(by)}")
    return {k: check(by[k], v, where) for k, v in values.items()}


_PY = {"int": int, "float": float, "str": str, "bool": bool, "ints": str, "range": str, "strs": list[str]}


def typer_parameter(opt: Option, default=inspect.Parameter.empty, help_suffix: str = "") -> inspect.Parameter:
    """A keyword parameter carrying a Typer option for `opt` (for a generated command signature)."""
    import typer

    from rich.markup import escape

    kw: dict = {"help": escape(opt.help + help_suffix)}  # Rich would eat `[poselib]` as a style tag
    if opt.kind in ("int", "float") and opt.min is not None:
        kw["min"] = opt.min
    if opt.kind in ("int", "float") and opt.max is not None:
        kw["max"] = opt.max
    py = _PY[opt.kind]
    flag = opt.flag if opt.kind != "bool" else f"{opt.flag}/--{opt.off or 'no-' + opt.flag[2:]}"
    ann = Annotated[Optional[py] if (opt.optional or default is None) else py, typer.Option(flag, **kw)]
    shown = opt.default if default is inspect.Parameter.empty else default
    if opt.kind == "ints" and isinstance(shown, tuple):
        shown = ",".join(map(str, shown))
    if opt.kind == "range" and isinstance(shown, tuple):
        shown = f"{shown[0]:g}:{shown[1]:g}"
    if opt.kind == "strs" and isinstance(shown, tuple):
        shown = list(shown) or None
    return inspect.Parameter(opt.key, inspect.Parameter.KEYWORD_ONLY, default=shown, annotation=ann)


def shown_default(o: Option) -> str:
    d = o.default
    if o.kind == "strs":
        return ",".join(d) if d else "none"
    if isinstance(d, tuple):
        return ",".join(map(str, d)) if o.kind == "ints" else f"{d[0]:g}:{d[1]:g}"
    return "none" if d is None else ('""' if d == "" else f"{d:g}" if isinstance(d, float) else str(d))


def table(options: list[Option]) -> str:
    """A Markdown table of the options (README.md's tables are this, checked by a test)."""
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for o in options:
        rows.append(f"| `{o.flag}` | {shown_default(o)} | {o.help.replace('|', chr(92) + '|')} |")
    return "\n".join(rows)
