"""`dcorr build`: validate, plan work units from sources, distribute them, summarise.

reader (sources.probe + pairs) → units → distributor (local pool or Ray; each unit's worker writes
its own shard + manifest) → this process only tracks progress and writes DIR/dataset.json.
Everything that can be checked is checked before the first write into --out.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from dcorr.datagen.filters import FILTERS
from dcorr.datagen.matchers import LEARNED, resolve
from dcorr.datagen.importers import ImporterError
from dcorr.datagen.pairs import PairConf, PairError, by_second, cap, chunk_pairs, select_pairs
from dcorr.datagen.sources import SourceSpec, discover, probe, source_id
from dcorr.datagen.sources.posed import PosedError
from dcorr.datagen.worker import Unit, UnitConf, record_source_failure
from dcorr.manifests.layout import LOCK, OWN, DatasetError, Layout, hold, unit_name, write_json
from dcorr.manifests.reader import Dataset, summary_doc

from . import distribute
from .out_dir import check_config as _check_config, prepare_out



@dataclass(frozen=True)
class BuildConf:
    sources: tuple[str, ...]
    unit: UnitConf = field(default_factory=UnitConf)
    pairs: PairConf = field(default_factory=PairConf)
    unit_pairs: int = field(default=128, metadata={"flag": "unit-pairs", "min": 1,
                                                   "help": "pairs per work unit (unit → one manifest + shard(s))"})
    domain: str = field(default="", metadata={"flag": "domain",
                                              "help": "tag recorded in the manifest (stats --by domain)"})
    sfm: bool = field(default=False, metadata={"flag": "sfm", "help":
                      "run pycolmap SfM on image folders / sampled video frames and use it as GT"})
    sfm_stride: int = field(default=10, metadata={"flag": "sfm-stride", "min": 1,
                                                  "help": "--sfm on videos: every Nth frame"})
    weight: float = field(default=1.0, metadata={"flag": "weight", "min": 0.0, "cli": False, "help":
                          "mixtures: relative sampling weight of this part's pairs in the loader (spec files)"})

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ExecConf:
    """How a build runs — recorded in dataset.json, never compared: resuming with other execution
    options is the same build, and the bytes do not depend on them."""

    workers: int | None = field(default=None, metadata={"flag": "workers", "min": 1, "spec": False,
                                                        "help": "local processes (default: CPU count; 1 on CUDA)"})
    device: str = field(default="auto", metadata={"flag": "device", "spec": False,
                                                  "help": "learned matchers / pruner filter: auto | cpu | cuda[:N]"})
    batch: int = field(default=8, metadata={"flag": "batch", "min": 1, "spec": False,
                                            "help": "learned matchers on CUDA: pairs per forward pass"})
    executor: str = field(default="local", metadata={"flag": "executor", "choices": ("local", "ray"), "spec": False,
                          "help": "local (process pool) | ray (a task per unit; --out on storage every node sees)"})
    ray_address: str | None = field(default=None, metadata={"flag": "ray-address", "spec": False, "help":
                                    "--executor ray: auto | HOST:PORT of a running cluster (default: a local one)"})
    gpus_per_task: float | None = field(default=None, metadata={"flag": "gpus-per-task", "min": 0.0, "spec": False,
                                                                "help":
                                        "--executor ray: GPU share per unit (default 1: learned matchers, CUDA)"})

    @property
    def runtime(self):
        from dcorr.datagen.matchers import Runtime

        return Runtime(self.device, self.batch)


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


def _check_device(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise BuildError("--device cuda asked for, but torch sees no CUDA device (use --device cpu or auto)")
    elif device not in ("auto", "cpu"):
        raise BuildError(f"--device {device!r}: auto, cpu or cuda[:N]")


def _plan_source(conf: BuildConf, spec: SourceSpec, sid: str, out: Path, quiet: bool):
    """→ (spec, info) ready to pair; may convert COLMAP / run SfM (written under DIR/sources, DIR/sfm)."""
    if conf.sfm and spec.kind in ("images", "video"):
        spec = _sfm_source(spec, sid, out, conf, quiet)
    if spec.kind == "colmap":  # → a posed JSON with covisibility pairs, kept beside the dataset
        from dcorr.datagen.importers import colmap_to_posed

        lay = Layout(out)
        lay.sources.mkdir(exist_ok=True)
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


def plan(conf: BuildConf, out: Path, first: int = 0, quiet: bool = False,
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
        except (PosedError, ImporterError, DatasetError, PairError) as e:  # a malformed source: its own sentence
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


def _sfm_source(spec: SourceSpec, sid: str, out: Path, conf: BuildConf, quiet: bool = False) -> SourceSpec:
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


def main(conf: BuildConf | Mixture, out: Path, workers: int | None = None, overwrite: bool = False,
         quiet: bool = False, execution: ExecConf | None = None) -> dict:
    """Build (or resume) a dataset in `out`. Returns the summary also written to out/dataset.json.
    Validation (options, device, weights, sources, --out) happens before anything is written."""
    ex = execution or ExecConf(workers=workers)
    parts = tuple(validate(p) for p in (conf.parts if isinstance(conf, Mixture) else (conf,)))
    conf = Mixture(parts) if isinstance(conf, Mixture) else parts[0]
    _check_device(ex.device)
    if ex.executor == "ray":  # a missing extra is a failed start: before anything is written
        from .ray_executor import import_ray

        import_ray()
    out = Path(out)
    part_specs = [discover(list(p.sources)) for p in parts]  # a missing source stops here, before any write
    prepare_out(out, [s for specs in part_specs for s in specs], overwrite, tuple(x for p in parts for x in p.sources))
    with hold(out):
        if overwrite:  # under the lock: never under a running build's feet; only dcorr's own members
            for name in OWN - {LOCK}:
                p = out / name
                shutil.rmtree(p) if p.is_dir() else (p.unlink() if p.exists() else None)
        _check_config(out, conf)
        return _build(conf, parts, part_specs, out, ex, quiet)


def _tasks(parts, part_specs, out: Path, quiet: bool) -> tuple[list, dict]:
    done = Dataset(out).done_units() if Layout(out).manifests.is_dir() else set()
    tasks, weights, first = [], {}, 0
    for part, specs in zip(parts, part_specs, strict=False):
        units, failed = plan(part, out, first, quiet, specs)
        first += len(specs)
        for unit, status, error in failed:
            if unit.name not in done:
                record_source_failure(str(out), unit, part.unit, status, error)
        weights.update({u.source_id: part.weight for u in units})
        tasks += [(u, part.unit) for u in units if u.name not in done]
    return tasks, weights


def _build(conf, parts, part_specs, out: Path, ex: ExecConf, quiet: bool) -> dict:
    lay = Layout(out)
    shutil.rmtree(lay.tmp, ignore_errors=True)  # leftovers of a killed run: never visible, always redone
    _write_dataset_json(out, conf, done=False, execution=ex)
    tasks, weights = _tasks(parts, part_specs, out, quiet)
    _write_dataset_json(out, conf, done=False, weights=weights, execution=ex)
    total = sum(len(u.pairs) for u, _ in tasks)
    try:
        with distribute.sigterm_as_interrupt(), distribute.progress_bar(total, len(tasks), quiet) as advance:
            if ex.executor == "ray":
                from .ray_executor import run_ray

                run_ray(tasks, str(out), ex, advance)
            else:
                distribute.run_local(tasks, str(out), _workers(parts, ex, len(tasks)), advance, ex.runtime)
    except KeyboardInterrupt:
        n = len(Dataset(out).done_units()) if lay.manifests.is_dir() else 0
        raise distribute.Interrupted(
            f"interrupted: {n} units committed in {out}; re-run the same command to resume") from None
    shutil.rmtree(lay.tmp, ignore_errors=True)
    from dcorr.manifests.compact import COMPACT_AT, compact

    compact(out, min_files=COMPACT_AT)
    return _write_dataset_json(out, conf, done=True, weights=weights, execution=ex)


def _workers(parts, ex: ExecConf, n_tasks: int) -> int:
    workers = ex.workers
    if workers is None and ex.device != "cpu" and any(p.unit.matcher.name in LEARNED for p in parts):
        import torch

        workers = 1 if torch.cuda.is_available() else None  # one process owns the GPU and batches pairs
    return max(1, min(workers or os.cpu_count() or 1, n_tasks or 1))


def _write_dataset_json(out: Path, conf: BuildConf | Mixture, done: bool, weights: dict | None = None,
                        execution: ExecConf | None = None) -> dict:
    seed = (conf.parts[0] if isinstance(conf, Mixture) else conf).unit.seed
    summary = summary_doc(out, conf.to_json(), seed, weights or {}, done,
                          execution=asdict(execution) if execution else None)
    write_json(Layout(out).dataset_json, summary)
    return summary


__all__ = ["BuildConf", "BuildError", "ExecConf", "Mixture", "main", "plan", "SourceSpec"]
