"""`dcorr benchmark` on pair lists written from synthetic scenes with exact geometry (docs/benchmarks.md):
the SuperGlue / LoFTR text format and LoFTR's MegaDepth scene-info .npz, each imported with `dcorr
import` and benchmarked with the command as written, under each protocol.

    .venv/bin/python bench/benchmark_synthetic.py [--out DIR] [--scene default@13] [--pairs 40] [--list-only]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

DCORR = str(Path(sys.executable).with_name("dcorr"))


def write_list(out: Path, scene: str, n_pairs: int, gaps=(30, 60, 90)) -> Path:
    """SuperGlue's format (img0 img1 rot0 rot1 K0 K1 T_0to1), frames rendered from `scene`."""
    from dcorr.datagen.sources import synthetic

    sc = synthetic.scene(scene)
    K = synthetic.intrinsics(sc)
    imgs = out / "images"
    imgs.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    lines = []
    for _ in range(n_pairs):
        gap = int(rng.choice(gaps))
        i = int(rng.integers(0, sc.n_frames - gap))
        j = i + gap
        T = {k: synthetic.pose(sc, k, 0) for k in (i, j)}
        for k in (i, j):
            if not (imgs / f"{k}.png").exists():
                cv2.imwrite(str(imgs / f"{k}.png"), synthetic.render(sc, T[k], 0, k)[0][..., ::-1])
        f = lambda a: " ".join(repr(float(x)) for x in np.ravel(a))  # noqa: E731
        lines.append(f"{i}.png {j}.png 0 0 {f(K)} {f(K)} {f(T[j] @ np.linalg.inv(T[i]))}")
    path = out / "pairs_with_gt.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("out/benchmark-synthetic"))
    ap.add_argument("--scene", default="default@13")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--list-only", action="store_true", help="write and import the pair list, run no benchmark")
    a = ap.parse_args()
    lst = write_list(a.out, a.scene, a.pairs)
    posed = a.out / "posed.json"
    cmds = [[DCORR, "import", "pairs", str(lst), "--images", str(a.out / "images"), "--out", str(posed)]]
    if a.list_only:
        run_all(cmds)
        return
    # as the references run them: every putative straight to the protocol's estimator
    rows = ["--matcher", "sift-nn+none", "--matcher", "sift-ratio+none", "--matcher", "xfeat-lighterglue+none"]
    for proto in ("superglue", "loftr", "oanet", "gluefactory"):
        cmds.append([DCORR, "benchmark", "--source", str(posed), *rows, "--protocol", proto, "--out",
                     str(a.out / proto), "--quiet"])
    run_all(cmds)


def run_all(cmds: list[list[str]]) -> None:
    for c in cmds:
        print("$ " + " ".join(Path(x).name if x == DCORR else x for x in c), flush=True)
        p = subprocess.run(c, text=True, capture_output=True)
        print(p.stdout.strip() or p.stderr.strip(), flush=True)
        if p.returncode:
            sys.exit(p.returncode)


if __name__ == "__main__":
    main()
