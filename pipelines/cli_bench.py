"""`dcorr benchmark`: matchers + filters, or pruner checkpoints, on a posed pair list under a paper's
protocol; the estimator options are the same generated ones `eval` takes (model/conf.py PoseConf)."""
from __future__ import annotations

import inspect
import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from dcorr.datagen.conf import MAX_LONG_SIDE
from dcorr.model.conf import PoseConf

from .app import app, local_out_path
from .benchmarks import NAMES
from .options import collect, typer_parameter

POSE_OPTIONS = collect(PoseConf)
MAX_NUM_CORR = 100_000  # --num-corr: far above any stored set (the build's --num-corr caps it at 2000 by default)
P = inspect.Parameter


def pose_given(kw: dict) -> dict:
    """The estimator options given on the command line, each checked as every option is (finite, in
    range), by PoseConf field (None: the protocol's)."""
    from .options import check

    given = {}
    for o in POSE_OPTIONS:
        v = kw.pop(o.key, None)
        given[o.path[-1]] = None if v is None else check(o, v)
    return given


def benchmark(**kw):
    """Score matchers + filters (--matcher M[+F]) and pruner checkpoints on every pair of a posed pair
    list under a paper's protocol: DIR/benchmark.json, per_pair.parquet, benchmark.png and the table."""
    from .benchmark import rows_from, run
    from .benchmark_report import table
    from .benchmarks import protocol

    from dcorr.manifests.reader import is_dataset

    source = kw.pop("source")
    proto = protocol(kw.pop("protocol"))
    rows = rows_from(kw.pop("matcher") or [], kw.pop("filter"), kw.pop("checkpoint") or [], kw.pop("putatives"),
                     dataset=is_dataset(source))
    given = pose_given(kw)
    upscale = kw.pop("upscale")
    if upscale is not None:
        proto = replace(proto, upscale=upscale)
    doc = run(source, rows, proto, kw.pop("out"), given, resize=kw.pop("resize"), seed=kw.pop("seed"),
              workers=kw.pop("workers"), device=kw.pop("device"), num_corr=kw.pop("num_corr"), quiet=kw.pop("quiet"))
    if kw.pop("as_json"):
        typer.echo(json.dumps(doc, indent=2))
        return
    typer.echo(table(doc))


def _signature() -> inspect.Signature:
    def opt(name, ann, default=P.empty):
        return P(name, P.KEYWORD_ONLY, default=default, annotation=ann)

    head = [
        opt("source", Annotated[str, typer.Option(help="a posed JSON with explicit pairs (dcorr import pairs / "
                                                  "megadepth-npz / hdf5 …) or any dcorr source with GT")]),
        opt("matcher", Annotated[Optional[list[str]], typer.Option(help="a row MATCHER[+FILTER] (repeatable), e.g. "
                                                                   "sift-nn+ransac, xfeat-lighterglue+none")], None),
        opt("filter", Annotated[str, typer.Option(help="the filter of --matcher rows that name none: none | "
                                                  "ransac")], "ransac"),
        opt("checkpoint", Annotated[Optional[list[Path]], typer.Option(help="a fine-tuned pruner row (repeatable): "
                                                                       "RANSAC on its predicted inliers")], None),
        opt("putatives", Annotated[str, typer.Option(help="the matcher whose putatives the pruner rows prune")],
            "sift-nn"),
        opt("protocol", Annotated[str, typer.Option(help=" | ".join(NAMES) + ": estimator, threshold rule, "
                                                    "matcher input size, AUC or mAP first")], "superglue"),
        opt("out", Annotated[Path, typer.Option(parser=local_out_path, help="benchmark folder (builds under DIR/data "
                                                "are reused)")]),
        opt("resize", Annotated[Optional[int], typer.Option(min=0, max=MAX_LONG_SIDE, help="matcher input long "
                                                            "side (px; 0 = original; default: the protocol's)")], None),
        opt("upscale", Annotated[Optional[bool], typer.Option("--upscale/--no-upscale", help="enlarge images smaller "
                                                              "than --resize (default: the protocol's)")], None),
        opt("num_corr", Annotated[int, typer.Option(min=0, max=MAX_NUM_CORR, help="pruner rows: N putatives per pair "
                                                    "(0: every one, as OANet, CLNet and the paper prune)")], 0),
        opt("seed", Annotated[int, typer.Option(min=0)], 0),
        opt("workers", Annotated[Optional[int], typer.Option(min=1, help="build processes")], None),
        opt("device", Annotated[str, typer.Option(help="auto | cpu | cuda[:N]")], "auto"),
    ]
    pose = [typer_parameter(o, default=None, help_suffix=" (default: the protocol's)") for o in POSE_OPTIONS]
    tail = [opt("as_json", Annotated[bool, typer.Option("--json", help="print benchmark.json")], False),
            opt("quiet", Annotated[bool, typer.Option(help="no progress bars")], False)]
    return inspect.Signature(head + pose + tail)


benchmark.__signature__ = _signature()
app.command()(benchmark)
