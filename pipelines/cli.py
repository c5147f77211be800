"""The dcorr command line: thin Typer commands that call one function each.

`dcorr build`'s options are generated from the build config dataclasses (`options.collect`), so
the flags, the spec file's keys, their defaults and ranges have one home. Training commands take a
`--preset` (presets.py) and override its values. Every user mistake ends as one `error:` line.
"""
from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import app, fail, main
from .conf import BuildConf, ExecConf
from .options import collect, shown_default, typer_parameter

BUILD_OPTIONS = [o for o in collect(BuildConf) if o.cli]
EXEC_OPTIONS = collect(ExecConf)
DEFAULT_SOURCE = "synthetic:default"


def _shown(o) -> str:
    d = shown_default(o)
    return "" if d in ("none", '""') else f" (default {d})"


def build(**kw):
    """Match frame pairs from videos / image folders / posed and synthetic scenes into WebDataset
    shards + Parquet manifests. No --source and no --spec: the rendered scene synthetic:default."""
    from .build import main as run
    from .spec import load_spec, make_conf

    source, spec, out = kw.pop("source"), kw.pop("spec"), kw.pop("out")
    overwrite, quiet = kw.pop("overwrite"), kw.pop("quiet")
    ex = ExecConf(**{o.key: kw.pop(o.key) for o in EXEC_OPTIONS if kw.get(o.key) is not None})
    given = {k: v for k, v in kw.items() if v is not None}
    if source and spec:
        fail("give --source (repeatable) or --spec FILE.toml, not both")
    if spec:
        extra = sorted(set(given) - {"seed"})
        if extra:
            fail(f"with --spec the file holds the build options; --{extra[0].replace('_', '-')} belongs in it")
        conf = load_spec(spec, **({"seed": given["seed"]} if "seed" in given else {}))
    else:
        conf = make_conf(source or [DEFAULT_SOURCE], **given)
    summary = run(conf, out, overwrite=overwrite, quiet=quiet, execution=ex)
    c = summary["status_counts"]
    skipped = {k: v for k, v in c.items() if k != "ok"}
    typer.echo(f"{out}: {summary['pairs_ok']} ok pairs of {summary['pairs_attempted']} attempted, "
               f"{len(summary['shards'])} shards" + (f"; skipped: {json.dumps(skipped)}" if skipped else ""))
    if summary["pairs_attempted"] and not summary["pairs_ok"]:
        _nothing_built(out, skipped)


INPUT_ERRORS = {"decode_error", "no_media", "error", "too_few_frames"}  # the input itself, not what it shows


def _nothing_built(out: str, skipped: dict) -> None:
    """No ok pair: say why in the last line; when every pair failed for one input error (a broken
    video, a missing folder), that is the command failing (exit 1), not a dataset of skips."""
    from dcorr.manifests.reader import read_manifests

    reasons = {r["error"] for r in read_manifests(out, ["error"]).to_pylist()}
    status = next(iter(skipped))
    if len(skipped) == 1 and status in INPUT_ERRORS and len(reasons) == 1:
        fail(f"no pair was built: every one is {status} ({next(iter(reasons))})", code=1)
    typer.echo(f"no ok pair; why each was skipped: dcorr show {out} --status {status}")


def _build_signature() -> inspect.Signature:
    P = inspect.Parameter
    head = [
        P("out", P.KEYWORD_ONLY, annotation=Annotated[str, typer.Option(
            "--out", "-o", help="dataset folder or object-store URL (s3://…): empty, new, or a dataset to resume")]),
        P("source", P.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[list[str]], typer.Option(
            "--source", "-s",
            help="video file, folder, glob, posed JSON, colmap:MODEL[@IMAGES] or synthetic:NAME[@SCENE] "
            f"(repeatable; none: {DEFAULT_SOURCE})")]),
        P("spec", P.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[Path], typer.Option(
            help="TOML mixture: several sources, each with domain and options")]),
    ]
    data = [typer_parameter(o, default=None, help_suffix=_shown(o)) for o in BUILD_OPTIONS]
    exe = [typer_parameter(o, default=None, help_suffix=_shown(o)) for o in EXEC_OPTIONS]
    tail = [P("overwrite", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
                help="replace the dcorr dataset in --out (only dcorr's own files; anything else is refused)")]),
            P("quiet", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(help="no progress bar")])]
    return inspect.Signature(head + data + exe + tail)


build.__signature__ = _build_signature()
app.command()(build)


