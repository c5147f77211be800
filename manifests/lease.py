"""The build lock, one owner: an fcntl lock on a local DIR/.lock, a conditional-write lease object on an
object store (`hold`); `flock_file` also serves the training run lock (model/run_dir.py)."""
from __future__ import annotations

import fcntl
import json
import math
import os
import socket
import stat
import threading
import time
from contextlib import contextmanager

from .errors import DatasetError
from .layout import LOCK, Layout

LEASE_TTL = 120.0  # s: an object-store lease older than this (not refreshed) is stale
LEASE_REFRESH = 20.0


def _holder() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S"),
            "heartbeat": time.time()}


@contextmanager
def hold(root, new: bool = False):
    """Exclusive build lock. Local: fcntl on DIR/.lock (released by the kernel when the holder dies,
    so a killed build never leaves a stale lock), opened without following a symlink. Object store:
    a lease object (pid, host, start, heartbeat refreshed every 20 s), created with the store's
    conditional write (S3 If-None-Match) so two builds starting in the same instant cannot both take
    it; a fresh lease refuses a second build, one not refreshed for 2 min (or malformed) is stale and
    is replaced only if unchanged since it was read (If-Match).
    Only a dcorr dataset is locked (a foreign folder is never written), or a new build's `--out`."""
    lay = Layout(root)
    if not new and not lay.is_dataset():  # new: a build's --out, already checked empty or dcorr's (out_dir)
        raise DatasetError(f"{root}: not a dcorr dataset (no dataset.json or manifests/): nothing is written there")
    lay.check_own_entries()
    with (_lease(lay) if lay.remote else _flock(lay)):
        yield


@contextmanager
def flock_file(path, error: type, what: str, busy: str):
    """An exclusive fcntl lock on `path` (created if absent, opened without following a symlink,
    regular files only; the kernel releases it when the holder dies), stamped 'pid … on … since …'.
    `what` names the lock in errors; `busy` is the message for a held lock, with {holder}."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0),
                     0o644)
    except OSError as e:
        raise error(f"{path}: cannot open {what} ({e.strerror or e})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error(f"{path} is not a regular file: dcorr never writes into it")
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise error(busy.format(holder=holder)) from None
    except BaseException:
        os.close(fd)
        raise
    h = _holder()
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {h['pid']} on {h['host']} since {h['since']}".encode(), 0)
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _flock(lay: Layout):
    return flock_file(lay.lock, DatasetError, "the build lock",
                      f"{lay.root} is locked by a running build ({{holder}}); wait for it or use another --out")


def _dead_here(held: dict) -> bool:
    """A lease taken on this host by a process that no longer exists (a killed build) is stale at
    once; one from another host only when its heartbeat is old."""
    if held.get("host") != socket.gethostname() or not isinstance(held.get("pid"), int):
        return False
    try:
        os.kill(held["pid"], 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _lease_doc(raw: bytes) -> dict | None:
    """A lease object as dcorr writes it, or None (malformed: not JSON, a list, a string heartbeat,
    a heartbeat far in the future — any of these would otherwise lock the prefix for good)."""
    try:
        held = json.loads(raw)
    except ValueError:
        return None
    if not isinstance(held, dict):
        return None
    hb = held.get("heartbeat")
    if isinstance(hb, bool) or not isinstance(hb, (int, float)) or not math.isfinite(hb):
        return None
    return held if hb <= time.time() + LEASE_TTL else None


def _busy(lay: Layout, held: dict) -> None:
    age = time.time() - float(held["heartbeat"])
    raise DatasetError(f"{lay.url} is leased by a running build (pid {held.get('pid')} on {held.get('host')} since "
                       f"{held.get('since')}, refreshed {age:.0f} s ago); wait for it, or for the lease to go stale "
                       f"({LEASE_TTL:.0f} s), or use another --out")


def _acquire(lay: Layout, me: dict) -> str | None:
    """Take the lease: create it only if absent (the store's conditional write), or replace a stale or
    malformed one only if it is still that version (If-Match). Returns the lease's ETag."""
    st, data = lay.store, json.dumps(me).encode()
    if st.create_bytes(LOCK, data):
        return st.etag(LOCK)
    etag = st.etag(LOCK)
    try:
        held = _lease_doc(st.read_bytes(LOCK, 4096))
    except FileNotFoundError:
        held = None
    except (DatasetError, OSError):  # the object changed while being read (S3: PreconditionFailed): a racer
        raise DatasetError(f"{lay.url}: another build took the lease at the same moment; wait for it or use "
                           "another --out") from None
    if held is not None and time.time() - float(held["heartbeat"]) < LEASE_TTL and not _dead_here(held):
        _busy(lay, held)
    if not st.replace_if(LOCK, data, etag):  # another build took the stale lease in between
        raise DatasetError(f"{lay.url}: another build took the lease at the same moment; wait for it or use another "
                           "--out")
    return st.etag(LOCK)


@contextmanager
def _lease(lay: Layout):
    st, me = lay.store, _holder()
    state = {"etag": _acquire(lay, me), "lost": False}
    stop = threading.Event()

    def refresh():
        while not stop.wait(LEASE_REFRESH):
            try:
                data = json.dumps({**me, "heartbeat": time.time()}).encode()
                if st.replace_if(LOCK, data, state["etag"]):
                    state["etag"] = st.etag(LOCK)
                else:
                    state["lost"] = True  # taken over after a pause longer than the TTL: stop refreshing
                    return
            except (DatasetError, OSError):  # the store is unreachable: the build itself will say so
                pass

    t = threading.Thread(target=refresh, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        try:
            if not state["lost"] and st.etag(LOCK) == state["etag"]:  # never remove another build's lease
                st.remove(LOCK)
        except (DatasetError, OSError):
            pass


__all__ = ["hold", "flock_file"]
