"""dcorr.manifests: the dataset format — folder layout, sample codec, manifest schema, reading —
plus verify, stats, select and compaction over it. The public names below are imported on first
use, so `dcorr.manifests.errors` (the one error base) costs nothing at import."""
from __future__ import annotations

import importlib

_LAZY = {"decode_sample": "codec", "encode_sample": "codec", "make_row": "codec", "table": "codec",
         "DatasetError": "errors", "DcorrError": "errors", "Layout": "layout", "Dataset": "reader",
         "open_dataset": "reader", "read_manifests": "reader", "MANIFEST_SCHEMA": "schema", "SCHEMA_VERSION": "schema",
         "dcorr_version": "schema"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)
