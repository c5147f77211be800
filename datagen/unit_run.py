"""Streaming one work unit: frames in index order, each frame's features computed once, a pair
matched as soon as its second frame's features exist, a frame dropped after its last pair (memory
is bounded by the largest gap, not the unit), rows and samples written in the unit's pair order.

With Runtime.threads > 1 (a build with more workers than units: one long video on every core),
features and pairs run on a thread pool (OpenCV's SIFT and MAGSAC and numpy's matrix product
release the GIL) and the results are written in order as they complete, so the bytes are those
of one thread. Learned matchers on CUDA instead batch pairs of equal shape per forward pass.
"""
from __future__ import annotations

import traceback
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor

from dcorr.manifests.errors import StoreError

from .conf import Runtime, UnitConf
from .matchers import LEARNED, make_matcher
from .frames import rescale
from .sources import read_frames
from .worker import Unit, UnitAborted, abort_if_fatal, base_row, pair_key, process_pair
from .writer import UnitWriter


class _Now:
    """The executor of one thread: submit runs at once (same code path, no pool)."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - delivered by result(), as a pool would
            f.set_exception(e)
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


class UnitRun:
    def __init__(self, unit: Unit, conf: UnitConf, out_dir: str, progress, runtime: Runtime):
        self.unit, self.conf, self.progress, self.runtime = unit, conf, progress, runtime
        self.writer = UnitWriter(out_dir, unit.name, conf.shard_maxcount, conf.shard_maxsize)
        self.matcher = make_matcher(conf.matcher, runtime)
        self.rows: list[dict] = []
        self.pairs = sorted(unit.pairs, key=lambda p: (p[1], p[0]))
        self.overlap = dict(zip(unit.pairs, unit.overlap, strict=False))
        self.last_use: dict[int, int] = {}
        self.by_second: dict[int, list[int]] = {}
        for i, j in self.pairs:
            self.last_use[i] = max(self.last_use.get(i, -1), j)
            self.last_use[j] = max(self.last_use.get(j, -1), j)
            self.by_second.setdefault(j, []).append(i)
        self.cache: dict[int, object] = {}  # frame index → (Frame, features future) or error string
        on_cuda = getattr(getattr(self.matcher, "device", None), "type", "cpu") == "cuda"
        self.batch = max(1, runtime.batch) if on_cuda and hasattr(self.matcher, "match_batch") else 1
        self.threads = max(1, runtime.threads) if conf.matcher.name not in LEARNED else 1
        # two pools: a pair waits for its frames' features, so features must never queue behind pairs
        self.fex = ThreadPoolExecutor(self.threads) if self.threads > 1 else _Now()
        self.ex = ThreadPoolExecutor(self.threads) if self.threads > 1 else _Now()
        self.out: deque = deque()  # (row, future of (updates, sample) | None), in pair order
        self.pending: list[tuple] = []  # CUDA batches: (row, a, b) waiting for a full batch

    def run(self) -> dict:
        import cv2
        from threadpoolctl import threadpool_limits

        cv2.setNumThreads(1)  # one thread per core: OpenCV's and BLAS's own pools would oversubscribe
        with threadpool_limits(limits=1, user_api="blas"):
            return self._run()

    def _run(self) -> dict:
        needed = sorted({f for p in self.pairs for f in p})
        try:
            linear = self.conf.resize_interp == "linear" or self.conf.upscale  # the protocols' resampling
            for idx, frame in read_frames(self.unit.source, needed, None if linear else self.conf.resize or None,
                                          self.conf.seed, self.conf.max_pixels):
                if linear and not isinstance(frame, str):
                    frame = rescale(frame, self.conf.resize, self.conf.upscale, self.conf.resize_interp)
                self.add_frame(idx, frame)
            self.flush_batch()
            self.drain(everything=True)
            self.writer.commit(self.rows)
        except (OSError, StoreError, UnitAborted):  # disk full, storage gone, a device failure: redone on resume
            for ex in (self.ex, self.fex):
                ex.shutdown(wait=True, cancel_futures=True)
            self.writer.abort()
            raise
        for ex in (self.ex, self.fex):
            ex.shutdown()
        counts: dict[str, int] = {}
        for r in self.rows:
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        return counts

    def _features(self, frame):
        try:
            return self.matcher.features(frame)
        except Exception as e:  # noqa: BLE001 - a feature failure is this frame's problem only
            abort_if_fatal(self.unit, e)
            return f"feature error: {type(e).__name__}: {e}"

    def add_frame(self, idx: int, frame) -> None:
        self.cache[idx] = frame if isinstance(frame, str) else (frame, self.fex.submit(self._features, frame))
        for i in self.by_second.get(idx, []):
            self._queue(i, idx)
        for f in [f for f in self.cache if self.last_use.get(f, -1) <= idx]:
            del self.cache[f]  # queued pairs hold their own references

    def _queue(self, i: int, j: int) -> None:
        key = pair_key(self.unit, i, j)
        row = base_row(self.unit, self.conf, key, i, j)
        if self.overlap.get((i, j)) is not None:
            row["overlap"] = float(self.overlap[(i, j)])
        a, b = self.cache.get(i, "frame missing"), self.cache[j]
        if isinstance(a, str) or isinstance(b, str):
            row.update(status="decode_error", error=a if isinstance(a, str) else b)
            self.out.append((row, None))
        else:
            row.update(t0=a[0].timestamp, t1=b[0].timestamp)
            if self.batch > 1:
                self.pending.append((row, a, b))
                if len(self.pending) >= self.batch:
                    self.flush_batch()
            else:
                self.out.append((row, self.ex.submit(self._pair, key, a, b, None)))
        self.drain()

    def _pair(self, key: str, a, b, matched):
        """(row updates, sample or None) of one pair; its features may still be computing."""
        (f0, x0), (f1, x1) = (a[0], a[1].result()), (b[0], b[1].result())
        bad = next((x for x in (x0, x1) if isinstance(x, str)), None)
        if bad is not None:
            return {"status": "decode_error", "error": bad}, None
        try:
            m = matched if matched is not None else self.matcher.match(x0, x1)
            return process_pair(m, self.conf, self.unit, key, f0, f1, self.runtime)
        except Exception as e:  # noqa: BLE001 - record, keep going (not a device or config failure)
            abort_if_fatal(self.unit, e)
            traceback.print_exc()
            return {"status": "error", "error": f"{type(e).__name__}: {e}"}, None

    def flush_batch(self) -> None:
        """CUDA: the pending pairs matched in one forward pass (pair by pair if that fails)."""
        if not self.pending:
            return
        ready = [(p[1][0], p[1][1].result(), p[2][0], p[2][1].result()) for p in self.pending]
        matched: list = [None] * len(ready)
        ok = [k for k, r in enumerate(ready) if not isinstance(r[1], str) and not isinstance(r[3], str)]
        if len(ok) >= 2:
            try:
                for k, m in zip(ok, self.matcher.match_batch([(ready[k][1], ready[k][3]) for k in ok]), strict=True):
                    matched[k] = m
            except Exception as e:  # noqa: BLE001 - a batch too big may fit pair by pair; nothing else
                if type(e).__name__ != "OutOfMemoryError":
                    abort_if_fatal(self.unit, e)
                print(f"batched matching failed ({type(e).__name__}: {e}); matching pairs one by one")
        for (row, a, b), m in zip(self.pending, matched, strict=True):
            self.out.append((row, self.ex.submit(self._pair, row["pair_key"], a, b, m)))
        self.pending.clear()

    def drain(self, everything: bool = False) -> None:
        """Write finished pairs in order; wait for the oldest when too many are in flight."""
        limit = 4 * self.threads
        while self.out and (everything or len(self.out) > limit or self.out[0][1] is None or self.out[0][1].done()):
            row, fut = self.out.popleft()
            if fut is not None:
                upd, sample = fut.result()
                row.update(upd)
                if sample is not None:
                    row["shard"] = self.writer.write(sample)
            self.rows.append(row)
            if self.progress is not None:
                self.progress(1)


def run_unit(unit: Unit, conf: UnitConf, out_dir: str, progress=None, runtime: Runtime | None = None) -> dict:
    """Process and commit one unit. Returns counts by status. Never raises for bad input; a device or
    configuration failure aborts the unit uncommitted (UnitAborted).

    progress: optional callable, called with 1 after each pair (a queue's put, a bar's advance).
    """
    return UnitRun(unit, conf, out_dir, progress, runtime or Runtime()).run()


__all__ = ["UnitRun", "run_unit"]
