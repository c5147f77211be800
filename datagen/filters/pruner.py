"""The bootstrap pruner as a build filter: a fine-tuned dcorr checkpoint scores the putative set
and keeps the matches whose full-size-verification distance (symmetric epipolar distance under the
pruner's Ê, network coordinates) is below a threshold. One model per worker process, cached.
Only the model's public entry point is used: `dcorr.model.load_pruner` + `Pruner.predict`."""
from __future__ import annotations

import numpy as np

_MODELS: dict[str, object] = {}


def _model(path: str):
    if path not in _MODELS:
        import torch

        from dcorr.model import load_pruner, pick_device

        torch.set_num_threads(1)  # one build worker per core
        _MODELS[path] = load_pruner(path, pick_device("auto"))
    return _MODELS[path]


def pruner_filter(corr: np.ndarray, K1, K2, conf, seed: int, sizes=None):
    from dcorr.manifests.geometry import network_coords

    from . import FilterResult

    if not conf.checkpoint:
        raise ValueError("--filter pruner needs --checkpoint RUN/last.ckpt (a fine-tuned pruner)")
    if len(corr) < 16:
        return FilterResult(np.zeros(len(corr), bool), error=f"fewer than 16 matches ({len(corr)})")
    known = K1 is not None and K2 is not None
    meta = {"normalisation": {"kind": "intrinsics" if known else "image_size"},
            "frames": [{"K": None if K1 is None else np.asarray(K1).tolist(),
                        "size": list(sizes[0]) if sizes else None},
                       {"K": None if K2 is None else np.asarray(K2).tolist(),
                        "size": list(sizes[1]) if sizes else None}]}
    dist, E = _model(conf.checkpoint).predict(network_coords(corr, meta))
    return FilterResult(dist < conf.pruner_th, model=E, model_kind="E" if known else "E_imgsize",
                        info={"pruner_th": conf.pruner_th})
