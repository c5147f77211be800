"""Evaluation protocols, one module each (glue-factory's layout): how a paper's reference code turns
matches into the numbers it prints. A protocol fixes the robust estimator and its threshold rule,
the matcher's input size, the triangulation cut-off of the E decomposition, and whether the table
reports pose AUC or OANet's mAP. `dcorr benchmark --protocol P` and `dcorr eval --protocol P` take
one; an option given on the command line overrides the protocol's value.

    superglue   SuperGlue's match_pairs.py: OpenCV RANSAC, 1 px of the resized image, AUC
    loftr       LoFTR's metrics.py: OpenCV RANSAC, 0.5 px of the original, float32, AUC
    oanet       OANet's test.py: OpenCV RANSAC at 1e-3 normalised, prob 0.999, mAP in 5° bins
    gluefactory glue-factory's MegaDepth-1500: PoseLib LO-RANSAC, 1 px with the cameras, AUC
Each module's docstring says what its reference's code does, line by line; every OpenCV protocol
runs OpenCV's default 1 000 iterations (none passes maxIters).
"""
from __future__ import annotations

from dcorr.manifests.errors import DcorrError

from .base import Protocol


def _load() -> dict[str, Protocol]:
    from . import gluefactory, loftr, oanet, superglue

    return {m.PROTOCOL.name: m.PROTOCOL for m in (superglue, loftr, oanet, gluefactory)}


NAMES = ("superglue", "loftr", "oanet", "gluefactory")


def threshold_text(pose) -> str:
    """How a protocol's threshold is stated in its tables and docs."""
    if pose.threshold_px is None:
        return f"{pose.threshold:g} normalised"
    where = "original" if pose.px_units == "original" else "the protocol's image"
    rule = "PoseLib's camera focals" if pose.estimator == "poselib" else (
        "mean(fx₀, fy₁)" if pose.focal_rule == "fx0fy1" else "mean(fx₀, fy₀, fx₁, fy₁)")
    return f"{pose.threshold_px:g} px ({where}) ÷ {rule}"


def protocols_table() -> str:
    """The protocols as a Markdown table (docs/benchmarks.md holds exactly this)."""
    rows = ["| protocol | estimator | threshold | confidence | iterations | K⁻¹x in | cut-off | matcher input "
            "| reports first | reference |", "|---|---|---|---|---|---|---|---|---|---|"]
    for p in _load().values():
        poselib = p.pose.estimator == "poselib"
        prob = "PoseLib's default" if poselib else f"{p.pose.prob:g}"
        iters = "PoseLib's default" if poselib else (f"{p.pose.max_iters}" if p.pose.max_iters else "OpenCV's 1000")
        side = (f"long side {p.resize}{', enlarging' if p.upscale else ''}, "
                f"{'cv2.INTER_LINEAR' if p.resize_interp == 'linear' else 'INTER_AREA shrinking'}") if p.resize \
            else "original size"
        cut = "none (PoseLib)" if poselib else f"{p.pose.distance:g}"
        rows.append(f"| `{p.name}` | {p.pose.estimator} | {threshold_text(p.pose)} | {prob} | {iters} | "
                    f"{p.pose.precision} | {cut} | {side} | {p.table.upper()} | {p.reference} |")
    return "\n".join(rows)


def protocols_details() -> str:
    """What each reference's code does, line by line: the protocol modules' docstrings (docs/benchmarks.md)."""
    import importlib

    out = []
    for name in NAMES:
        doc = importlib.import_module(f"{__name__}.{name}").__doc__.strip()
        out.append(f"**`{name}`** — {doc}")
    return "\n\n".join(out)


def protocol(name: str) -> Protocol:
    if name not in NAMES:
        raise DcorrError(f"--protocol {name!r}: one of {', '.join(NAMES)}")
    return _load()[name]


__all__ = ["NAMES", "Protocol", "protocol", "protocols_details", "protocols_table", "threshold_text"]
