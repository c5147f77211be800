"""Training loops: CorrMAE pre-training and pruner fine-tuning, streaming from shards.

Both share one loop: the device rule of `runtime.pick_device` (cuda:LOCAL_RANK under torchrun),
mixed precision on CUDA (bf16 where the GPU has it, else fp16 with a gradient scaler; geometry,
heads and losses stay float32), DDP under torchrun (NCCL on GPU, gloo on CPU), a persistent
DataLoader with pinned memory, atomic checkpoints that hold model / optimizer / scheduler / step /
RNG states / config / dcorr version and load with weights_only=True, metrics in RUN/metrics.jsonl
every `log_every` steps, a rich progress bar. The run folder's rules (one run at a time, never a
dataset, a resume must be the same run) are in run_dir.py.

Host syncs happen only at logging steps and saves: losses stay on the device in between, and a
non-finite loss is noticed there (each step's finiteness is kept on the device) and stops the run
with one line naming the first bad step and its batch's keys; the last checkpoint, saved only
after a finite check, is never overwritten by NaN weights.

Resume is exact: the data order is a pure function of (seed, epoch, rank, worker), the position in
an epoch is re-reached by skipping batches, and RNG states are restored, so a resumed run reaches
the same step count with the same next-step loss as an uninterrupted one.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from dcorr.manifests.errors import DcorrError
from dcorr.manifests.schema import dcorr_version

from . import run_dir, train_eval
from .checkpoint import init_pruner, load_checkpoint, save_checkpoint
from .conf import LoaderConf, TrainConf
from .corrmae import CorrMAE
from .data import LoaderStarved, make_loader, merge_counts
from .losses import beta_schedule, classification_loss, ess_start, essential_loss
from .pruner import Pruner
from .runtime import pick_device


class TrainError(DcorrError):
    """A run that stopped for a reason the user must see (non-finite loss, unusable data size)."""


def _dist_setup(device: torch.device) -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        if device.type == "cuda":  # each rank on its own GPU: NCCL would refuse two ranks on cuda:0
            torch.distributed.init_process_group("nccl", device_id=device)
        else:
            torch.distributed.init_process_group("gloo")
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


def warmup_steps(conf: TrainConf) -> int:
    return conf.warmup if conf.warmup is not None else max(1, round(0.1 * conf.steps))


def _lr_lambda(conf: TrainConf):
    warm = warmup_steps(conf)

    def f(step: int) -> float:
        if conf.kind != "pretrain":
            return _finetune_lr(conf.lr_schedule, step, conf.steps)
        if step < warm:
            return (step + 1) / warm
        p = (step - warm) / max(1, conf.steps - warm)
        return 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))
    return f


def _finetune_lr(schedule: str, step: int, steps: int) -> float:
    """The fine-tuning LR factor: constant (the paper; OANet's and CLNet's train.py), step (×0.1 from
    80 % of the run, CLNet's config lr_step 400 k of 500 k) or cosine to 0."""
    if schedule == "step":
        return 0.1 if step >= round(0.8 * steps) else 1.0
    if schedule == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(step / max(1, steps), 1.0)))
    return 1.0


def step_loss(model, batch, conf: TrainConf, step: int) -> tuple[torch.Tensor, dict]:
    """The loss and its parts as tensors (no host sync)."""
    out = model(batch["corr"])
    if conf.kind == "pretrain":
        return out["loss"], {"rec_a": out["rec_a"], "rec_b": out["rec_b"], "dist": out["dist"],
                             "m": int(batch["corr"].shape[1])}
    cls = classification_loss(out["logits"], out["indices"], batch["gt_err"])
    ess = essential_loss(out["e_hat"], batch["virt"], batch["E"], conf.ess_loss)
    beta = beta_schedule(step, ess_start(conf.steps, conf.ess_warmup), conf.ess_beta)
    return cls + beta * ess, {"cls": cls, "ess": ess, "beta": beta}


