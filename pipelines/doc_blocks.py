"""The generated parts of README.md and docs/*.md: every command's option table (from the command
itself, as `--help` shows it: its own options and the generated ones of the config dataclasses,
`options.py`, each with the value it takes when not given), the manifest schema
(`manifests/schema.py`) and the protocols. Each sits between
`<!-- NAME:start -->` and `<!-- NAME:end -->` in exactly one file; a test holds the files to them.

    python -m dcorr.pipelines.doc_blocks README.md docs/*.md     # rewrite the blocks in place
"""
from __future__ import annotations

import sys
from pathlib import Path


def commands() -> dict[str, object]:
    """Every command of the `dcorr` app (a group's own options too: `weights`), by its name ("import pairs")."""
    import typer

    from . import cli  # noqa: F401 - registers every command
    from .app import app

    out: dict[str, object] = {}

    def walk(cmd, path):
        if path and cmd.params:
            out[" ".join(path)] = cmd
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, (*path, name))

    walk(typer.main.get_command(app), ())
    return out


def _names(p) -> str:
    if p.param_type_name == "argument":
        return f"`{(p.metavar or p.name).upper()}`"
    return " / ".join(f"`{o}`" for o in (*p.opts, *p.secondary_opts))


def _preset_options(cmd: str) -> dict:
    """option key → its default when the option is not given, where a preset or protocol decides it."""
    from .cli_bench import POSE_OPTIONS
    from .cli_train import ablation_train_options, preset_default
    from .presets import options

    if cmd in ("pretrain", "finetune", "eval"):
        return {o.key: f"{preset_default(cmd, o)}" + (" (the default preset's)" if cmd != "eval" else "")
                for o in options(cmd)}
    if cmd == "ablate":
        both, shared = ablation_train_options()
        pre = {o.key for o in options("pretrain")}
        ft = {o.key for o in options("finetune")}
        vals = {}
        for o in both:
            per = [f"{stage} {preset_default(stage, o)}" for stage, keys in (("pretrain", pre), ("finetune", ft))
                   if o.key in keys]
            vals[o.key] = "the preset's (default preset: " + ", ".join(per) + ")"
        vals.update({f"finetune_{o.key}": f"the preset's (default preset: {preset_default('finetune', o)})"
                     for o in shared})
        return vals
    if cmd == "benchmark":
        return {o.key: "the protocol's" for o in POSE_OPTIONS}
    return {}


def _default(p, preset: dict) -> str:
    from enum import Enum

    if p.name in preset and (p.default is None or p.default == ()):
        return preset[p.name]
    d = p.default
    if p.required:
        return "required"
    if d is None or d == () or d == []:
        return "none"
    if isinstance(d, Enum):
        d = d.value
    return ",".join(map(str, d)) if isinstance(d, (list, tuple)) else f"{d:g}" if isinstance(d, float) else str(d)


def command_table(name: str, cmd) -> str:
    """A Markdown table of one command's parameters as its --help has them, each with the value it
    takes when not given (a preset's, a protocol's, where those decide)."""
    preset = _preset_options(name)
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for p in cmd.params:
        if p.name == "help":
            continue
        text = (getattr(p, "help", None) or "").replace("|", "\\|").replace("\n", " ")
        rows.append(f"| {_names(p)} | {_default(p, preset)} | {text} |")
    return "\n".join(rows)


def blocks() -> dict[str, str]:
    from dcorr.manifests.schema import schema_table

    from .benchmarks import protocols_details, protocols_table

    tables = {f"cmd-{name.replace(' ', '-')}": command_table(name, cmd) for name, cmd in commands().items()}
    return {**tables, "manifest-schema": schema_table(), "protocols": protocols_table(),
            "protocol-details": protocols_details()}


def body(text: str, name: str) -> str | None:
    a, b = f"<!-- {name}:start -->\n", f"\n<!-- {name}:end -->"
    if a not in text:
        return None
    return text.split(a, 1)[1].split(b, 1)[0]


def rewrite(path: Path, want: dict[str, str]) -> bool:
    text = path.read_text()
    new = text
    for name, block in want.items():
        a, b = f"<!-- {name}:start -->\n", f"<!-- {name}:end -->"
        if a in new:
            head, rest = new.split(a, 1)
            new = head + a + block + "\n" + b + rest.split(b, 1)[1]
    if new != text:
        path.write_text(new)
    return new != text


if __name__ == "__main__":
    want = blocks()
    for p in sys.argv[1:]:
        if rewrite(Path(p), want):
            print(f"{p}: rewritten")
