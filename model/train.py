"""Training loops: CorrMAE pre-training and pruner fine-tuning, streaming from shards.

Both share one loop: device auto (CUDA if present), bf16 autocast on CUDA, pinned memory and
non-blocking copies, DDP under torchrun (NCCL on GPU, gloo on CPU), atomic checkpoints that hold
model / optimizer / scheduler / step / RNG states / config / dcorr version and load with
weights_only=True, metrics per step in RUN/metrics.jsonl, a rich progress bar.

Resume is exact: the data order is a pure function of (seed, epoch, rank), the position within an
epoch is re-reached by skipping batches, and RNG states are restored, so a resumed run reaches the
same step count with the same next-step loss as an uninterrupted one.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from dcorr.manifests.schema import dcorr_version

from .checkpoint import init_pruner, load_checkpoint, save_checkpoint
from .corrmae import CorrMAE, CorrMAEConf
from .data import LoaderConf, LoaderStarved, make_loader
from .losses import beta_schedule, classification_loss, ess_start, essential_loss
from .pruner import Pruner, PrunerConf
from .runtime import pick_device


@dataclass(frozen=True)
class TrainConf:
    kind: str  # pretrain | finetune
    out: str
    loader: LoaderConf
    mae: CorrMAEConf = field(default_factory=CorrMAEConf)
    pruner: PrunerConf = field(default_factory=PrunerConf)
    steps: int = 1000
    lr: float = 1e-3
    weight_decay: float = 0.05  # pretrain (AdamW); finetune uses Adam without decay
    warmup: int = 100  # pretrain: linear warm-up steps before the cosine decay
    ess_warmup: float = 0.04  # finetune: β = 0 for this fraction of the steps (paper: 20 k of 500 k), then ess_beta
    ess_beta: float = 0.5
    init: str | None = None  # finetune: CorrMAE (or pruner) checkpoint to start from
    partial_init: bool = False  # accept an --init that fills less than the whole stage-1 encoder
    save_every: int = 500
    log_every: int = 1
    seed: int = 0
    device: str = "auto"
    resume: bool = False
    max_steps_this_run: int | None = None  # stop early (tests simulate an interruption)
    preset: str = ""  # the named preset these values started from (pipelines/presets.py)


def _dist_setup(device: torch.device) -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _rng_state() -> dict:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "numpy_pos": int(np_state[2]), "python": [list(random.getstate()[1]), random.getstate()[2]],
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(("MT19937", st["numpy_keys"].numpy().astype(np.uint32), st["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(st["python"][0]), st["python"][1]))
    if st["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _jsonable(conf) -> dict:
    return json.loads(json.dumps(asdict(conf), default=str))


def build_model(conf: TrainConf, log=print) -> torch.nn.Module:
    if conf.kind == "pretrain":
        return CorrMAE(conf.mae)
    model = Pruner(conf.pruner)
    if conf.init:
        log(init_pruner(model, load_checkpoint(conf.init), conf.init, conf.partial_init))
    return model


def _lr_lambda(conf: TrainConf):
    def f(step: int) -> float:
        if conf.kind != "pretrain":
            return 1.0
        if step < conf.warmup:
            return (step + 1) / conf.warmup
        p = (step - conf.warmup) / max(1, conf.steps - conf.warmup)
        return 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))
    return f


def _step_loss(model, batch, conf: TrainConf, step: int) -> tuple[torch.Tensor, dict]:
    out = model(batch["corr"])
    if conf.kind == "pretrain":
        return out["loss"], {"rec_a": out["rec_a"].item(), "rec_b": out["rec_b"].item(), "dist": out["dist"].item(),
                             "m": int(batch["corr"].shape[1])}
    cls = classification_loss(out["logits"], out["indices"], batch["gt_err"])
    ess = essential_loss(out["e_hat"], batch["virt"], batch["E"])
    beta = beta_schedule(step, ess_start(conf.steps, conf.ess_warmup), conf.ess_beta)
    return cls + beta * ess, {"cls": cls.item(), "ess": ess.item(), "beta": beta}


class _Run:
    """One training job's state: model, optimiser, scheduler, step, outputs."""

    def __init__(self, conf: TrainConf, quiet: bool):
        self.conf, self.quiet = conf, quiet
        self.device = pick_device(conf.device)
        self.rank, self.world = _dist_setup(self.device)
        self.out = Path(conf.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.last = self.out / "last.ckpt"
        torch.manual_seed(conf.seed + self.rank)
        np.random.seed(conf.seed + self.rank)
        random.seed(conf.seed + self.rank)
        self.model = build_model(conf, log=(lambda m: None) if quiet or self.rank else print).to(self.device)
        if conf.kind == "pretrain":
            self.opt = torch.optim.AdamW(self.model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)
        else:  # lr 1e-3 at batch 32, scaled linearly
            self.opt = torch.optim.Adam(self.model.parameters(), lr=conf.lr * conf.loader.batch * self.world / 32)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, _lr_lambda(conf))
        self.step = self._resume()
        self.net = self.model
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.amp = (torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda"
                    else torch.autocast("cpu", enabled=False))
        self.seen_urls: set[str] = set()
        self.t0, self.n_samples = time.perf_counter(), 0

    def _resume(self) -> int:
        if self.conf.resume and self.last.exists():
            ck = load_checkpoint(self.last)
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["optimizer"])
            self.sched.load_state_dict(ck["scheduler"])
            _set_rng_state(ck["rng"][self.rank] if isinstance(ck["rng"], list) else ck["rng"])
            return int(ck["step"])
        if self.last.exists():
            raise FileExistsError(f"{self.last} exists: pass --resume to continue it, or use a new --out")
        return 0

    def train_step(self, batch: dict) -> dict:
        self.seen_urls.update(batch.pop("url"))
        batch = {k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k,
                 v in batch.items()}
        self.model.train()
        with self.amp:
            loss, parts = _step_loss(self.net, batch, self.conf, self.step)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.step += 1
        self.n_samples += batch["corr"].shape[0]
        return {"step": self.step, "loss": loss.item(), "lr": self.sched.get_last_lr()[0], **parts}

    def save(self) -> None:
        rng = _rng_state()
        if self.world > 1:  # every rank's RNG state, so each resumes its own stream
            gathered = [None] * self.world
            torch.distributed.all_gather_object(gathered, rng)
            rng = gathered
        if self.rank == 0:
            save_checkpoint(self.last, model=self.model.state_dict(), optimizer=self.opt.state_dict(),
                            scheduler=self.sched.state_dict(), step=self.step, rng=rng, config=_jsonable(self.conf),
                            kind=self.conf.kind, dcorr_version=dcorr_version())