def resolved(conf: TrainConf, device: torch.device, world: int) -> TrainConf:
    """Defaults that depend on the device or the data: loader workers (0 on CPU, 4 on CUDA), the
    logging cadence (1 on CPU, 20 on CUDA), --epochs as steps, the batch capped at the data size."""
    lc = conf.loader
    workers = lc.workers if lc.workers is not None else (4 if device.type == "cuda" else 0)
    log_every = conf.log_every or (20 if device.type == "cuda" else 1)
    steps, batch, note = conf.steps, lc.batch, None
    n = _pairs_in(lc)
    if n is not None and n < batch:
        batch, note = max(1, n), f"--batch {lc.batch} is more than the {n} pairs in the data: using {n}"
    if conf.epochs is not None:
        if n is None:
            raise TrainError("--epochs needs dcorr dataset folders as --shards (their manifests count the pairs)")
        steps = max(1, math.ceil(conf.epochs * n / (batch * world)))
    if note:
        print(note)
    return replace(conf, steps=steps, log_every=log_every, loader=replace(lc, workers=workers, batch=batch))


def _pairs_in(lc: LoaderConf) -> int | None:
    """ok pairs in the shards' datasets (None when a shard argument is not a dataset folder)."""
    from dcorr.manifests.reader import Dataset, is_dataset
    from dcorr.manifests.select import read_subset

    if lc.subset:
        return sum(len(v) for v in read_subset(lc.subset).values())
    if not all(is_dataset(s) for s in lc.shards):
        return None
    return sum(sum(Dataset(s).shard_counts().values()) for s in lc.shards)


class _Run:
    """One training job's state: model, optimiser, scheduler, step, outputs."""

    def __init__(self, conf: TrainConf, quiet: bool):
        self.quiet = quiet
        self.device = pick_device(conf.device)
        self.rank, self.world = _dist_setup(self.device)
        self.conf = conf = resolved(conf, self.device, self.world)
        self.out = Path(conf.out)
        self.last = self.out / run_dir.LAST
        _precision_flags(self.device, conf.deterministic)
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
        self.amp, self.scaler = _autocast(self.device)
        self.seen_urls: set[str] = set()
        self.window: list[tuple[int, list, torch.Tensor]] = []  # (step, keys, finite?) since the last check
        self.counts: dict[int, dict] = {}
        self.t0, self.n_samples = time.perf_counter(), 0

    def _resume(self) -> int:
        if self.conf.resume and self.last.exists():
            run_dir.check_resume(self.out, _jsonable(self.conf))
            ck = load_checkpoint(self.last)
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["optimizer"])
            self.sched.load_state_dict(ck["scheduler"])
            _set_rng_state(ck["rng"][self.rank] if isinstance(ck["rng"], list) else ck["rng"])
            return int(ck["step"])
        if self.last.exists():
            raise TrainError(f"{self.last} exists: pass --resume to continue it, or use a new --out")
        return 0

    def train_step(self, batch: dict) -> tuple[torch.Tensor, dict]:
        self.seen_urls.update(batch.pop("url"))
        wid, counts = batch.pop("_counts", (0, None))
        if counts is not None:
            self.counts[wid] = counts
        keys = batch.get("key", [])
        batch = {k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k,
                 v in batch.items()}
        self.model.train()
        with self.amp:
            loss, parts = step_loss(self.net, batch, self.conf, self.step)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        self.step += 1
        self.n_samples += batch["corr"].shape[0]
        self.window.append((self.step, keys, torch.isfinite(loss.detach())))
        return loss.detach(), parts

    def check_finite(self) -> None:
        """One host sync: the first step of the window with a non-finite loss stops the run."""
        if not self.window:
            return
        ok = torch.stack([f for _, _, f in self.window]).cpu().tolist()
        bad = [w for w, good in zip(self.window, ok, strict=True) if not good]
        self.window = []
        if bad:
            step, keys, _ = bad[0]
            shown = ", ".join(map(str, keys[:4])) + (" …" if len(keys) > 4 else "")
            raise TrainError(f"non-finite loss at step {step} (batch keys: {shown}); stopped: {self.last.name} keeps "
                             "the last finite state (lower --lr, or check these samples with dcorr verify)")

    def record(self, loss: torch.Tensor, parts: dict) -> dict:
        vals = {k: (v.item() if isinstance(v, torch.Tensor) else v) for k, v in parts.items()}
        return {"step": self.step, "loss": loss.item(), "lr": self.sched.get_last_lr()[0], **vals}

    def save(self) -> None:
        self.check_finite()
        if not all(bool(torch.isfinite(p).all()) for p in self.model.parameters()):  # one sync, at saves only
            raise TrainError(f"non-finite weights at step {self.step}; stopped: {self.last.name} keeps the last "
                             "finite state (lower --lr)")
        rng = _rng_state()
        if self.world > 1:  # every rank's RNG state, so each resumes its own stream
            gathered = [None] * self.world
            torch.distributed.all_gather_object(gathered, rng)
            rng = gathered
        if self.rank == 0:
            save_checkpoint(self.last, model=self.model.state_dict(), optimizer=self.opt.state_dict(),
                            scheduler=self.sched.state_dict(), step=self.step, rng=rng, config=_jsonable(self.conf),
                            kind=self.conf.kind, dcorr_version=dcorr_version())


