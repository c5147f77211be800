"""The outlier-level experiment at CPU scale, v3: checked before it is believed (README, docs/ablation.md).

Data (as in v1 / v2): pre-training on synthetic:default@11 (SIFT-NN putatives of 60 pairs), fine-tuning
on @12, evaluation on @13 at gaps 60, 90 (120 pairs); the sanity report scores held-out reconstruction
on @13's GT-true sets against the trivial predictors (model/baselines.py).

  --part curve     learning curves (held-out reconstruction every 250 steps) of the paper's model and of
                   the `cpu` preset's, to 5 000 steps, with the trivial predictors as lines
                   (learning_curve.png); and the preset's own 2 000-step run
  --part diagnose  why CorrMAE trailed copy-nearest: variants at the preset's budget (2 000 steps), each
                   scored held out and on its own training pairs (memorisation shows as the gap)
  --part ablate    `dcorr ablate --preset cpu`: the pilot (≥ 4 seeds of GT inliers vs 100 % outliers: the
                   SD of the paired difference), then the run — positive control, copy-init control, the
                   outlier curve 0 / 10 / 25 / 50 % / the matcher's own level — with seeds from the pilot,
                   capped by --max-seeds (the 90-minute budget)
  --part control   the positive control's two arms with --control-seeds seeds (beyond the budget), the
                   report again
  --part schedule  no pre-training, fine-tuned with each LR schedule over the same seeds: does cosine or
                   step decay lower the seed SD of the endpoint (the mean of the last 3 evaluations)?

    python bench/ablation_direction.py --part curve|diagnose|ablate|schedule|all [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dcorr.manifests.layout import DATASET_JSON

BIN = Path(sys.executable).parent
DCORR = str(BIN / "dcorr")
ARMS = "sift-nn,sift-nn+gt@0.1,sift-nn+gt@0.25,sift-nn+gt@0.5"  # + none, copy-init, GT (0 %), 100 % (controls)
SCENES = dict(pre="synthetic:default@11", ft="synthetic:default@12", ev="synthetic:default@13")
DATA = ["--max-pairs", "60", "--eval-gaps", "60,90", "--eval-stride", "3", "--eval-max-pairs", "120"]
PAPER = ["--channels", "32", "--num-kept", "256", "--min-kept", "32", "--batch", "8", "--lr", "1e-3"]  # v1/v2 sizes
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run(cmd: list[str], threads: int = 1, **kw) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, **(ONE_THREAD if threads == 1 else {})}
    return subprocess.run(cmd, check=True, text=True, capture_output=True, env=env, **kw)


def data(out: Path) -> dict:
    """The experiment's three builds (the ones `dcorr ablate` makes, with the same options)."""
    d = {"pre": out / "data" / "pre", "ft": out / "data" / "ft", "ev": out / "data" / "ev"}
    specs = {"pre": (SCENES["pre"], ["--max-pairs", "60", "--seed", "0"]),
             "ft": (SCENES["ft"], ["--max-pairs", "60", "--seed", "0"]),
             "ev": (SCENES["ev"], ["--gaps", "60,90", "--stride", "3", "--max-pairs", "120", "--seed", "1"])}
    for k, (src, opts) in specs.items():
        if not (d[k] / DATASET_JSON).exists():
            run([DCORR, "build", "--source", src, "--matcher", "sift-nn", "--filter", "ransac", *opts, "--out",
                 str(d[k]), "--quiet"], threads=2)
    return d


