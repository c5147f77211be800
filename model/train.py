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

from .corrmae import CorrMAE, CorrMAEConf
from .data import LoaderConf, make_loader
from .losses import beta_schedule, classification_loss, essential_loss
from .pruner import Pruner, PrunerConf, load_encoder_weights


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
    ess_start: int = 20000  # finetune: β = 0 before this step, ess_beta after (paper: 20k, 0.5)
    ess_beta: float = 0.5
    init: str | None = None  # finetune: CorrMAE (or pruner) checkpoint to start from
    save_every: int = 500
    log_every: int = 1
    seed: int = 0
    device: str = "auto"
    resume: bool = False
    max_steps_this_run: int | None = None  # stop early (tests simulate an interruption)


def dcorr_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("dcorr")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but no CUDA device is available")
    return torch.device(name)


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


def save_checkpoint(path: Path, **payload) -> None:
    """Atomic: write beside, fsync, rename."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _jsonable(conf) -> dict:
    return json.loads(json.dumps(asdict(conf), default=str))


def build_model(conf: TrainConf) -> torch.nn.Module:
    if conf.kind == "pretrain":
        return CorrMAE(conf.mae)
    model = Pruner(conf.pruner)
    if conf.init:
        ck = load_checkpoint(conf.init)
        state = ck["model"]
        if ck.get("kind") == "finetune":
            model.load_state_dict(state)
        else:
            loaded, _ = load_encoder_weights(model, state)
            if not loaded:
                raise ValueError(f"{conf.init}: no encoder weight fits the pruner (encoder/channels differ?)")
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
    if conf.kind == "pretrain":
        out = model(batch["corr"])
        return out["loss"], {"rec_a": out["rec_a"].item(), "rec_b": out["rec_b"].item(), "dist": out["dist"].item()}
    out = model(batch["corr"])
    cls = classification_loss(out["logits"], out["indices"], batch["gt_err"])
    ess = essential_loss(out["e_hat"], batch["virt"])
    beta = beta_schedule(step, conf.ess_start, conf.ess_beta)
    return cls + beta * ess, {"cls": cls.item(), "ess": ess.item(), "beta": beta}


def train(conf: TrainConf, quiet: bool = False) -> Path:
    """Run (or resume) a training job; returns the path of the last checkpoint."""
    device = pick_device(conf.device)
    rank, world = _dist_setup(device)
    out = Path(conf.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.ckpt"
    torch.manual_seed(conf.seed + rank)
    np.random.seed(conf.seed + rank)
    random.seed(conf.seed + rank)
    model = build_model(conf).to(device)
    if conf.kind == "pretrain":
        opt = torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)
    else:  # lr 1e-3 at batch 32, scaled linearly
        opt = torch.optim.Adam(model.parameters(), lr=conf.lr * conf.loader.batch * world / 32)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(conf))
    step = 0
    if conf.resume and last.exists():
        ck = load_checkpoint(last)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step = int(ck["step"])
        _set_rng_state(ck["rng"][rank] if isinstance(ck["rng"], list) else ck["rng"])
    elif last.exists() and not conf.resume:
        raise FileExistsError(f"{last} exists: pass --resume to continue it, or use a new --out")
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    amp = (torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda"
           else torch.autocast("cpu", enabled=False))
    lconf = replace(conf.loader, seed=conf.seed)
    per_epoch = lconf.epoch_batches
    metrics = open(out / f"metrics{'' if rank == 0 else f'.rank{rank}'}.jsonl", "a")
    tb = _tensorboard(out / "tb") if rank == 0 else None
    (out / "config.json").write_text(json.dumps({"train": _jsonable(conf), "dcorr_version": dcorr_version()},
                                                indent=2))
    stop_at = conf.steps if conf.max_steps_this_run is None else min(conf.steps, step + conf.max_steps_this_run)
    seen_urls: set[str] = set()
    t0, n_samples = time.perf_counter(), 0
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cols = (TextColumn(f"[bold]{conf.kind}"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[sps]} samples/s"), TimeRemainingColumn())
    with Progress(*cols, disable=quiet or rank != 0) as bar:
        task = bar.add_task(conf.kind, total=conf.steps, completed=step, loss="-", sps="-")
        while step < stop_at:
            epoch, skip = divmod(step, per_epoch) if lconf.resampled else (step // per_epoch, 0)
            loader = make_loader(lconf, epoch, pin_memory=device.type == "cuda")
            got_any = False
            for b_i, batch in enumerate(loader):
                if b_i < skip:
                    continue  # fast-forward to the resumed position (same data order)
                got_any = True
                seen_urls.update(batch.pop("url"))
                batch = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
                         for k, v in batch.items()}
                model.train()
                with amp:
                    loss, parts = _step_loss(net, batch, conf, step)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                step += 1
                n_samples += batch["corr"].shape[0]
                rec = {"step": step, "loss": loss.item(), "lr": sched.get_last_lr()[0], **parts}
                if step % conf.log_every == 0:
                    metrics.write(json.dumps(rec) + "\n")
                    metrics.flush()
                    if tb is not None:
                        for k, v in rec.items():
                            if k != "step" and isinstance(v, (int, float)):
                                tb.add_scalar(f"{conf.kind}/{k}", v, step)
                sps = n_samples * world / (time.perf_counter() - t0)
                bar.update(task, completed=step, loss=f"{rec['loss']:.4f}", sps=f"{sps:.1f}")
                if step % conf.save_every == 0 or step == stop_at:
                    _save(last, model, opt, sched, step, conf, rank, world)
                if step >= stop_at:
                    break
            if not got_any:
                raise RuntimeError(f"no usable samples in {list(lconf.shards)} for {conf.kind} "
                                   f"(skips: {getattr(getattr(loader, 'dcorr_transform', None), 'skips', {})})")
    metrics.close()
    if tb is not None:
        tb.close()
    (out / f"shards_seen{'' if rank == 0 else f'.rank{rank}'}.json").write_text(json.dumps(sorted(seen_urls)))
    return last


def _tensorboard(path: Path):
    """A TensorBoard writer when the `tensorboard` package is installed (optional); else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))


def _save(path, model, opt, sched, step, conf, rank, world) -> None:
    rng = _rng_state()
    if world > 1:  # every rank's RNG state, so each resumes its own stream
        gathered = [None] * world
        torch.distributed.all_gather_object(gathered, rng)
        rng = gathered
    if rank == 0:
        save_checkpoint(path, model=model.state_dict(), optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        step=step, rng=rng, config=_jsonable(conf), kind=conf.kind, dcorr_version=dcorr_version())