def _precision_flags(device: torch.device, deterministic: bool) -> None:
    """CUDA: TF32 and cuDNN autotuning off, deterministic kernels on, with --deterministic."""
    if device.type != "cuda":
        return
    torch.backends.cuda.matmul.allow_tf32 = not deterministic
    torch.backends.cudnn.allow_tf32 = not deterministic
    torch.backends.cudnn.benchmark = not deterministic
    torch.backends.cudnn.deterministic = deterministic
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)


def _autocast(device: torch.device):
    """(autocast context, gradient scaler): bf16 on GPUs that have it; fp16 + a scaler otherwise;
    off on CPU."""
    if device.type != "cuda":
        return torch.autocast("cpu", enabled=False), torch.amp.GradScaler("cpu", enabled=False)
    if torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16), torch.amp.GradScaler("cuda", enabled=False)
    return torch.autocast("cuda", dtype=torch.float16), torch.amp.GradScaler("cuda")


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
    out = Path(conf.out)
    run_dir.check_out(out, conf.loader.shards)
    _check_held_out(conf)
    if not conf.loader.subset:
        from .data import expand_shards

        expand_shards(conf.loader.shards)  # missing shards, an object store without its extra: before RUN exists
    try:
        out.mkdir(parents=True, exist_ok=True)
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun rank 0 holds the run folder for all
            return _train(conf, quiet)
        with run_dir.hold(out):
            return _train(conf, quiet)
    except OSError as e:  # a full disk or a read-only run folder (checkpoints say so themselves)
        raise TrainError(f"{e.filename or out}: {e.strerror or e}; {run_dir.LAST} keeps the last saved state") \
            from None


def _check_held_out(conf: TrainConf) -> None:
    """--eval-shards must be held out: frames the run trains on are refused (the report would call a
    memorised score held out); shared scenes are allowed (within-scene generalisation)."""
    if not conf.eval_shards:
        return
    from dcorr.manifests.disjoint import check
    from dcorr.manifests.reader import is_dataset
    from dcorr.manifests.store import is_url

    def local(roots) -> list[str]:
        return [s for s in roots if not is_url(str(s)) and is_dataset(s)]

    train_roots = local(conf.loader.shards)
    ov = check(train_roots, local(conf.eval_shards)) if train_roots else None
    if ov is not None and ov.shared_frames:
        raise TrainError(f"--eval-shards is not held out: {ov.problem()}; give other data (another scene or seed)")


