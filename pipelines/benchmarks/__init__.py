"""Evaluation protocols, one module each (glue-factory's layout): how a paper's reference code turns
matches into the numbers it prints. A protocol fixes the robust estimator and its threshold rule,
the matcher's input size, the triangulation cut-off of the E decomposition, and whether the table
reports pose AUC or OANet's mAP. `dcorr benchmark --protocol P` and `dcorr eval --protocol P` take
one; an option given on the command line overrides the protocol's value.

    superglue   SuperGlue's match_pairs.py: OpenCV RANSAC, 1 px ÷ mean focal, prob 0.99999, AUC
    loftr       LoFTR's metrics.py: OpenCV RANSAC, 0.5 px ÷ mean focal, prob 0.99999, AUC
    oanet       OANet's test.py: OpenCV RANSAC at 1e-3 normalised on the predicted inliers,
                OpenCV's default prob 0.999 and cut-off 50, mAP in 5° bins (and AUC)
    gluefactory glue-factory's MegaDepth-1500: PoseLib LO-RANSAC at 1 px, AUC
"""
from __future__ import annotations

from dcorr.manifests.errors import DcorrError

from .base import Protocol


def _load() -> dict[str, Protocol]:
    from . import gluefactory, loftr, oanet, superglue

    return {m.PROTOCOL.name: m.PROTOCOL for m in (superglue, loftr, oanet, gluefactory)}


NAMES = ("superglue", "loftr", "oanet", "gluefactory")


def protocol(name: str) -> Protocol:
    if name not in NAMES:
        raise DcorrError(f"--protocol {name!r}: one of {', '.join(NAMES)}")
    return _load()[name]


__all__ = ["NAMES", "Protocol", "protocol"]
