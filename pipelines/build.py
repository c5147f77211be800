"""`dcorr build`: plan work units from sources, run them in a process pool, summarise.

reader (sources.probe + pairs) → units → workers (datagen.worker.run_unit, each writes its own
shard + manifest) → this process only tracks progress and writes DIR/dataset.json.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from dcorr.datagen.filters import FILTERS, FilterConf
from dcorr.datagen.matchers import LEARNED, MatcherConf, resolve
from dcorr.datagen.pairs import PairConf, chunk_pairs, select_pairs
from dcorr.datagen.sources import SourceSpec, discover, probe, source_id
from dcorr.datagen.worker import Unit, UnitConf, record_source_failure, run_unit
from dcorr.datagen.writer import unit_done
from dcorr.manifests.schema import SCHEMA_VERSION, dcorr_version


@dataclass(frozen=True)
class BuildConf:
    sources: tuple[str, ...]
    unit: UnitConf = field(default_factory=lambda: UnitConf(MatcherConf(), FilterConf()))
    pairs: PairConf = field(default_factory=PairConf)
    unit_pairs: int = 128  # pairs per work unit (one unit → one manifest, usually one shard)
    domain: str = ""
    sfm: bool = False  # run pycolmap SfM on image folders / videos first and use it as GT
    sfm_stride: int = 10  # videos: frames given to SfM

    weight: float = 1.0  # mixtures: relative sampling weight of this part's shards in the loader

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Mixture:
    """Several build parts (each: sources, domain, matcher, filter, pair options, weight) into one
    dataset, as a DiverseCorr-style spec file describes (`dcorr build --spec FILE.toml`)."""

    parts: tuple[BuildConf, ...]

    def to_json(self) -> dict:
        return {"mixture": [p.to_json() for p in self.parts]}


class BuildError(RuntimeError):
    """A build that cannot start (bad option, config clash with an existing DIR)."""


def validate(conf: BuildConf) -> BuildConf:
    name = resolve(conf.unit.matcher.name)
    if conf.unit.filter.name not in FILTERS:
        raise BuildError(f"unknown filter {conf.unit.filter.name!r}; known: {', '.join(sorted(FILTERS))}")
    if conf.unit.filter.name == "pruner":
        ck = conf.unit.filter.checkpoint
        if not ck or not Path(ck).is_file():
            raise BuildError(f"--filter pruner needs --checkpoint pointing at a fine-tuned pruner (got {ck!r})")
    if conf.unit_pairs < 1:
        raise BuildError("--unit-pairs must be >= 1")
    if name in LEARNED:  # fail now, with the path, not after kornia's download retries in every worker
        from dcorr.datagen import weights

        try:
            weights.resolve(name, conf.unit.matcher.weights)
        except weights.MissingWeights as e:
            raise BuildError(str(e)) from None
    return replace(conf, unit=replace(conf.unit, matcher=replace(conf.unit.matcher, name=name)))


def plan(conf: BuildConf, out: Path, first: int = 0, quiet: bool = False) -> tuple[list[Unit], list[tuple[Unit, str, str]]]:
    """Units to run, plus sources that failed to plan (unit, status, error). Cheap: no decoding.
    first: index of this part's first source (source ids stay unique across a mixture's parts)."""
    units, failed = [], []
    for k, spec in enumerate(discover(list(conf.sources)), start=first):
        sid = source_id(k, spec)
        placeholder = Unit(f"{sid}-u00000", spec, sid, conf.domain, ())
        if spec.kind == "invalid":
            failed.append((placeholder, "no_media", spec.error))
            continue
        try:
            if conf.sfm and spec.kind in ("images", "video"):
                spec = _sfm_source(spec, sid, out, conf, quiet)
            if spec.kind == "colmap":  # → a posed JSON with covisibility pairs, kept beside the dataset
                from dcorr.datagen.importers import colmap_to_posed

                posed_json = out / "sources" / f"{sid}.posed.json"
                stats = colmap_to_posed(spec.path, spec.files[0], posed_json, min_covisible=conf.pairs.min_covisible)
                spec = SourceSpec("posed", str(posed_json))
                placeholder = Unit(f"{sid}-u00000", spec, sid, conf.domain, ())
                (out / "sources" / f"{sid}.colmap.json").write_text(json.dumps(stats, indent=2))
            info = probe(spec)
        except Exception as e:  # noqa: BLE001 - zero-byte, truncated, not a video at all
            failed.append((placeholder, "decode_error", f"{type(e).__name__}: {e}".strip()[:300]))
            continue
        if info.get("pairs") is not None:  # explicit pairs (stereo rigs, covisibility)
            pairs = info["pairs"]
            if conf.pairs.max_pairs is not None and len(pairs) > conf.pairs.max_pairs:
                import numpy as np

                keep = np.sort(np.random.default_rng(conf.unit.seed).choice(len(pairs), conf.pairs.max_pairs, replace=False))
                pairs = [pairs[k] for k in keep]
            pairs = sorted(pairs, key=lambda p: (p[1], p[0]))
        else:
            pairs = select_pairs(info["n_frames"], info.get("fps"), conf.pairs, conf.unit.seed)
        if not pairs:
            failed.append((placeholder, "too_few_frames", f"{info['n_frames']} frame(s): no pair possible"))
            continue
        for c, chunk in enumerate(chunk_pairs(pairs, conf.unit_pairs)):
            units.append(Unit(f"{sid}-u{c:05d}", spec, sid, conf.domain, tuple(chunk), info.get("fps")))
    return units, failed


def _sfm_source(spec: SourceSpec, sid: str, out: Path, conf: BuildConf, quiet: bool = False) -> SourceSpec:
    """Run (or reuse) pycolmap SfM for an image folder or video; returns a colmap spec."""
    from dcorr.datagen.importers import run_sfm, video_frames

    work = out / "sfm" / sid
    done = work / "model.json"
    if done.exists():
        info = json.loads(done.read_text())
        return SourceSpec("colmap", info["model"], (info["images_dir"],))
    frames = ([Path(f) for f in spec.files] if spec.kind == "images"
              else video_frames(Path(spec.path), out / "sfm" / f"{sid}-frames", conf.sfm_stride))
    model, images, stats = run_sfm(frames, work, sequential=spec.kind == "video", quiet=quiet,
                                   seed=conf.unit.seed)
    done.write_text(json.dumps({**stats, "model": str(model), "images_dir": str(images)}))
    return SourceSpec("colmap", str(model), (str(images),))


_QUEUE = None
_ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _init_worker(q):
    global _QUEUE
    _QUEUE = q


def _run(args):
    unit, uconf, out = args
    return unit.name, run_unit(unit, uconf, out, _QUEUE.put)


def _check_config(out: Path, conf: BuildConf) -> None:
    meta = out / "dataset.json"
    if meta.exists():
        old = json.loads(meta.read_text())
        if old.get("config") != json.loads(json.dumps(conf.to_json())):
            raise BuildError(f"{out} holds a dataset built with a different config; use a new --out or --overwrite")


def main(conf: BuildConf | Mixture, out: Path, workers: int | None = None, overwrite: bool = False,
         quiet: bool = False) -> dict:
    """Build (or resume) a dataset in `out`. Returns the summary also written to out/dataset.json."""
    parts = tuple(validate(p) for p in (conf.parts if isinstance(conf, Mixture) else (conf,)))
    conf = Mixture(parts) if isinstance(conf, Mixture) else parts[0]
    out = Path(out)
    if overwrite and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, conf)
    shutil.rmtree(out / ".tmp", ignore_errors=True)  # leftovers of a killed run: never visible, always redone
    tasks, weights, first = [], {}, 0
    for part in parts:
        units, failed = plan(part, out, first, quiet)
        first += len(discover(list(part.sources)))
        for unit, status, error in failed:
            if not unit_done(out, unit.name):
                record_source_failure(str(out), unit, part.unit, status, error)
        weights.update({u.source_id: part.weight for u in units})
        tasks += [(u, part.unit) for u in units if not unit_done(out, u.name)]
    _write_dataset_json(out, conf, done=False, weights=weights)
    if workers is None and any(p.unit.matcher.name in LEARNED and p.unit.matcher.device != "cpu" for p in parts):
        import torch

        workers = 1 if torch.cuda.is_available() else None  # one process owns the GPU and batches pairs
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks) or 1))
    total = sum(len(u.pairs) for u, _ in tasks)
    _execute(tasks, out, workers, total, quiet)
    shutil.rmtree(out / ".tmp", ignore_errors=True)
    return _write_dataset_json(out, conf, done=True, weights=weights)


def _execute(tasks: list[tuple[Unit, UnitConf]], out: Path, workers: int, total: int, quiet: bool) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cols = (TextColumn("[bold]build"), BarColumn(), MofNCompleteColumn(), TextColumn("pairs"),
            TextColumn("{task.fields[rate]} pairs/s"), TimeRemainingColumn())
    with Progress(*cols, disable=quiet, transient=False) as bar:
        task = bar.add_task("build", total=total, rate="-")
        if workers == 1:
            t0 = time.perf_counter()

            def advance(n):
                bar.advance(task, n)
                bar.update(task, rate=f"{bar.tasks[task].completed / (time.perf_counter() - t0):.1f}")

            for u, uconf in tasks:
                run_unit(u, uconf, str(out), advance)
            return
        # forkserver: workers fork from a clean server that has imported the worker once (webdataset
        # pulls in torch: ~1 s per spawned process), and never inherit this process's progress thread
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["dcorr.datagen.worker"])
        q = ctx.Queue()
        saved = {k: os.environ.get(k) for k in _ONE_THREAD}
        os.environ.update(_ONE_THREAD)  # read by the server's BLAS / OpenMP at import: one thread per worker
        try:
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(q,), maxtasksperchild=64)
        finally:
            for k, v in saved.items():
                os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        with pool:
            pending = pool.imap_unordered(_run, [(u, uconf, str(out)) for u, uconf in tasks])
            done = 0
            while done < len(tasks):
                try:
                    pending.next(timeout=0.2)
                    done += 1
                except mp.TimeoutError:
                    pass
                _drain(q, bar, task)
        _drain(q, bar, task)


def _drain(q, bar, task) -> None:
    n = 0
    while True:
        try:
            n += q.get_nowait()
        except Exception:  # noqa: BLE001 - queue.Empty from either queue kind
            break
    if n:
        bar.advance(task, n)
        t = bar.tasks[task]
        if t.elapsed:
            bar.update(task, rate=f"{t.completed / t.elapsed:.1f}")


def _write_dataset_json(out: Path, conf: BuildConf | Mixture, done: bool, weights: dict | None = None) -> dict:
    import pyarrow.compute as pc
    import pyarrow.dataset as ds

    counts: dict[str, int] = {}
    n_units = 0
    mdir = out / "manifests"
    if mdir.exists() and any(mdir.glob("*.parquet")):
        tab = ds.dataset(str(mdir), format="parquet").to_table(columns=["status"])
        vc = pc.value_counts(tab["status"]).to_pylist()
        counts = {d["values"]: d["counts"] for d in sorted(vc, key=lambda d: d["values"])}
        n_units = len(list(mdir.glob("*.parquet")))
    seed = (conf.parts[0] if isinstance(conf, Mixture) else conf).unit.seed
    summary = {"schema_version": SCHEMA_VERSION, "dcorr_version": dcorr_version(), "seed": seed,
               "source_weights": weights or {},
               "config": conf.to_json(), "complete": done, "units_done": n_units,
               "pairs_attempted": sum(counts.values()), "pairs_ok": counts.get("ok", 0), "status_counts": counts,
               "shards": sorted(p.name for p in (out / "shards").glob("*.tar")) if (out / "shards").exists() else []}
    tmp = out / ".dataset.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True))
    os.replace(tmp, out / "dataset.json")
    return summary


__all__ = ["BuildConf", "BuildError", "Mixture", "main", "plan", "SourceSpec"]
