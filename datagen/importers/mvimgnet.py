"""MVImgNet → one posed JSON per object, for a spec to glob (`path = "mv/*.json"`).

Layout read: ROOT/<category>/<object>/images/*.jpg and ROOT/<category>/<object>/sparse/0/ (a COLMAP
model, binary or text) — objects are found at any depth as folders holding `sparse/0`. Each object
becomes <out>/<category>__<object>.json through the COLMAP importer: registered images only, pairs
by covisibility (≥ min_covisible shared points) with their overlap, and at most pairs_per_object
of them (a seeded sample, so the same call gives the same JSON); --max-objects stops after that many
imported objects (in sorted order). Broken objects (no model, too few
registered images, no covisible pair) are skipped with their reason; the summary counts them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dcorr.manifests.layout import write_json

from .colmap import colmap_to_posed
from .common import ImporterError


def objects(root: Path) -> list[Path]:
    """Object folders (holding sparse/0) under root, sorted."""
    return sorted(p.parent.parent for p in Path(root).rglob("sparse/0") if p.is_dir())


def _no_pairs_reason(stats: dict, min_covisible: int) -> str:
    """Why an object gave no pair: unsupported camera models (say which), else too little covisibility."""
    models = sorted({note.rsplit("camera model ", 1)[1].split()[0] for note in stats.get("skipped") or []
                     if "camera model" in note})
    if models:
        n = len(stats["skipped"])
        return f"camera model {', '.join(models)} not supported ({n} of {stats.get('registered')} images)"
    return f"no pair shares ≥ {min_covisible} 3-D points"


def _cap(doc_path: Path, n: int | None, seed: int) -> int:
    import json

    from dcorr.manifests.store import read_text

    doc = json.loads(read_text(doc_path))
    pairs, ov = doc.get("pairs") or [], doc.get("overlap") or []
    if n is not None and len(pairs) > n:
        keep = np.sort(np.random.default_rng(seed).choice(len(pairs), n, replace=False))
        doc["pairs"], doc["overlap"] = [pairs[k] for k in keep], [ov[k] for k in keep] if ov else ov
        write_json(doc_path, doc)
    return len(doc["pairs"])


def mvimgnet_to_posed(root: Path, out: Path, max_objects: int | None = None, pairs_per_object: int | None = None,
                      min_covisible: int = 50, seed: int = 0) -> dict:
    root, out = Path(root), Path(out)
    if out.resolve() == root.resolve() or root.resolve() in out.resolve().parents:
        raise ImporterError(f"--out {out} is inside the MVImgNet root {root}: dcorr never writes into its inputs "
                            "(the next scan would read the JSON files as data); give a folder outside it")
    found = objects(root)
    if not found:
        raise ImporterError(f"{root}: no object folder with sparse/0 (MVImgNet: <category>/<object>/sparse/0)")
    out.mkdir(parents=True, exist_ok=True)
    done, skipped, pairs = [], {}, 0
    for obj in found:
        if max_objects and len(done) >= max_objects:
            break
        name = "__".join(obj.relative_to(root).parts) or obj.name
        target = out / f"{name}.json"
        try:
            stats = colmap_to_posed(obj / "sparse" / "0", obj / "images", target, min_covisible=min_covisible)
            n = _cap(target, pairs_per_object, seed)
        except ImporterError as e:
            skipped[name] = str(e).split(": ", 1)[-1][:120]
            continue
        if n == 0:
            target.unlink()
            skipped[name] = _no_pairs_reason(stats, min_covisible)
            continue
        done.append(name)
        pairs += n
    reasons: dict[str, int] = {}
    for why in skipped.values():
        reasons[why] = reasons.get(why, 0) + 1
    return {"objects": len(done), "pairs": pairs, "skipped": len(skipped), "skip_reasons": reasons, "out": str(out)}