def _train(conf: TrainConf, quiet: bool) -> Path:
    run = _Run(conf, quiet)
    conf = run.conf
    lconf = replace(conf.loader, seed=conf.seed)
    metrics = open(run.out / f"metrics{'' if run.rank == 0 else f'.rank{run.rank}'}.jsonl", "a")
    tb = _tensorboard(run.out / "tb") if run.rank == 0 else None
    if run.rank == 0:
        (run.out / run_dir.CONFIG).write_text(json.dumps({"train": _jsonable(conf), "dcorr_version": dcorr_version()},
                                                         indent=2))
    stop_at = conf.steps if conf.max_steps_this_run is None else min(conf.steps, run.step + conf.max_steps_this_run)
    evaluator = train_eval.evaluator(conf, run)
    try:
        with _progress(conf, quiet or run.rank != 0) as bar:
            task = bar.add_task(conf.kind, total=conf.steps, completed=run.step, loss="-", sps="-")
            _loop(run, lconf, stop_at, metrics, tb, evaluator, lambda r, sps: bar.update(
                task, completed=r["step"], loss=f"{r['loss']:.4f}", sps=f"{sps:.1f}"))
    except (LoaderStarved, RuntimeError) as e:
        if isinstance(e, LoaderStarved) or "LoaderStarved" in str(e):
            raise LoaderStarved(f"{conf.kind}: {_one_line(e)}") from None
        raise
    finally:
        metrics.close()
        if tb is not None:
            tb.close()
    _report_counts(run, quiet)
    if run.rank == 0 and isinstance(evaluator, train_eval.PretrainEvaluator):
        evaluator.final(run.out)
    (run.out / f"shards_seen{'' if run.rank == 0 else f'.rank{run.rank}'}.json").write_text(
        json.dumps(sorted(run.seen_urls)))
    return run.last


def _report_counts(run: _Run, quiet: bool) -> None:
    c = merge_counts(run.counts)
    if run.rank or quiet or not (c["refused"] or c["unreadable_shards"]):
        return
    refused = sum(len(k) for k in c["refused"].values())
    first = next(iter(c["refused"]), "")
    print(f"loader: {c['usable']} of {c['read']} reads used; {refused} distinct samples refused"
          + (f" (e.g. {first})" if first else "") + f"; {c['unreadable_shards']} unreadable shard(s)")


def _loop(run: _Run, lconf: LoaderConf, stop_at: int, metrics, tb, evaluator, show) -> None:
    per_epoch = lconf.epoch_batches
    epoch = run.step // per_epoch
    skip = run.step - epoch * per_epoch if lconf.resampled else 0
    loader = make_loader(lconf, epoch, pin_memory=run.device.type == "cuda")
    while run.step < stop_at:
        got_any = False
        for b_i, batch in enumerate(loader):
            if b_i < skip:
                continue  # fast-forward to the resumed position (same data order)
            got_any = True
            _after_step(run, *run.train_step(batch), stop_at, metrics, tb, evaluator, show)
            if run.step >= stop_at:
                return
        skip = 0
        if not got_any:
            reader = getattr(loader, "reader", None)
            raise LoaderStarved(reader.why() if reader else f"no usable samples in {list(lconf.shards)}")


def _after_step(run: _Run, loss, parts, stop_at: int, metrics, tb, evaluator, show) -> None:
    step = run.step
    if step % run.conf.log_every == 0 or step == stop_at:
        run.check_finite()
        rec = run.record(loss, parts)
        metrics.write(json.dumps(rec) + "\n")
        metrics.flush()
        if tb is not None:
            for k, v in rec.items():
                if k != "step" and isinstance(v, (int, float)):
                    tb.add_scalar(f"{run.conf.kind}/{k}", v, step)
        show(rec, run.n_samples * run.world / (time.perf_counter() - run.t0))
    every = run.conf.eval_every
    if evaluator is not None and ((every and step % every == 0) or step == stop_at):
        metrics.write(json.dumps(evaluator(step)) + "\n")
        metrics.flush()
    if step % run.conf.save_every == 0 or step == stop_at:
        run.save()


def _tensorboard(path: Path):
    """A TensorBoard writer when the `tensorboard` package is installed (optional); else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))
