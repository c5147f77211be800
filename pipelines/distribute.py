"""Distributors: run planned work units and report progress (img2dataset's reader → writer →
distributor split: `build.plan` reads, `datagen.unit_run.run_unit` writes, this module distributes).

Every executor calls the same `run_unit(unit, conf, out)`, which commits its unit atomically, so a
unit may be re-run after any failure (a retry, a resumed build) and leaves the same bytes.
  local  one process (workers = 1) or a forkserver pool of one-threaded processes
  ray    one Ray task per unit on an existing or a local Ray cluster (`ray_executor.py`)
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
from contextlib import contextmanager

from . import interrupts

_QUEUE = None
_RUNTIME = None
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextmanager
def progress_bar(total: int, units: int, quiet: bool):
    """A rich bar over pairs (with units done, pairs/s and ETA); yields advance(pairs, units=0)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cols = (TextColumn("[bold]build"), BarColumn(), MofNCompleteColumn(), TextColumn("pairs"),
            TextColumn("· {task.fields[units]}/" + str(units) + " units"), TextColumn("{task.fields[rate]} pairs/s"),
            TimeRemainingColumn())
    with Progress(*cols, disable=quiet, transient=False) as bar:
        task = bar.add_task("build", total=total, rate="-", units=0)
        t0, state = time.perf_counter(), {"units": 0}

        def advance(n: int, done_units: int = 0) -> None:
            state["units"] += done_units
            bar.advance(task, n)
            dt = time.perf_counter() - t0
            bar.update(task, units=state["units"], rate=f"{bar.tasks[task].completed / dt:.1f}" if dt > 0 else "-")

        yield advance


def _init_worker(q, runtime):
    global _QUEUE, _RUNTIME
    _QUEUE, _RUNTIME = q, runtime
    interrupts.worker_signals()


def _start_pool(ctx, workers: int, runtime):
    """The forkserver is started with SIGINT ignored, which it and its workers inherit: it imports
    the worker (seconds) before it ignores SIGINT itself, and a Ctrl-C then printed its traceback."""
    from multiprocessing import forkserver

    saved = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)  # read by the server's BLAS / OpenMP at import: one thread per worker
    with interrupts.sigint_ignored():
        forkserver.ensure_running()
    try:
        q = ctx.Queue()
        return ctx.Pool(workers, initializer=_init_worker, initargs=(q, runtime), maxtasksperchild=64), q
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def _run(args):
    from dcorr.datagen.unit_run import run_unit

    unit, uconf, out = args
    return unit.name, run_unit(unit, uconf, out, _QUEUE.put, _RUNTIME)


def _drain(q, advance) -> None:
    n = 0
    while True:
        try:
            n += q.get_nowait()
        except Exception:  # noqa: BLE001 - queue.Empty from either queue kind
            break
    if n:
        advance(n)


def run_local(tasks: list, out: str, workers: int, advance, runtime=None) -> None:
    """tasks: [(Unit, UnitConf)]. workers = 1 runs in this process."""
    from dcorr.datagen.conf import Runtime
    from dcorr.datagen.unit_run import run_unit

    runtime = runtime or Runtime()
    if workers == 1:
        for u, uconf in tasks:
            run_unit(u, uconf, out, advance, runtime)
            advance(0, 1)
        return
    # forkserver: workers fork from a clean server that has imported the worker once (webdataset
    # pulls in torch: ~1 s per spawned process), and never inherit this process's progress thread
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["dcorr.datagen.worker"])
    with interrupts.held() as held:  # a pool half started cannot be cleaned up: hold Ctrl-C till it is up
        pool, q = _start_pool(ctx, workers, runtime)
    try:
        held.raise_if_any()  # inside the try: the pool is terminated like on any other interrupt
        pending = pool.imap_unordered(_run, [(u, uconf, out) for u, uconf in tasks])
        done = 0
        while done < len(tasks):
            try:
                pending.next(timeout=0.2)
                done += 1
                advance(0, 1)
            except mp.TimeoutError:
                pass
            _drain(q, advance)
        _drain(q, advance)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _init_plain():
    interrupts.worker_signals()


def pool_map(fn, args: list[tuple], workers: int) -> list:
    """fn(*a) for every a in args on a forkserver pool of one-threaded processes (as the build's
    units run), results in order; workers = 1 runs them here. A Ctrl-C stops the pool and raises."""
    if workers <= 1 or len(args) <= 1:
        return [fn(*a) for a in args]
    ctx = mp.get_context("forkserver")
    saved = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)
    try:
        with interrupts.held() as held, interrupts.sigint_ignored():
            from multiprocessing import forkserver

            forkserver.ensure_running()
            pool = ctx.Pool(min(workers, len(args)), initializer=_init_plain)
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    try:
        held.raise_if_any()
        out = pool.starmap(fn, args, chunksize=1)
        pool.close()
        return out
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def run_ray(tasks: list, out: str, workers: int, advance, ex) -> None:
    from .ray_executor import run_ray as run

    run(tasks, out, ex, advance)


def _local(tasks: list, out: str, workers: int, advance, ex) -> None:
    """Fewer units than workers (one long video): each unit gets workers ÷ units threads, so every
    core works and the unit plan — hence the bytes — never depends on --workers."""
    from dataclasses import replace

    procs = max(1, min(workers, len(tasks)))
    run_local(tasks, out, procs, advance, replace(ex.runtime, threads=max(1, workers // procs)))


EXECUTORS = {"local": _local, "ray": run_ray}  # (tasks, out, workers, advance, ExecConf); conf.EXECUTORS names them