@app.command()
def verify(root: Annotated[str, typer.Argument(help="dataset folder or URL (s3://…)")],
           quick: Annotated[bool, typer.Option(help="keys only: shards ↔ manifests, no sample decoding")] = False):
    """Check shards against manifests and (unless --quick) every sample against the contract."""
    from dcorr.manifests.verify import verify as run

    rep = run(str(root), quick=quick)
    for n in rep.notes:
        typer.echo(f"note: {n}", err=True)
    for p in rep.problems[:50]:
        typer.echo(p)
    if len(rep.problems) > 50:
        typer.echo(f"… and {len(rep.problems) - 50} more")
    typer.echo(("ok: " if not rep.problems else f"{len(rep.problems)} problem(s): ") + rep.summary())
    raise typer.Exit(1 if rep.problems else 0)


@app.command()
def stats(
    roots: Annotated[list[str], typer.Argument(help="dataset folder(s) or URLs (s3://…)")],
    by: Annotated[str,
                  typer.Option(help="comma-separated manifest columns, e.g. matcher,source,gate,overlap")] = "matcher",
    as_json: Annotated[bool, typer.Option("--json", help="print JSON (stable keys, 4 decimals)")] = False,
    plot: Annotated[Optional[str], typer.Option(help="write a PNG (GT and estimated outlier-ratio histograms, "
                                                "status counts): a path or an object-store URL")] = None,
):
    """What datasets hold, from the manifests: pairs by status and gate, counts, outlier ratios (est. and GT)."""
    from dcorr.manifests import stats as st

    from .render import stats_plot, stats_table

    tab = st.load(roots)
    rep = st.compute(tab, [b for b in by.split(",") if b])
    if plot:
        plot = stats_plot(tab, plot, roots)
    if as_json:
        typer.echo(json.dumps(st.rounded(rep), indent=2, sort_keys=True))
        _notes(roots)
        return
    stats_table(rep, roots)
    if plot:
        typer.echo(f"plot: {plot}")
    _notes(roots)


def _notes(roots: list[str]) -> None:
    from dcorr.manifests.compact import COMPACT_AT
    from dcorr.manifests.reader import Dataset

    for r in roots:
        ds = Dataset(r)
        if not ds.complete:
            typer.echo(f"note: {r} is not finished (dataset.json complete: false): these are the units committed so "
                       "far", err=True)
        if (n := ds.uncompacted()) >= COMPACT_AT:
            typer.echo(f"note: {r} has {n} unit manifests not compacted: `dcorr compact {r}` makes reading them "
                       "faster", err=True)


def _list(root: str, sort, status, limit) -> None:
    from .show import list_keys

    rows = list_keys(root, sort, status, limit)
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    typer.echo(f"{'pair key':44} {'status':16} {'putative':>8} {'kept':>6} {'outl. GT':>8} {'outl. est':>9}  reason")
    for r in rows:
        typer.echo(f"{r['pair_key']:44} {r['status']:16} {r['n_putative'] or 0:>8} {r['n_kept'] or 0:>6} "
                   f"{fmt(r['outlier_ratio_gt']):>8} {fmt(r['outlier_ratio_est']):>9}  {r['error'] or ''}".rstrip())
    typer.echo(f"({len(rows)} shown; dcorr show {root} KEY --out pair.png draws one)")


def _said(res: dict) -> str:
    c = res["counts"]
    gt = f", GT outliers {100 * c['outlier_gt']:.1f} %" if c.get("outlier_gt") is not None else ""
    canvas = "" if res["images_found"] else "; source images not found: drawn on blank canvases"
    return (f"{res['path']}: {res['size'][0]}×{res['size'][1]}, {c['putative']} putative, {c['kept']} kept{gt}; "
            f"drawn {res['n_drawn']} ({'true/false under GT' if res['mode'] == 'gt' else 'kept/rejected'}){canvas}")


@app.command()
def show(
    root: Annotated[str, typer.Argument(help="dataset folder or URL")],
    key: Annotated[Optional[str], typer.Argument(help="pair key; none: list keys")] = None,
    out: Annotated[Optional[str], typer.Option(help="PNG to write (default KEY.png); a folder with --worst/--best; a "
                                               "path or an object-store URL")] = None,
    lines: Annotated[str, typer.Option(help="all (every putative) | kept (the kept set) | gt (the GT-true set); "
                                       "coloured by truth under GT")] = "all",
    max_lines: Annotated[int, typer.Option(min=1, help="draw at most this many matches (seeded sample)")] = 400,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    worst: Annotated[Optional[int], typer.Option(min=1,
                                                 help="draw the N pairs with the highest GT outlier ratio")] = None,
    best: Annotated[Optional[int], typer.Option(min=1,
                                                help="draw the N pairs with the lowest GT outlier ratio")] = None,
    sort: Annotated[Optional[str],
                    typer.Option(help="listing: sort by outlier_gt | outlier_est | n_putative | n_kept")] = None,
    status: Annotated[Optional[str], typer.Option(help="listing: only this status (ok, static, …)")] = None,
    limit: Annotated[int, typer.Option(min=1, help="listing: rows shown")] = 50,
):
    """Draw a pair (all putatives, true green / false red / unlabelled grey under GT), list keys, or draw extremes."""
    kw = dict(max_lines=max_lines, seed=seed, lines=lines)
    if worst or best:
        from .show import render_extremes

        for res in render_extremes(root, worst or best, bool(worst), out or "show", **kw):
            typer.echo(_said(res))
    elif key is None:
        _list(root, sort, status, limit)
    else:
        from .show import render

        typer.echo(_said(render(root, key, out or f"{key}.png", **kw)))


