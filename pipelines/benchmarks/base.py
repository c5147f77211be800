"""A protocol's settings (the registry and one module per protocol: this package's __init__)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from dcorr.model.conf import PoseConf


@dataclass(frozen=True)
class Protocol:
    name: str
    pose: PoseConf
    resize: int  # the matcher's input long side (px; 0 = original size)
    table: str  # "auc" | "map": what the paper's table reports first
    reference: str  # where the settings come from
    upscale: bool = False  # images smaller than `resize` are enlarged to it (SuperGlue, LoFTR, glue-factory)
    resize_interp: str = "area"  # shrinking: cv2.INTER_AREA, or "linear" (cv2.resize's default: SuperGlue, LoFTR)
    matcher_side: dict = field(default_factory=dict)  # learned matcher → its input long side under this protocol

    def pose_with(self, given: dict) -> PoseConf:
        """The protocol's estimator settings with the options given on the command line (PoseConf field
        names; None = not given). A normalised threshold given alone replaces a pixel rule."""
        given = {k: v for k, v in given.items() if v is not None}
        if "threshold" in given and "threshold_px" not in given:
            given["threshold_px"] = None
        return replace(self.pose, **given)

    def matcher_options(self, matcher: str) -> dict:
        """Build options that run `matcher` as its authors do (datagen.matchers.AUTHORS), with this
        protocol's input size where its reference runs the matcher at it."""
        from dcorr.datagen.matchers import AUTHORS, resolve

        name = resolve(matcher)
        opts = dict(AUTHORS.get(name, {}))
        if name in self.matcher_side:
            opts["max_side"] = self.matcher_side[name]
        return opts