def _one_line(e: BaseException) -> str:
    """A loader failure inside a DataLoader worker arrives with the worker's traceback: keep its message."""
    lines = [ln for ln in str(e).splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "LoaderStarved:" in ln:
            return ln.split("LoaderStarved:", 1)[1].strip()
    return lines[-1] if lines else type(e).__name__


def _progress(conf: TrainConf, disabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    label = f"{conf.kind}" + (f" ({conf.preset})" if conf.preset else "")
    cols = (TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[sps]} samples/s"), TimeRemainingColumn())
    return Progress(*cols, disable=disabled)


def train(conf: TrainConf, quiet: bool = False) -> Path:
    """Run (or resume) a training job; returns the path of the last checkpoint."""
    run = _Run(conf, quiet)
    lconf = replace(conf.loader, seed=conf.seed)
    metrics = open(run.out / f"metrics{'' if run.rank == 0 else f'.rank{run.rank}'}.jsonl", "a")
    tb = _tensorboard(run.out / "tb") if run.rank == 0 else None
    (run.out / "config.json").write_text(json.dumps({"train": _jsonable(conf), "dcorr_version": dcorr_version()},
                                                    indent=2))
    stop_at = conf.steps if conf.max_steps_this_run is None else min(conf.steps, run.step + conf.max_steps_this_run)
    try:
        with _progress(conf, quiet or run.rank != 0) as bar:
            task = bar.add_task(conf.kind, total=conf.steps, completed=run.step, loss="-", sps="-")
            while run.step < stop_at:
                _epoch(run, lconf, stop_at, metrics, tb, lambda r, sps: bar.update(
                    task, completed=r["step"], loss=f"{r['loss']:.4f}", sps=f"{sps:.1f}"))
    except (LoaderStarved, RuntimeError) as e:
        if isinstance(e, LoaderStarved) or "LoaderStarved" in str(e):
            raise LoaderStarved(f"{conf.kind}: {_one_line(e)}") from None
        raise
    finally:
        metrics.close()
        if tb is not None:
            tb.close()
    (run.out / f"shards_seen{'' if run.rank == 0 else f'.rank{run.rank}'}.json").write_text(
        json.dumps(sorted(run.seen_urls)))
    return run.last


def _epoch(run: _Run, lconf: LoaderConf, stop_at: int, metrics, tb, show) -> None:
    """One loader epoch (or the part of it a resumed run has left)."""
    per_epoch = lconf.epoch_batches
    epoch, skip = divmod(run.step, per_epoch) if lconf.resampled else (run.step // per_epoch, 0)
    loader = make_loader(lconf, epoch, pin_memory=run.device.type == "cuda")
    got_any = False
    for b_i, batch in enumerate(loader):
        if b_i < skip:
            continue  # fast-forward to the resumed position (same data order)
        got_any = True
        rec = run.train_step(batch)
        if run.step % run.conf.log_every == 0:
            metrics.write(json.dumps(rec) + "\n")
            metrics.flush()
            if tb is not None:
                for k, v in rec.items():
                    if k != "step" and isinstance(v, (int, float)):
                        tb.add_scalar(f"{run.conf.kind}/{k}", v, run.step)
        show(rec, run.n_samples * run.world / (time.perf_counter() - run.t0))
        if run.step % run.conf.save_every == 0 or run.step == stop_at:
            run.save()
        if run.step >= stop_at:
            return
    if not got_any:
        reader = getattr(loader, "dcorr_reader", None)
        raise LoaderStarved(reader.why() if reader else f"no usable samples in {list(lconf.shards)}")


def _tensorboard(path: Path):
    """A TensorBoard writer when the `tensorboard` package is installed (optional); else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))
