"""The dcorr command line: thin Typer commands that call one function each."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="dcorr: build, inspect and train on two-view correspondence datasets.")


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _ints(s: Optional[str]) -> Optional[tuple[int, ...]]:
    if not s:
        return None
    try:
        return tuple(int(x) for x in s.split(","))
    except ValueError:
        _fail(f"expected comma-separated integers, got {s!r}")


@app.command()
def build(
    source: Annotated[list[str], typer.Option("--source", "-s", help="video file, folder, glob, or synthetic:NAME (repeatable)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="dataset folder")],
    matcher: Annotated[str, typer.Option(help="sift-nn | sift-ratio | sift-mutual")] = "sift-nn",
    filter: Annotated[str, typer.Option("--filter", help="none | ransac")] = "ransac",
    workers: Annotated[Optional[int], typer.Option(help="processes (default: CPU count)")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    pairs: Annotated[str, typer.Option(help="sequential | exhaustive")] = "sequential",
    stride: Annotated[Optional[int], typer.Option(help="sample every STRIDE frames (default by fps)")] = None,
    gaps: Annotated[Optional[str], typer.Option(help="frame gaps, e.g. 10,20,40 (default by fps)")] = None,
    max_pairs: Annotated[Optional[int], typer.Option(help="cap pairs per source (seeded sample)")] = None,
    resize: Annotated[Optional[int], typer.Option(help="long side for matching (px)")] = None,
    num_corr: Annotated[int, typer.Option(help="max correspondences per pair")] = 2000,
    ransac_px: Annotated[float, typer.Option(help="RANSAC threshold (px)")] = 1.0,
    min_motion: Annotated[float, typer.Option(help="min median inlier motion (px), else 'static'")] = 2.0,
    min_matches: Annotated[int, typer.Option(help="min geometric inliers, else 'too_few_matches'")] = 30,
    unit_pairs: Annotated[int, typer.Option(help="pairs per work unit")] = 128,
    shard_maxcount: Annotated[int, typer.Option(help="samples per tar at most")] = 1000,
    shard_maxsize: Annotated[float, typer.Option(help="bytes per tar at most")] = 512e6,
    domain: Annotated[str, typer.Option(help="domain tag recorded in the manifest")] = "",
    overwrite: Annotated[bool, typer.Option(help="delete OUT first")] = False,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Match frame pairs from videos / image folders / scenes into WebDataset shards + Parquet manifests."""
    from dcorr.datagen.filters import FilterConf
    from dcorr.datagen.matchers import MatcherConf
    from dcorr.datagen.pairs import PairConf
    from dcorr.datagen.sources import SourceError
    from dcorr.datagen.worker import UnitConf
    from dcorr.pipelines.build import BuildConf, BuildError, main

    uconf = UnitConf(MatcherConf(name=matcher, num_corr=num_corr), FilterConf(name=filter, threshold_px=ransac_px),
                     resize=resize, min_motion_px=min_motion, min_matches=min_matches, seed=seed,
                     shard_maxcount=shard_maxcount, shard_maxsize=shard_maxsize)
    conf = BuildConf(tuple(source), uconf, PairConf(pairs, stride, _ints(gaps), max_pairs), unit_pairs, domain)
    try:
        summary = main(conf, out, workers=workers, overwrite=overwrite, quiet=quiet)
    except (SourceError, BuildError, ValueError) as e:
        _fail(str(e))
    c = summary["status_counts"]
    skipped = {k: v for k, v in c.items() if k != "ok"}
    typer.echo(f"{out}: {summary['pairs_ok']} ok pairs of {summary['pairs_attempted']} attempted, "
               f"{len(summary['shards'])} shards" + (f"; skipped: {json.dumps(skipped)}" if skipped else ""))


@app.command()
def verify(root: Annotated[Path, typer.Argument(help="dataset folder")]):
    """Check that shards and manifests agree and every tar is readable."""
    from dcorr.manifests.verify import verify as run

    if not root.exists():
        _fail(f"{root}: no such folder")
    problems = run(root)
    for p in problems:
        typer.echo(p)
    typer.echo("ok" if not problems else f"{len(problems)} problem(s)")
    raise typer.Exit(1 if problems else 0)


def main() -> None:  # python -m dcorr.pipelines.cli
    app()


if __name__ == "__main__":
    sys.exit(main())