def pretrain(run_dir: Path, shards, held: Path, extra: list[str], steps: int, every: int | None = None) -> dict:
    if not (run_dir / "pretrain_eval.json").exists():
        cmd = [DCORR, "pretrain", *[a for s in shards for a in ("--shards", str(s))], "--eval-shards", str(held),
               "--out", str(run_dir), "--steps", str(steps), "--pretrain-on", "gt", *extra, "--quiet"]
        resumed = (run_dir / "last.ckpt").exists()  # an interrupted bench: continue it, its wall is then partial
        t = time.perf_counter()
        run(cmd + (["--eval-every", str(every)] if every else []) + (["--resume"] if resumed else []))
        (run_dir / "wall.json").write_text(json.dumps({"s": None if resumed else time.perf_counter() - t}))
    rep = json.loads((run_dir / "pretrain_eval.json").read_text())
    rep["wall_s"] = json.loads((run_dir / "wall.json").read_text())["s"] if (run_dir / "wall.json").exists() else None
    return rep


BASELINES = ("mean", "copy_nearest", "affine", "homography", "local_affine")


def part_curve(out: Path) -> None:
    d = data(out)
    runs = {"paper model (no options), lr 1e-3": (PAPER, 5000), "cpu preset's model and lr, to 5 000 steps":
            (["--preset", "cpu"], 5000), "cpu preset (2 000 steps)": (["--preset", "cpu"], 2000)}
    with ThreadPoolExecutor(2) as ex:
        reps = dict(zip(runs, ex.map(lambda kv: pretrain(out / "curve" / re.sub(r"\W+", "_", kv[0]), [d["pre"]],
                                                         d["ev"], kv[1][0], kv[1][1], 250), runs.items()),
                        strict=True))
    first = next(iter(reps.values()))
    print(f"held-out reconstruction (rec_a + rec_b) on {first['pairs']} GT-true sets of {SCENES['ev']} (seed "
          f"{first['seed']}, {first['masked_per_pair']:.0f} masked of {first['set_size']:.0f}); trivial predictors: "
          + ", ".join(f"{b} {first[b]:.5f}" for b in BASELINES))
    print("| run | " + " | ".join(f"step {c['step']}" for c in first["curve"][::4]) + " | final | ÷ copy-nearest "
          "| worse than copy-nearest on | wall |")
    for name, r in reps.items():
        cells = {c["step"]: c["model"] for c in r["curve"]}
        row = [f"{cells.get(c['step'], float('nan')):.5f}" if c["step"] in cells else "–" for c in first["curve"][::4]]
        print(f"| {name} | " + " | ".join(row) + f" | {r['model']:.5f} | {r['model_over_copy_nearest']:.2f} | "
              f"{100 * r['pairs_worse_than_copy_nearest']:.0f} % | {wall(r)} |")
    plot_curve(out / "learning_curve.png", reps, first)


