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


def protocols_table() -> str:
    """The protocols as a Markdown table (docs/benchmarks.md holds exactly this)."""
    rows = ["| protocol | estimator | threshold | confidence | cut-off | matcher input | reports first | reference |",
            "|---|---|---|---|---|---|---|---|"]
    for p in _load().values():
        th = f"{p.pose.threshold_px:g} px ÷ focal ({p.pose.focal_rule})" if p.pose.threshold_px is not None \
            else f"{p.pose.threshold:g} normalised"
        prob = "PoseLib's default" if p.pose.estimator == "poselib" else f"{p.pose.prob:g}"
        rows.append(f"| `{p.name}` | {p.pose.estimator} | {th} | {prob} | {p.pose.distance:g} | "
                    f"{f'long side {p.resize}' if p.resize else 'original size'} | {p.table.upper()} | {p.reference} |")
    return "\n".join(rows)


def protocol(name: str) -> Protocol:
    if name not in NAMES:
        raise DcorrError(f"--protocol {name!r}: one of {', '.join(NAMES)}")
    return _load()[name]


__all__ = ["NAMES", "Protocol", "protocol", "protocols_table"]