@app.command()
def compact(root: Annotated[str, typer.Argument(help="dataset folder or URL")]):
    """Merge the unit manifests — and the small compacted files a --compact-every build leaves — into few
    Parquet files (rows unchanged; builds do this at scale)."""
    from dcorr.manifests.compact import compact as run
    from dcorr.manifests.lease import hold

    with hold(root):
        rep = run(root)
    merged = f"; {rep['merged_compact']} small compacted files merged into one" if rep.get("merged_compact") else ""
    typer.echo(f"{root}: {rep['compacted_units']} unit manifests → {rep['files_written']} compacted file(s){merged}")


@app.command()
def card(root: Annotated[str, typer.Argument(help="a finished dataset folder or URL")],
         license: Annotated[str, typer.Option(help="the data's license (a Hub identifier: cc-by-4.0 …)")] = "other",
         name: Annotated[Optional[str], typer.Option(help="pretty name on the Hub")] = None):
    """Write DIR/README.md, the Hugging Face dataset card (features, configs, stats, provenance), and DIR/card.png."""
    from .card import card as run

    res = run(root, license, name)
    typer.echo(f"{res['readme']}: {res['pairs']} pairs; plot {res['plot']}\npublish the public files only: "
               f"{res['upload']}")


def refilter(**kw):
    """Re-filter an existing dataset's putatives into a new dataset (same keys, pairs and putatives; only the
    filter's decision changes): compare filters on identical matches with `stats SRC DST --by filter`."""
    from dcorr.datagen.conf import FilterConf, Runtime

    from .options import make
    from .refilter import refilter as run

    src, out, device = kw.pop("src"), kw.pop("out"), kw.pop("device")
    fconf = make(FilterConf, {k: v for k, v in kw.items() if v is not None})
    doc = run(src, out, fconf, Runtime(device=device))
    typer.echo(f"{out}: {doc['pairs_ok']} ok pairs re-filtered with {fconf.name}")


def _refilter_signature() -> inspect.Signature:
    P = inspect.Parameter
    from dcorr.datagen.conf import FilterConf

    head = [P("src", P.KEYWORD_ONLY, annotation=Annotated[str, typer.Argument(help="the dataset to re-filter")]),
            P("out", P.KEYWORD_ONLY, annotation=Annotated[str, typer.Option("--out", "-o", help="the new dataset")])]
    opts = [typer_parameter(o, default=None, help_suffix=_shown(o)) for o in collect(FilterConf)]
    dev = P("device", P.KEYWORD_ONLY, default="auto", annotation=Annotated[str, typer.Option(
        help="--filter pruner: auto | cpu | cuda[:N]")])
    return inspect.Signature(head + opts + [dev])


refilter.__signature__ = _refilter_signature()
app.command()(refilter)


@app.command(name="select")
def select_cmd(
    datasets: Annotated[list[str], typer.Argument(help="dataset folders or URLs")],
    select: Annotated[str, typer.Option("--select", help="e.g. 'domain=indoor,outdoor;matcher=sift-nn;"
                                        "outlier_gt=0.2:0.9;count=1000;seed=0'")],
    out: Annotated[Optional[str], typer.Option(help="write a subset file (for --subset): a path or an object-store "
                                               "URL")] = None,
    show_keys: Annotated[int, typer.Option(min=0, help="preview: print this many of the selected keys")] = 5,
):
    """Preview or save a subset of ok pairs chosen over the manifests (no rebuild, no shard reads)."""
    from dcorr.manifests.select import parse, select as run, write_subset

    sel = parse(select)
    if out is not None:
        doc = write_subset(list(datasets), sel, out, select)
        typer.echo(f"{out}: {doc['pairs']} pairs in {len(doc['shards'])} shards")
        return
    t = run(list(datasets), sel)
    by: dict = {}
    for d, m in zip(t["domain"].to_pylist(), t["matcher"].to_pylist(), strict=False):
        by[(d, m)] = by.get((d, m), 0) + 1
    typer.echo(json.dumps({"pairs": len(t), "by_domain_matcher": {f"{d or '-'}/{m}": n for (d, m),
                                                                  n in sorted(by.items())},
                           "first_keys": t["pair_key"].to_pylist()[:show_keys] if len(t) else []}))


from . import cli_bench, cli_import, cli_train  # noqa: E402, F401 - register their commands on `app`, after build's


__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