def plot_curve(path: Path, reps: dict, base: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    for name, r in reps.items():
        ax.plot([c["step"] for c in r["curve"]], [c["model"] for c in r["curve"]], "o-", ms=3, label=name)
    for b, ls in zip(BASELINES, (":", "--", "-.", (0, (3, 1, 1, 1)), (0, (1, 1))), strict=True):
        ax.axhline(base[b], color="grey", ls=ls, lw=1, label=f"{b} {base[b]:.4f}")
    ax.set_yscale("log")
    ax.set_xlabel("pre-training step")
    ax.set_ylabel("held-out reconstruction loss (log)")
    ax.set_title("CorrMAE on synthetic:default@11, scored on @13")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def part_diagnose(out: Path) -> None:
    d = data(out)
    many = out / "data" / "many"
    if not (many / DATASET_JSON).exists():  # 60 other rooms, 20 pairs each, none of @11 / @12 / @13
        srcs = [a for s in range(100, 160) for a in ("--source", f"synthetic:default@{s}")]
        run([DCORR, "build", *srcs, "--matcher", "sift-nn", "--filter", "ransac", "--gaps", "10,20,40,60,90",
             "--max-pairs", "20", "--out", str(many), "--quiet"], threads=2)
    cpu = ["--channels", "32", "--num-kept", "256", "--min-kept", "32", "--batch", "8", "--lr", "2e-3"]
    variants = {"paper model": ([d["pre"]], cpu), "+ decoder kNN 8": ([d["pre"]], cpu + ["--decoder-knn", "8"]),
                "+ augment 1": ([d["pre"]], cpu + ["--augment", "1"]),
                "+ both (= --preset cpu)": ([d["pre"]], cpu + ["--decoder-knn", "8", "--augment", "1"]),
                "softmax decoder": ([d["pre"]], cpu + ["--decoder-attention", "softmax"]),
                "2 decoder blocks": ([d["pre"]], cpu + ["--decoder-depth", "2"]),
                "paper model, 60 other scenes (1 198 pairs)": ([many], cpu),
                "+ both, 60 other scenes": ([many], cpu + ["--decoder-knn", "8", "--augment", "1"])}
    with ThreadPoolExecutor(2) as ex:
        reps = dict(zip(variants, ex.map(lambda kv: pretrain(out / "diagnose" / re.sub(r"\W+", "_", kv[0]),
                                                             kv[1][0], d["ev"], kv[1][1], 2000), variants.items()),
                        strict=True))
    print(f"\nwhy CorrMAE trailed copy-nearest: 2 000 steps each, held out on {SCENES['ev']} and on the run's own "
          "training pairs (same masks rule); copy-nearest held out "
          f"{next(iter(reps.values()))['copy_nearest']:.5f}")
    print("| variant | held-out | ÷ copy-nearest | own training pairs | held-out ÷ training | wall |")
    for name, r in reps.items():
        tr = own_pairs(out / "diagnose" / re.sub(r"\W+", "_", name), variants[name][0][0])
        print(f"| {name} | {r['model']:.5f} | {r['model_over_copy_nearest']:.2f} | {tr:.5f} | {r['model'] / tr:.1f} "
              f"| {wall(r)} |")


def wall(r: dict) -> str:
    return "resumed" if r["wall_s"] is None else f"{r['wall_s'] / 60:.1f} min"


def own_pairs(run_dir: Path, shards: Path) -> float:
    """The model's reconstruction on (up to 120 of) its own training pairs, with the report's masks."""
    import torch

    from dcorr.model.checkpoint import load_checkpoint
    from dcorr.model.conf import CorrMAEConf, LoaderConf
    from dcorr.model.corrmae import CorrMAE
    from dcorr.model.pretrain_eval import HeldOut

    ck = load_checkpoint(run_dir / "last.ckpt")
    conf = CorrMAEConf(**{k: v for k, v in ck["config"]["mae"].items() if k in CorrMAEConf.__dataclass_fields__})
    model = CorrMAE(conf)
    model.load_state_dict(ck["model"])
    torch.set_num_threads(1)
    return HeldOut([str(shards)], LoaderConf(num_kept=256, min_kept=32), conf, max_pairs=120).report(model, "cpu")[
        "model"]


def ablate_cmd(out: Path, seeds: int, *extra: str) -> list[str]:
    return [DCORR, "ablate", "--source", SCENES["pre"], "--finetune-source", SCENES["ft"], "--eval-source",
            SCENES["ev"], "--matchers", ARMS, "--out", str(out), "--seeds", str(seeds), "--preset", "cpu", *DATA,
            "--endpoint", "ap", "--jobs", "2", "--quiet", *extra]


def part_ablate(out: Path, delta: float, min_seeds: int, max_seeds: int) -> None:
    t = time.perf_counter()
    abl = out / "ablate"
    pilot = run(ablate_cmd(abl, 4, "--pilot", "--delta", str(delta))).stdout
    print(pilot.strip())
    need = [int(m) for m in re.findall(rf"Δ = {delta:.2f} points at 80 % power: ≈ (\d+) seeds", pilot)]
    seeds = min(max_seeds, max(min_seeds, need[0] if need else min_seeds))
    print(f"seeds per arm: {seeds} (pilot: {need[0] if need else '?'} for Δ = {delta:g}; at least {min_seeds}, at most "
          f"{max_seeds}; pilot {(time.perf_counter() - t) / 60:.1f} min)")
    run(ablate_cmd(abl, seeds))
    print((abl / "ablation.md").read_text())
    print(f"(ablate wall time, pilot included: {(time.perf_counter() - t) / 60:.1f} min on 2 cores, --jobs 2)")


def part_control(out: Path, seeds: int, control_seeds: int) -> None:
    """The positive control with more seeds than the other arms (`--control-seeds`): the one contrast
    the run is checked on, sized past the 90-minute budget when the pilot asks for it."""
    t = time.perf_counter()
    abl = out / "ablate"
    run(ablate_cmd(abl, seeds, "--control-seeds", str(control_seeds)))
    print((abl / "ablation.md").read_text())
    print(f"(the control's {control_seeds - seeds} extra seeds of both arms: {(time.perf_counter() - t) / 60:.1f} min "
          "on 2 cores, --jobs 2)")


def part_schedule(out: Path, seeds: int) -> None:
    """No pre-training, the preset's fine-tuning, constant vs step vs cosine LR, same seeds and data."""
    abl = out / "ablate" / "data"
    ft, ev = abl / "finetune", abl / "eval"
    if not ft.exists():
        raise SystemExit(f"{ft} missing: run --part ablate first (it builds the data)")
    jobs = [(s, k) for s in ("constant", "step", "cosine") for k in range(seeds)]

    def one(job):
        sched, seed = job
        r = out / "schedule" / f"{sched}-s{seed}"
        if not (r / "last.ckpt").exists():
            run([DCORR, "finetune", "--shards", str(ft), "--eval-shards", str(ev), "--out", str(r), "--preset", "cpu",
                 "--lr-schedule", sched, "--seed", str(seed), "--quiet"])
        pts = [json.loads(x)["eval"] for x in (r / "metrics.jsonl").read_text().splitlines() if '"eval"' in x]
        return sched, float(np.mean([p["ap"] for p in pts[-3:]])), float(pts[-1]["ap"])

    with ThreadPoolExecutor(2) as ex:
        res = list(ex.map(one, jobs))
    print(f"\nfine-tuning LR schedule, no pre-training, {seeds} seeds, --preset cpu (300 steps, evaluated every 50): "
          "AP in points, mean ± SD over seeds")
    print("| schedule | last-3 mean (steps 200, 250, 300) | SD | final step only | SD |")
    for sched in ("constant", "step", "cosine"):
        a = 100 * np.array([m for s, m, _ in res if s == sched])
        f = 100 * np.array([x for s, _, x in res if s == sched])
        print(f"| {sched} | {a.mean():.2f} | {a.std(ddof=1):.2f} | {f.mean():.2f} | {f.std(ddof=1):.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", default="all", choices=("curve", "diagnose", "ablate", "control", "schedule", "all"))
    ap.add_argument("--out", type=Path, default=Path("out/ablation-direction-v3"))
    ap.add_argument("--delta", type=float, default=2.0, help="the Δ AP (points) the main run should resolve")
    ap.add_argument("--min-seeds", type=int, default=4)
    ap.add_argument("--max-seeds", type=int, default=4, help="the cap that keeps the ablation within 90 min")
    ap.add_argument("--control-seeds", type=int, default=8, help="--part control: seeds of the positive control")
    ap.add_argument("--schedule-seeds", type=int, default=6)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    for part, fn in (("curve", lambda: part_curve(a.out)), ("diagnose", lambda: part_diagnose(a.out)),
                     ("ablate", lambda: part_ablate(a.out, a.delta, a.min_seeds, a.max_seeds)),
                     ("control", lambda: part_control(a.out, a.max_seeds, a.control_seeds)),
                     ("schedule", lambda: part_schedule(a.out, a.schedule_seeds))):
        if a.part in (part, "all"):
            fn()


if __name__ == "__main__":
    main()
