"""Where a model runs: the one device rule shared by the trainer, eval, the pruner filter and the
learned matchers. torch is imported only when a device is actually picked, so a build or a
command that needs no model checks a `--device` value without it."""
from __future__ import annotations

import os
import re

from dcorr.manifests.errors import DcorrError

_NAME = re.compile(r"^(auto|cpu|cuda(:\d+)?)\Z")


def check_device(name: str) -> None:
    """A DcorrError unless `name` is auto, cpu or cuda[:N] (no torch needed)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise DcorrError(f"--device {name!r}: auto, cpu or cuda[:N]")


def device_name(name: str, cuda: bool, count: int, local_rank: int | None) -> str:
    """The device a process uses, as a pure function of what it sees: 'auto' → CUDA when present;
    under torchrun each rank takes its own GPU (cuda:LOCAL_RANK), never all of them cuda:0."""
    check_device(name)
    if name.startswith("cuda") and not cuda:
        raise DcorrError("--device cuda asked for, but torch sees no CUDA device (use --device cpu or auto)")
    if name == "cpu" or (name == "auto" and not cuda):
        return "cpu"
    if name in ("auto", "cuda"):
        index = local_rank or 0
        if index >= count:
            raise DcorrError(f"LOCAL_RANK {index} but only {count} CUDA device(s) are visible")
        return f"cuda:{index}"
    index = int(name.split(":")[1])
    if index >= count:
        raise DcorrError(f"--device {name}: only {count} CUDA device(s) are visible")
    return name


def pick_device(name: str = "auto"):
    """torch.device for `name` (device_name with this process's CUDA and LOCAL_RANK); sets the
    current CUDA device so NCCL and every `.cuda()` default follow it."""
    import torch

    rank = os.environ.get("LOCAL_RANK")
    cuda = torch.cuda.is_available()
    dev = torch.device(device_name(name, cuda, torch.cuda.device_count() if cuda else 0,
                                   int(rank) if rank and rank.isdigit() else None))
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return dev


def follow_omp_threads() -> None:
    """Build workers run one process per core with OMP_NUM_THREADS=1: torch follows it."""
    import torch

    if os.environ.get("OMP_NUM_THREADS", "").isdigit():
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
