"""Experiment v4 (docs/ablation.md#experiment-v4): the paper's CorrMAE on a diverse corpus, fine-tuned
on few labelled pairs of another domain, the endpoint where initialisation matters.

Data: pre-training on examples/diverse-mini.toml (60 synthetic rooms + the visp_cube video with SfM
GT), fine-tuning on 30 labelled pairs of the `wide` family (another lens and motion: wide@1–3, 10
pairs each), evaluation on held-out wide@11–14 (30 pairs each) and the real stereo_chessboard rig
(13 pairs).

  --part pilot   seeds 100–102 (never the main run's): GT-inlier and 100 %-outlier pre-training, and
                 no pre-training, each fine-tuned with 2 seeds per pre-training seed for 200 steps,
                 evaluated every 25; prints per step the two contrasts (pre-trained − none, control −
                 GT) with their SD over pre-training seeds, for the candidate endpoints, and the seeds
                 each needs at 80 % power (one-sided) — from which the main run's design is fixed
  --part main    the pre-registered `dcorr ablate` run (its command, seeds, endpoints: docs/ablation.md),
                 then the sanity target on held-out rooms of the pre-training domain
  --part curves  the main run's AP per arm and fine-tuning step (means over its cells)

    python bench/ablation_v4.py --part pilot|main [--out DIR] [--data DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dcorr.manifests.layout import DATASET_JSON

BIN = Path(sys.executable).parent
DCORR = str(BIN / "dcorr")
REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "examples" / "diverse-mini.toml"
FT = [f"synthetic:wide@{k}" for k in (1, 2, 3)]
EV = [f"synthetic:wide@{k}" for k in (11, 12, 13, 14)]
MODEL = ["--channels", "32", "--batch", "8", "--lr", "1e-3"]
PRE = [*MODEL, "--num-kept", "256", "--min-kept", "32", "--steps", "2000", "--decoder-knn", "0", "--augment", "0"]
FINE = [*MODEL, "--num-corr", "256", "--steps", "200", "--eval-every", "25"]
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run(cmd: list[str], threads: int = 1) -> subprocess.CompletedProcess:
    env = {**os.environ, **(ONE_THREAD if threads == 1 else {}), "GLOG_minloglevel": "2"}
    return subprocess.run(cmd, check=True, text=True, capture_output=True, env=env)


def rig_json(data: Path) -> Path | None:
    root = Path(os.environ.get("DCORR_DATA", REPO.parent / "shared" / "data")) / "stereo_chessboard" / "gt.json"
    if not root.exists():
        return None
    out = data / "rig.json"
    if not out.exists():
        run([DCORR, "import", "stereo", str(root), "--out", str(out)])
    return out


def builds(data: Path) -> dict:
    d = {"pre": data / "pre", "ft": data / "ft", "ev": data / "ev"}
    rig = rig_json(data)
    ev_sources = [a for s in EV for a in ("--source", s)] + (["--source", str(rig)] if rig else [])
    cmds = {"pre": ["--spec", str(SPEC)],
            "ft": [*[a for s in FT for a in ("--source", s)], "--max-pairs", "10", "--seed", "0"],
            "ev": [*ev_sources, "--max-pairs", "30", "--seed", "1"]}
    for k, opts in cmds.items():
        if not (d[k] / DATASET_JSON).exists():
            t = time.perf_counter()
            run([DCORR, "build", *opts, "--out", str(d[k]), "--quiet"], threads=2)
            print(f"built {k} in {time.perf_counter() - t:.0f} s", flush=True)
    return d


def pretrain(out: Path, d: dict, on: str, seed: int) -> Path:
    run_dir = out / f"pre-{on.replace('@', '-')}-s{seed}"
    if not (run_dir / "pretrain_eval.json").exists():
        run([DCORR, "pretrain", "--shards", str(d["pre"]), "--eval-shards", str(d["ev"]), "--out", str(run_dir),
             "--pretrain-on", on, "--seed", str(seed), "--eval-every", "500", *PRE, "--quiet"])
    return run_dir


def finetune(out: Path, d: dict, name: str, init: Path | None, seed: int) -> list[dict]:
    run_dir = out / f"ft-{name}-s{seed}"
    if not (run_dir / "last.ckpt").exists() or not (run_dir / "done").exists():
        extra = ["--init", str(init / "last.ckpt")] if init else []
        run([DCORR, "finetune", "--shards", str(d["ft"]), "--eval-shards", str(d["ev"]), "--out", str(run_dir),
             "--seed", str(seed), *FINE, *extra, "--quiet"])
        (run_dir / "done").write_text("")
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{"step": r["step"], **r["eval"]} for r in rows if "eval" in r]


P_SEEDS, K = (100, 101, 102), 2


def ft_seeds(p: int) -> list[int]:
    return [p + 1000 * k for k in range(K)]


def part_pilot(out: Path, data: Path) -> None:
    t0 = time.perf_counter()
    d = builds(data)
    with ThreadPoolExecutor(2) as ex:
        pre = {(on, p): ex.submit(pretrain, out, d, on, p) for on in ("gt", "gt@1.0") for p in P_SEEDS}
        pre = {k: f.result() for k, f in pre.items()}
        jobs = {}
        for p in P_SEEDS:
            for f in ft_seeds(p):
                jobs[("none", p, f)] = ex.submit(finetune, out, d, "none", None, f)
                for on, name in (("gt", "gt"), ("gt@1.0", "control")):
                    jobs[(name, p, f)] = ex.submit(finetune, out, d, f"{name}-p{p}", pre[(on, p)], f)
        curves = {k: v.result() for k, v in jobs.items()}
    print(f"pilot wall: {(time.perf_counter() - t0) / 60:.1f} min on 2 cores", flush=True)
    for on in ("gt", "gt@1.0"):
        reps = [json.loads((pre[(on, p)] / "pretrain_eval.json").read_text()) for p in P_SEEDS]
        print(f"pre-training {on}: held-out rec " + ", ".join(f"{r['model']:.5f}" for r in reps) +
              f" | copy_nearest {reps[0]['copy_nearest']:.5f} homography {reps[0]['homography']:.5f} "
              f"local_affine {reps[0]['local_affine']:.5f} | ÷ copy-nearest " +
              ", ".join(f"{r['model_over_copy_nearest']:.2f}" for r in reps))
    report(curves)


def _windows(steps: list[int]) -> dict[str, list[int]]:
    return {"steps 25–100": [s for s in steps if 25 <= s <= 100], "steps 50–150": [s for s in steps if 50 <= s <= 150],
            "steps 25–200 (area)": [s for s in steps if s >= 25], "last 3": steps[-3:]}


def report(curves: dict) -> None:
    from scipy import stats

    steps = [c["step"] for c in next(iter(curves.values()))]
    ap = {k: {c["step"]: c["ap"] for c in v} for k, v in curves.items()}
    print("| step | none | GT | control | GT − none (SD over P) | control − GT (SD over P) |")
    for s in steps:
        row = {n: np.mean([ap[(n, p, f)][s] for p in P_SEEDS for f in ft_seeds(p)]) for n in ("none", "gt", "control")}
        dg = [np.mean([ap[("gt", p, f)][s] - ap[("none", p, f)][s] for f in ft_seeds(p)]) for p in P_SEEDS]
        dc = [np.mean([ap[("control", p, f)][s] - ap[("gt", p, f)][s] for f in ft_seeds(p)]) for p in P_SEEDS]
        print(f"| {s} | {100 * row['none']:.2f} | {100 * row['gt']:.2f} | {100 * row['control']:.2f} | "
              f"{100 * np.mean(dg):+.2f} ({100 * np.std(dg, ddof=1):.2f}) | "
              f"{100 * np.mean(dc):+.2f} ({100 * np.std(dc, ddof=1):.2f}) |")
    print("\ncandidate endpoints (mean AP over the window), contrasts averaged within pre-training seed:")
    for name, win in _windows(steps).items():
        for label, a, b in (("GT − none", "gt", "none"), ("control − GT", "control", "gt")):
            d = [np.mean([np.mean([ap[(a, p, f)][s] - ap[(b, p, f)][s] for s in win]) for f in ft_seeds(p)])
                 for p in P_SEEDS]
            m, sd = 100 * np.mean(d), 100 * np.std(d, ddof=1)
            need = next((n for n in range(2, 200) if (stats.t.ppf(0.95, n - 1) + stats.t.ppf(0.8, n - 1)) * sd /
                         np.sqrt(n) <= abs(m)), None)
            print(f"  {name:22s} {label:13s} Δ {m:+.2f} SD {sd:.2f} → {need} pre-training seeds (one-sided, 80 %)")


# The main run, pre-registered from the pilot (docs/ablation.md#experiment-v4) before it started.
MAIN_SEEDS, MAIN_FT_SEEDS = 5, 2
ENDPOINT_STEPS, TRANSFER_STEPS = "150:200", "25:100"


def main_command(out: Path, rig: Path | None) -> list[str]:
    ev = [a for s in EV for a in ("--eval-source", s)] + (["--eval-source", str(rig)] if rig else [])
    return [DCORR, "ablate", "--spec", str(SPEC), *[a for s in FT for a in ("--finetune-source", s)], *ev,
            "--finetune-max-pairs", "10", "--eval-max-pairs", "30", "--matchers", "sift-nn,sift-nn+gt@0.25",
            "--preset", "cpu", "--seeds", str(MAIN_SEEDS), "--finetune-seeds", str(MAIN_FT_SEEDS),
            "--endpoint-steps", ENDPOINT_STEPS, "--transfer-steps", TRANSFER_STEPS, "--jobs", "2", "--out", str(out),
            "--quiet"]


def held_rooms(data: Path, runs: list[Path]) -> None:
    """The sanity target on held-out rooms of the pre-training domain (default@200, @201, 60 pairs)."""
    from dcorr.model.checkpoint import load_checkpoint
    from dcorr.model.conf import CorrMAEConf, LoaderConf
    from dcorr.model.corrmae import CorrMAE
    from dcorr.model.pretrain_eval import HeldOut

    held = data / "held-rooms"
    if not (held / DATASET_JSON).exists():
        run([DCORR, "build", "--source", "synthetic:default@200", "--source", "synthetic:default@201", "--out",
             str(held), "--max-pairs", "30", "--seed", "1", "--quiet"], threads=2)
    for r in runs:
        ck = load_checkpoint(r / "last.ckpt")
        mae = CorrMAEConf(**{k: v for k, v in ck["config"]["mae"].items() if k in CorrMAEConf.__dataclass_fields__})
        model = CorrMAE(mae)
        model.load_state_dict(ck["model"])
        rep = HeldOut([str(held)], LoaderConf(num_kept=256, min_kept=32), mae).report(model, "cpu")
        ratio = rep["model_over_copy_nearest"]
        print(f"{r.name}: held-out rooms rec {rep['model']:.5f} (÷ copy-nearest {ratio:.2f}) | "
              + " · ".join(f"{b} {rep[b]:.5f}" for b in ("copy_nearest", "affine", "homography", "local_affine")),
              flush=True)


def part_main(out: Path, data: Path) -> None:
    rig = rig_json(data)
    cmd = main_command(out, rig)
    print("$ " + " ".join(Path(x).name if x == DCORR else x for x in cmd), flush=True)
    t = time.perf_counter()
    p = subprocess.run(cmd, text=True, capture_output=True, env={**os.environ, "GLOG_minloglevel": "2"})
    print(p.stdout.strip() or p.stderr.strip()[-3000:], flush=True)
    print(f"wall: {(time.perf_counter() - t) / 60:.1f} min on 2 cores", flush=True)
    held_rooms(data, sorted((out / "runs").glob("pre-sift-nn_gt-s*")))


def part_curves(out: Path) -> None:
    """The main run's AP curves: per arm and step, the mean over its cells (from cells/*.json)."""
    cells = [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]
    arms = list(dict.fromkeys(c["setting"] for c in cells))
    steps = sorted({p["step"] for c in cells for p in c["curve"]})
    print("| step | " + " | ".join(arms) + " |")
    print("|---:|" + "---:|" * len(arms))
    for s in steps:
        vals = [np.mean([p["ap"] for c in cells if c["setting"] == a for p in c["curve"] if p["step"] == s])
                for a in arms]
        print(f"| {s} | " + " | ".join(f"{100 * v:.2f}" for v in vals) + " |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=("pilot", "main", "curves"), required=True)
    ap.add_argument("--out", type=Path, default=Path("out/v4"))
    ap.add_argument("--data", type=Path, default=None)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    data = a.data or a.out / "data"
    if a.part == "pilot":
        part_pilot(a.out / "pilot", data)
    elif a.part == "curves":
        part_curves(a.out / "main")
    else:
        part_main(a.out / "main", data)


if __name__ == "__main__":
    main()
