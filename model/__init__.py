"""dcorr.model: correspondence encoders (CorrFormer, CLNet), CorrMAE pre-training, the iterative
pruner, losses and the field's metrics. Pure PyTorch (+ OpenCV for pose recovery in metrics); reads
data only through the dataset format (`dcorr.manifests`), never the data engine's internals.

Tensor layout follows the peers: features are (B, C, N, 1) so 1×1 Conv2d acts per correspondence;
correspondences are (B, N, 4) normalised coordinates [x1, y1, x2, y2].

The public names below are imported on first use, so `dcorr.model.conf` (the configs) costs no torch.
"""
from __future__ import annotations

import importlib

_LAZY = {"load_pruner": "checkpoint", "CorrMAE": "corrmae", "ENCODERS": "encoders", "Pruner": "pruner",
         "pick_device": "runtime", "CorrMAEConf": "conf", "PrunerConf": "conf", "PairDataset": "pairs",
         "pad_collate": "pairs"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)
