"""`dcorr build`: validate, plan work units from sources, distribute them, summarise.

reader (sources.probe + pairs) → units → distributor (local pool or Ray; each unit's worker writes
its own shard + manifest) → this process tracks progress, compacts manifests as units accumulate
and writes DIR/dataset.json. Everything that can be checked (options, device, weights, the pruner
checkpoint, sources, --out) is checked before the first write into --out; what a resume must match
and repairs is in resume.py. --out is a folder or an object-store URL (s3://…).
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import asdict, replace
from pathlib import Path

from dcorr.datagen.filters import FILTERS
from dcorr.datagen.matchers import LEARNED, resolve
from dcorr.datagen.pairs import by_second, cap, chunk_pairs, select_pairs
from dcorr.datagen.sources import SourceSpec, discover, probe, source_id
from dcorr.datagen.worker import Unit, record_source_failure
from dcorr.manifests.errors import DcorrError, Interrupted
from dcorr.manifests.layout import DATASET_JSON, Layout, pair_key, source_row_key, unit_name, write_json
from dcorr.manifests.lease import hold
from dcorr.manifests.reader import Dataset, summary_doc
from dcorr.model.runtime import check_device, pick_device

from . import distribute, resume
from .conf import BuildConf, BuildError, ExecConf, Mixture
from .out_dir import prepare_out, remove_own

WORKER_MB = 250  # resident memory of one SIFT build worker at 640×480 (measured: bench/build_bench.py)



def validate(conf: BuildConf) -> BuildConf:
    name = resolve(conf.unit.matcher.name)
    if conf.unit.filter.name not in FILTERS:
        raise BuildError(f"unknown filter {conf.unit.filter.name!r}; known: {', '.join(sorted(FILTERS))}")
    if conf.unit.filter.name == "pruner":
        ck = conf.unit.filter.checkpoint
        if not ck or not Path(ck).is_file():
            raise BuildError(f"--filter pruner needs --checkpoint pointing at a fine-tuned pruner (got {ck!r})")
        from dcorr.datagen.filters.pruner import check_checkpoint

        check_checkpoint(ck)  # once, here: a bad file is one line, never rows of per-pair errors
    if conf.unit_pairs < 1:
        raise BuildError("--unit-pairs must be >= 1")
    if name in LEARNED:  # fail now, with the path, not after kornia's download retries in every worker
        from dcorr.datagen import weights

        try:
            weights.resolve(name, conf.unit.matcher.weights)
        except weights.MissingWeights as e:
            raise BuildError(str(e)) from None
    return replace(conf, unit=replace(conf.unit, matcher=replace(conf.unit.matcher, name=name)))


def _check_device(device: str) -> None:
    check_device(device)
    if device.startswith("cuda"):  # asked for CUDA: it must be there (torch only then)
        pick_device(device)


def _plan_source(conf: BuildConf, spec: SourceSpec, sid: str, out: str, quiet: bool):
    """→ (spec, info) ready to pair; may convert COLMAP / run SfM (written under DIR/sources, DIR/sfm)."""
    if conf.sfm and spec.kind in ("images", "video"):
        spec = _sfm_source(spec, sid, out, conf, quiet)
    if spec.kind == "colmap":  # → a posed JSON with covisibility pairs, kept beside the dataset
        from dcorr.datagen.importers import colmap_to_posed

        lay = Layout(out)
        lay.sources.mkdir(parents=True, exist_ok=True)
        posed_json = lay.source_json(sid, "posed")
        stats = colmap_to_posed(spec.path, spec.files[0], posed_json, min_covisible=conf.pairs.min_covisible)
        spec = SourceSpec("posed", str(posed_json))
        write_json(lay.source_json(sid, "colmap"), stats)
    return spec, probe(spec)


def _overlap_pairs(conf: BuildConf, spec: SourceSpec, info: dict) -> list[tuple[tuple[int, int], float]]:
    """--pairs overlap: stored covisibility overlaps (COLMAP, MegaDepth), else the depth-reprojection
    overlap of candidate pairs (explicit ones, or every pair of the stride-sampled frames)."""
    from dcorr.datagen.overlap import overlap
    from dcorr.datagen.pairs import in_range, overlap_candidates
    from dcorr.datagen.sources import views

    pc, seed = conf.pairs, conf.unit.seed
    lo, hi = pc.overlap
    explicit, stored = info.get("pairs"), info.get("overlap") or {}
    if explicit and stored:
        return in_range(explicit, lambda i, j: stored.get((i, j)), lo, hi, pc.max_pairs, seed)
    cands = explicit or overlap_candidates(info["n_frames"], info.get("fps"), pc)
    vs = views(spec, sorted({f for p in cands for f in p}), seed)
    score = lambda i, j: overlap(vs[i], vs[j]) if vs.get(i) and vs.get(j) else None  # noqa: E731
    return in_range(cands, score, lo, hi, pc.max_pairs, seed)


def _pairs(conf: BuildConf, spec: SourceSpec, info: dict) -> list[tuple[tuple[int, int], float | None]]:
    """(pair, overlap or None), sorted by (j, i)."""
    if conf.pairs.mode == "overlap":
        return _overlap_pairs(conf, spec, info)
    if info.get("pairs") is not None:  # explicit pairs (stereo rigs, covisibility)
        stored = info.get("overlap") or {}
        return [(p, stored.get(p)) for p in by_second(cap(info["pairs"], conf.pairs.max_pairs, conf.unit.seed))]
    return [(p, None) for p in select_pairs(info["n_frames"], info.get("fps"), conf.pairs, conf.unit.seed)]


def plan(conf: BuildConf, out: str, first: int = 0, quiet: bool = False,
         specs: list[SourceSpec] | None = None) -> tuple[list[Unit], list[tuple[Unit, str, str]]]:
    """Units to run, plus sources that failed to plan (unit, status, error). Cheap: no decoding.
    first: index of this part's first source (source ids stay unique across a mixture's parts)."""
    units, failed = [], []
    for k, spec in enumerate(specs if specs is not None else discover(list(conf.sources)), start=first):
        sid = source_id(k, spec)
        placeholder = Unit(unit_name(sid, 0), spec, sid, conf.domain, ())
        if spec.kind == "invalid":
            failed.append((placeholder, spec.status or "no_media", spec.error))
            continue
        try:
            spec, info = _plan_source(conf, spec, sid, out, quiet)
            pairs = _pairs(conf, spec, info)
        except DcorrError as e:  # a malformed source (posed JSON, importer, pairs): its own sentence
            failed.append((placeholder, "error", str(e)[:400]))
            continue
        except Exception as e:  # noqa: BLE001 - zero-byte, truncated, not a video at all
            failed.append((placeholder, "decode_error", f"{type(e).__name__}: {e}".strip()[:300]))
            continue
        if not pairs:
            why = (f"no candidate pair has an overlap in {conf.pairs.overlap[0]}:{conf.pairs.overlap[1]}"
                   if conf.pairs.mode == "overlap" else f"{info['n_frames']} frame(s): no pair possible")
            failed.append((placeholder, "too_few_frames", why))
            continue
        for c, chunk in enumerate(chunk_pairs(pairs, conf.unit_pairs)):
            units.append(Unit(unit_name(sid, c), spec, sid, conf.domain, tuple(p for p, _ in chunk), info.get("fps"),
                              tuple(o for _, o in chunk)))
    return units, failed


def _sfm_source(spec: SourceSpec, sid: str, out: str, conf: BuildConf, quiet: bool = False) -> SourceSpec:
    """Run (or reuse) pycolmap SfM for an image folder or video; returns a colmap spec."""
    from dcorr.datagen.importers import run_sfm, video_frames
    from dcorr.manifests.reader import local_path

    lay = Layout(out)
    work = lay.sfm_work(sid)
    done = work / "model.json"
    if done.exists():
        info = json.loads(done.read_text())
        return SourceSpec("colmap", local_path(info["model"], str(done), "model"),
                          (local_path(info["images_dir"], str(done), "images_dir"),))
    frames = ([Path(f) for f in spec.files] if spec.kind == "images"
              else video_frames(Path(spec.path), lay.sfm_frames(sid), conf.sfm_stride))
    model, images, stats = run_sfm(frames, work, sequential=spec.kind == "video", quiet=quiet,
                                   seed=conf.unit.seed)
    write_json(done, {**stats, "model": str(model), "images_dir": str(images)})
    return SourceSpec("colmap", str(model), (str(images),))


def main(conf: BuildConf | Mixture, out, workers: int | None = None, overwrite: bool = False,
         quiet: bool = False, execution: ExecConf | None = None) -> dict:
    """Build (or resume) a dataset in `out` (a folder or an object-store URL). Returns the summary
    also written to out/dataset.json."""
    ex = execution or ExecConf(workers=workers)
    parts = tuple(validate(p) for p in (conf.parts if isinstance(conf, Mixture) else (conf,)))
    conf = Mixture(parts) if isinstance(conf, Mixture) else parts[0]
    _check_device(ex.device)
    if ex.executor == "ray":  # a missing extra is a failed start: before anything is written
        from .ray_executor import import_ray

        import_ray()
    out = str(out)
    part_specs = [discover(list(p.sources)) for p in parts]  # a missing source stops here, before any write
    _check_remote(out, parts, ex)
    prepare_out(out, [s for specs in part_specs for s in specs], overwrite, tuple(x for p in parts for x in p.sources))
    prints = resume.fingerprints(part_specs)
    try:
        with hold(out, new=True):
            if overwrite:  # under the lock: never under a running build's feet; only dcorr's own members
                remove_own(out)
            resume.check(out, conf, prints)
            resume.repair(out, quiet)
            return _build(conf, parts, part_specs, out, ex, quiet, prints)
    except OSError as e:  # disk full, read-only, storage gone: committed units stay, the rest is redone
        raise BuildError(f"{e.filename or out}: {e.strerror or e} (nothing half-written is visible; fix it and "
                         "re-run to resume)") from None


def _check_remote(out: str, parts, ex: ExecConf) -> None:
    if not Layout(out).remote or ex.executor != "ray":
        return
    if any(p.sfm for p in parts) or any(s.startswith("colmap:") for p in parts for s in p.sources):
        raise BuildError("--sfm and colmap: sources convert into a local folder: with --executor ray and an "
                         "object-store --out, run `dcorr import colmap` first and build from the posed JSON")


def _tasks(parts, part_specs, out: str, quiet: bool) -> tuple[list, dict]:
    planned, first = [], 0
    for part, specs in zip(parts, part_specs, strict=False):
        planned.append((part, *plan(part, out, first, quiet, specs)))
        first += len(specs)
    expected = {u.name: {pair_key(u.source_id, i, j) for i, j in u.pairs} for _, units, _ in planned for u in units}
    expected |= {u.name: {source_row_key(u.source_id)} for _, _, failed in planned for u, _, _ in failed}
    done = Dataset(out).complete_units(expected) if Layout(out).has_manifests() else set()
    tasks, weights = [], {}
    for part, units, failed in planned:
        for unit, status, error in failed:
            if unit.name not in done:
                record_source_failure(out, unit, part.unit, status, error)
        weights.update({u.source_id: part.weight for u in units})
        tasks += [(u, part.unit) for u in units if u.name not in done]
    return tasks, weights


class _Compacting:
    """The driver's progress hook: after every `every` committed units, merge the unit manifests,
    so a running or killed build never holds more than ~every + workers uncompacted files."""

    def __init__(self, out: str, advance, every: int):
        self.out, self.advance, self.every, self.since = out, advance, every, 0

    def __call__(self, n: int, units: int = 0) -> None:
        self.advance(n, units)
        self.since += units
        if self.every and self.since >= self.every:
            from dcorr.manifests.compact import compact

            compact(self.out)
            self.since = 0


def _build(conf, parts, part_specs, out: str, ex: ExecConf, quiet: bool, prints: list) -> dict:
    from dcorr.manifests.compact import COMPACT_AT, compact

    lay = Layout(out)
    shutil.rmtree(lay.tmp, ignore_errors=True)  # leftovers of a killed run: never visible, always redone
    _write_dataset_json(out, conf, done=False, execution=ex, prints=prints)
    tasks, weights = _tasks(parts, part_specs, out, quiet)
    _write_dataset_json(out, conf, done=False, weights=weights, execution=ex, prints=prints)
    total = sum(len(u.pairs) for u, _ in tasks)
    try:
        with distribute.progress_bar(total, len(tasks), quiet) as advance:
            hook = _Compacting(out, advance, ex.compact_every)
            distribute.EXECUTORS[ex.executor](tasks, out, _workers(parts, ex, len(tasks), quiet), hook, ex)
    except KeyboardInterrupt:
        n = len(Dataset(out).done_units()) if lay.has_manifests() else 0
        raise Interrupted(f"interrupted: {n} units committed in {out}; re-run the same command to resume") from None
    shutil.rmtree(lay.tmp, ignore_errors=True)
    if lay.has_manifests():
        compact(out, min_files=COMPACT_AT)
    return _write_dataset_json(out, conf, done=True, weights=weights, execution=ex, prints=prints)


def uses_model(parts) -> bool:
    """Does a part run a model (a learned matcher or the pruner filter): a CUDA consumer."""
    return any(p.unit.matcher.name in LEARNED or p.unit.filter.name == "pruner" for p in parts)


def _workers(parts, ex: ExecConf, n_tasks: int, quiet: bool = False) -> int:
    workers, cores = ex.workers, os.cpu_count() or 1
    if workers is None and ex.device != "cpu" and uses_model(parts):
        import torch

        workers = 1 if torch.cuda.is_available() else None  # one process owns the GPU and batches pairs
    if workers and workers > cores and not uses_model(parts):
        print(f"--workers {workers} is more than the {cores} cores: using {cores} (each SIFT worker holds "
              f"~{WORKER_MB} MB; more processes than cores only add memory)", file=sys.stderr)
        workers = cores
    return max(1, workers or cores)  # the executor runs min(workers, units) processes, the rest as threads


def _write_dataset_json(out: str, conf: BuildConf | Mixture, done: bool, weights: dict | None = None,
                        execution: ExecConf | None = None, prints: list | None = None) -> dict:
    seed = (conf.parts[0] if isinstance(conf, Mixture) else conf).unit.seed
    summary = summary_doc(out, conf.to_json(), seed, weights or {}, done,
                          execution=asdict(execution) if execution else None,
                          **{resume.FINGERPRINTS: prints or []})
    Layout(out).write_json(DATASET_JSON, summary)
    return summary


__all__ = ["main", "plan", "validate"]
