"""The generated parts of README.md and docs/*.md: every command's option table (from the config
dataclasses, `options.py`) and the manifest schema (from `manifests/schema.py`). Each sits between
`<!-- NAME:start -->` and `<!-- NAME:end -->` in exactly one file; a test holds the files to them.

    python -m dcorr.pipelines.doc_blocks README.md docs/*.md     # rewrite the blocks in place
"""
from __future__ import annotations

import sys
from pathlib import Path


def blocks() -> dict[str, str]:
    from dcorr.manifests.schema import schema_table

    from .cli import BUILD_OPTIONS, EXEC_OPTIONS
    from .cli_bench import POSE_OPTIONS
    from .benchmarks import protocols_details, protocols_table
    from .cli_train import ablation_train_options
    from .conf import AblateConf
    from .options import collect, table
    from .presets import options

    both, _ = ablation_train_options()
    pose = {o.key for o in POSE_OPTIONS}
    own = [o for o in collect(AblateConf) if o.key not in pose]  # the estimator options: their own table
    return {"build-options": table(BUILD_OPTIONS), "exec-options": table(EXEC_OPTIONS),
            "pretrain-options": table(options("pretrain")), "finetune-options": table(options("finetune")),
            "eval-options": table(options("eval")), "pose-options": table(POSE_OPTIONS),
            "ablate-options": table(own) + "\n" + "\n".join(table(both).splitlines()[2:]),
            "manifest-schema": schema_table(), "protocols": protocols_table(),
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
