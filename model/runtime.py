"""Where a model runs: the one device rule shared by the trainer, eval, the pruner filter and the
learned matchers."""
from __future__ import annotations

import os

import torch


def pick_device(name: str = "auto") -> torch.device:
    """'auto' → CUDA when present, else CPU; 'cuda[:N]' without CUDA is a ValueError (one line)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but torch sees no CUDA device (use --device cpu or auto)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name!r}: auto, cpu or cuda[:N]") from None


def follow_omp_threads() -> None:
    """Build workers run one process per core with OMP_NUM_THREADS=1: torch follows it."""
    if os.environ.get("OMP_NUM_THREADS", "").isdigit():
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
