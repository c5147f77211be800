"""The outlier-level ablation's protocol: evaluation at the training N, the endpoints (AP against a
brute-force reference), honest intervals (coverage in simulation, below 0 against an all-zero
row), the controlled outlier mix, the pilot's arithmetic, --eval-every, and the command end to end."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import dcorr, fake_dataset

from dcorr.model.metrics import average_precision
from dcorr.pipelines.intervals import paired_interval, spearman, t_interval


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("abl")
    out = {}
    for name, scene in (("train", "synthetic:small@1"), ("held", "synthetic:small@2")):
        out[name] = root / name
        dcorr("build", "--source", scene, "--out", str(out[name]), "--max-pairs", "6", "--quiet", "--workers", "1")
    return out


@pytest.mark.slow
def test_eval_uses_the_training_n_and_the_same_n_of_every_pair(data, tmp_path):
    ft = tmp_path / "ft"
    dcorr("finetune", "--shards", str(data["train"]), "--out", str(ft), "--preset", "tiny", "--steps", "2",
          "--num-corr", "128", "--quiet")
    ck = str(ft / "last.ckpt")
    rep = json.loads(dcorr("eval", "--shards", str(data["held"]), "--checkpoint", ck, "--json").stdout)
    assert rep["num_corr"] == 128 and rep["overall"]["num_corr"] == 128  # regression: it evaluated all 2000
    again = json.loads(dcorr("eval", "--shards", str(data["held"]), "--checkpoint", ck, "--json").stdout)
    assert [p["ap"] for p in rep["pairs"]] == [p["ap"] for p in again["pairs"]]  # the same N of each pair
    full = json.loads(dcorr("eval", "--shards", str(data["held"]), "--checkpoint", ck, "--json", "--num-corr", "0")
                      .stdout)
    assert full["num_corr"] == 0 and full["overall"]["n_pairs"] == rep["overall"]["n_pairs"]
    table = dcorr("eval", "--shards", str(data["held"]), "--checkpoint", ck).stdout
    assert "128" in table


def brute_ap(score, label) -> float:
    """AP by its definition: over every distinct threshold t (descending), precision at t times the
    recall gained at t."""
    score, label = np.asarray(score, float), np.asarray(label, bool)
    ap, prev_r = 0.0, 0.0
    for t in sorted(set(score), reverse=True):
        pred = score >= t
        p = (pred & label).sum() / pred.sum()
        r = (pred & label).sum() / label.sum()
        ap += (r - prev_r) * p
        prev_r = r
    return ap


def test_average_precision_against_brute_force_with_ties():
    assert average_precision([0.9, 0.8, 0.1], [1, 1, 0]) == 1.0
    assert average_precision([0.1, 0.8, 0.9], [1, 0, 0]) == pytest.approx(1 / 3)
    assert average_precision([0.5, 0.5, 0.5, 0.5], [1, 0, 1, 0]) == pytest.approx(0.5)  # one tie group
    assert np.isnan(average_precision([0.3, 0.2], [0, 0]))  # no positive: undefined, not 0
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(2, 40))
        score = rng.integers(0, 6, n) / 5.0  # many ties
        label = rng.random(n) < 0.4
        if label.any():
            assert average_precision(score, label) == pytest.approx(brute_ap(score, label), abs=1e-12)


def test_paired_t_interval_covers_a_known_delta_at_the_stated_rate():
    """200 simulated 6-seed experiments, true Δ = 0.02, seed-level noise shared by both arms (the
    fine-tuning order) plus each arm's own: the 95 % interval covers Δ in 90–99 % of them."""
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(200):
        shared = rng.normal(0, 0.01, 6)
        a = 0.40 + 0.02 + shared + rng.normal(0, 0.007, 6)
        b = 0.40 + shared + rng.normal(0, 0.007, 6)
        _, lo, hi = paired_interval(a, b)
        hits += lo <= 0.02 <= hi
    assert 0.90 <= hits / 200 <= 0.99


def test_an_interval_against_an_all_zero_row_reaches_below_zero_when_the_truth_is_zero():
    """The old bootstrap could not: every resample of an all-zero row and a near-zero one started at
    +0.00. A truth of 0 must be inside the interval."""
    arm = np.array([0.0, 0.0, 0.01, 0.0, 0.004, 0.0])  # AUC@5 at CPU scale: mostly 0
    d, lo, hi = paired_interval(arm, np.zeros(6))
    assert d > 0 and lo < 0 < hi
    m, lo1, hi1 = t_interval([0.5])
    assert m == 0.5 and np.isnan(lo1) and np.isnan(hi1)  # one seed: no interval at all, not a zero-width one
    assert spearman([0.1, 0.2, 0.3], [3.0, 2.0, 1.0]) == pytest.approx(-1.0)


def test_the_controlled_mix_reads_the_requested_outlier_ratio(tmp_path):
    from dcorr.manifests.geometry import REPROJ_TH_PX
    from dcorr.model.conf import LoaderConf
    from dcorr.model.data import make_pipeline

    rng = np.random.default_rng(3)
    samples = []
    for _ in range(6):
        err = rng.uniform(0, 10, 600)
        err[rng.choice(600, 60, replace=False)] = np.nan  # unlabelled: neither side of the mix
        samples.append({"corr": rng.uniform(0, 400, (600, 4)), "kept": rng.random(600) < 0.3, "gt_reproj": err})
    ds = fake_dataset(tmp_path / "ds", samples)
    errs = {f"s000-fake-{k:06d}-{k + 1:06d}": s["gt_reproj"] for k, s in enumerate(samples)}
    for r in (0.0, 0.1, 0.25, 0.5):
        conf = LoaderConf(shards=(str(ds),), mode="pretrain", pretrain_on=f"gt@{r}", num_kept=256, min_kept=16,
                          batch=1, resampled=False, shuffle=0)
        ratios = []
        for b in make_pipeline(conf):
            e = errs[b["key"][0]][b["index"][0].numpy()]
            assert not np.isnan(e).any()  # only labelled putatives are mixed
            ratios.append(float(np.mean(e >= REPROJ_TH_PX)))
        assert len(ratios) == 6 and abs(np.mean(ratios) - r) <= 0.01, (r, ratios)


def test_seeds_needed_follows_the_paired_t_power_formula():
    """Hand computation: paired SD 0.7 points, Δ = 1 point. S = 6: (t.975,5 = 2.571 + t.80,5 = 0.920)
    × 0.7 / √6 = 0.998 ≤ 1; S = 5: (2.776 + 0.941) × 0.7 / √5 = 1.163 > 1."""
    from dcorr.pipelines.intervals import seeds_needed

    assert seeds_needed(0.007, 0.01) == 6
    assert seeds_needed(0.007, 0.02) == 4  # S = 4: (3.182 + 0.978) × 0.7 / 2 = 1.456 ≤ 2; S = 3: 2.23 > 2
    assert seeds_needed(0.0, 0.01) == 2


@pytest.mark.slow
def test_finetune_eval_every_records_the_endpoint_over_steps(data, tmp_path):
    ft = tmp_path / "ft"
    dcorr("finetune", "--shards", str(data["train"]), "--out", str(ft), "--preset", "tiny", "--steps", "4",
          "--eval-every", "2", "--eval-shards", str(data["held"]), "--quiet")
    rows = [json.loads(x) for x in (ft / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval" in r]
    assert [r["step"] for r in evals] == [2, 4]
    assert all(0 <= r["eval"]["ap"] <= 1 and r["eval"]["n_pairs"] > 0 for r in evals)
    assert (ft / "eval.png").stat().st_size > 1000


ABLATE = ["ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2",
          "--eval-source", "synthetic:small@3", "--preset", "tiny", "--quiet"]


@pytest.mark.slow
def test_ablate_same_putative_arms_mix_intervals_and_resume(tmp_path):
    out = tmp_path / "abl"
    args = [*ABLATE, "--matchers", "sift-nn,sift-nn+ransac,sift-nn+gt@0.25", "--seeds", "2", "--out", str(out)]
    dcorr(*args)
    doc = json.loads((out / "ablation.json").read_text())
    res = {r["setting"]: r for r in doc["rows"]}
    assert doc["endpoint"] == "ap"
    assert list(res) == ["none", "none+copy", "sift-nn", "sift-nn+ransac", "sift-nn+gt@0.25", "sift-nn+gt",
                         "sift-nn+gt@1.0"]
    # one build serves every same-putative arm; what each arm read is measured, in the order asked
    assert len(list((out / "data").glob("pre-*"))) == 1
    assert res["sift-nn"]["input_outlier_gt"] > res["sift-nn+ransac"]["input_outlier_gt"] > 0
    assert abs(res["sift-nn+gt@0.25"]["input_outlier_gt"] - 0.25) <= 0.01
    assert res["sift-nn+gt"]["input_outlier_gt"] == 0.0
    assert res["sift-nn+gt@1.0"]["input_outlier_gt"] == 1.0  # the positive control: the same putatives, all false
    for name, r in res.items():
        assert r["seeds"] == 2 and r["eval_pairs"] > 0 and 0 <= r["value"] <= 1
        assert r["value_lo"] <= r["value"] <= r["value_hi"]
        if name != "none":
            assert r["vs_none_lo"] <= r["vs_none"] <= r["vs_none_hi"] and r["vs_none_seeds"] == 2
        if name not in ("none", "none+copy", "sift-nn+gt"):  # paired with the GT arm seed by seed
            assert r["vs_gt_seeds"] == 2 and r["vs_copy_seeds"] == 2
        if name != "none":  # every arm with a CorrMAE: its held-out reconstruction against copy-nearest
            assert r["rec_over_copy"] == pytest.approx(r["rec"] / r["rec_copy_nearest"])
    curve = doc["outlier_curve"]
    assert curve["arms"] == 5 and curve["seeds"] == 2 and len(curve["adjacent"]) == 4
    x = [res[s]["input_outlier_gt"] for s in ("sift-nn+gt", "sift-nn+gt@0.25", "sift-nn+ransac", "sift-nn",
                                               "sift-nn+gt@1.0")]
    slopes = [np.polyfit(x, [res[s]["per_seed"][k] for s in ("sift-nn+gt", "sift-nn+gt@0.25", "sift-nn+ransac",
                                                              "sift-nn", "sift-nn+gt@1.0")], 1)[0] for k in (0, 1)]
    assert curve["slope"] == pytest.approx(np.mean(slopes))  # the per-seed slopes, by hand
    pc, tc = doc["positive_control"], doc["pretraining_contrast"]
    assert pc["delta"] == pytest.approx(res["sift-nn+gt@1.0"]["vs_gt"]) and pc["seeds"] == 2
    assert tc["delta"] == pytest.approx(res["sift-nn+gt"]["vs_none"]) and tc["direction"] == "> 0"
    from scipy import stats

    d = np.subtract(res["sift-nn+gt"]["per_seed"], res["none"]["per_seed"])  # one-sided: mean − t.95 · SE
    assert tc["lo"] == pytest.approx(d.mean() - stats.t.ppf(0.95, 1) * d.std(ddof=1) / np.sqrt(2))
    assert tc["hi"] is None and tc["separates"] == (tc["lo"] > 0)
    md = (out / "ablation.md").read_text()
    assert md.startswith("Pre-training contrast") and "Positive control" in md and "copy-init" in md
    assert "Outlier curve" in md
    assert (out / "ablation_ap.png").stat().st_size > 1000
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert len(mtimes) == 14
    dcorr(*args)  # re-run: finished cells are reused, not recomputed
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")} == mtimes
    pilot = dcorr(*ABLATE, "--matchers", "sift-nn", "--seeds", "2", "--out", str(out), "--pilot").stdout
    assert "pre-training seeds 100..103" in pilot and "pre-training contrast (GT inliers − none)" in pilot
    assert "positive control (100 % outliers − GT inliers)" in pilot
    assert len(list((out / "cells").glob("sift-nn_gt-s*.json"))) == 6  # the pilot's 4 seeds (100–103), none reused
    dcorr(*args, "--control-seeds", "4")  # the positive control's arms get 4 seeds, the others 2
    doc = json.loads((out / "ablation.json").read_text())
    res = {r["setting"]: r for r in doc["rows"]}
    assert res["sift-nn+gt@1.0"]["seeds"] == res["sift-nn+gt"]["seeds"] == 4 and res["sift-nn"]["seeds"] == 2
    assert doc["positive_control"]["seeds"] == 4 and res["sift-nn"]["vs_gt_seeds"] == 2


@pytest.mark.slow
def test_the_copy_init_control_starts_from_the_pretrained_arms_init(tmp_path):
    """The copy-init row's --init is the CorrMAE a pre-training run of the same seed starts from: its
    parameters equal those of a 1-step run at lr 1e-12 (BatchNorm buffers move in a forward; weights
    by ~1e-12)."""
    import torch

    from dcorr.pipelines.ablate import _untrained_init
    from dcorr.pipelines.conf import AblateConf

    data = tmp_path / "d"
    dcorr("build", "--source", "synthetic:small@1", "--out", str(data), "--max-pairs", "4", "--quiet", "--workers", "1")
    conf = AblateConf(("synthetic:small@1",), ("sift-nn",), (), (), preset="tiny")
    init = torch.load(_untrained_init(tmp_path / "abl", conf, seed=3), weights_only=True)["model"]
    dcorr("pretrain", "--shards", str(data), "--out", str(tmp_path / "p"), "--preset", "tiny", "--steps", "1",
          "--lr", "1e-12", "--seed", "3", "--quiet")
    ran = torch.load(tmp_path / "p" / "last.ckpt", weights_only=True)["model"]
    params = [k for k in init if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert len(params) > 20
    for k in params:
        torch.testing.assert_close(init[k], ran[k], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_ablate_refuses_evaluation_on_training_scenes(tmp_path):
    p = dcorr("ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2", "--eval-source",
              "synthetic:small@2", "--preset", "tiny", "--quiet", "--matchers", "sift-nn", "--out", str(tmp_path / "a"),
              check=False)
    assert p.returncode == 2 and "not held out" in p.stderr and "synthetic:small@2" in p.stderr


def test_ablate_flags_reach_each_split_and_stage():
    """--gaps for every build, --eval-gaps for the evaluation build only; --steps for both stages,
    --finetune-steps for fine-tuning only."""
    from dcorr.pipelines.cli_train import _split_values, _stage_values, ablation_train_options
    from dcorr.pipelines.options import collect

    both, shared = ablation_train_options()
    kw = {o.key: None for o in both} | {"finetune_" + o.key: None for o in shared}
    kw |= {"steps": 200, "finetune_steps": 300, "num_kept": 256, "num_corr": 256}
    stages = _stage_values(kw)
    assert stages == {"pretrain": {"steps": 200, "num_kept": 256}, "finetune": {"steps": 300, "num_corr": 256}}
    kw = {k: None for k in ("max_pairs", "gaps", "stride", "finetune_max_pairs", "finetune_gaps", "finetune_stride",
                            "eval_max_pairs", "eval_gaps", "eval_stride")} | {"gaps": "10,20", "eval_gaps": "60,90",
                                                                                "eval_max_pairs": 100}
    splits = _split_values(kw)
    assert splits["pretrain"] == {"gaps": "10,20"} and splits["eval"] == {"gaps": "60,90", "max_pairs": 100}
    from dcorr.pipelines.conf import AblateConf

    assert {o.key for o in collect(AblateConf)} >= {"seeds", "endpoint"}


def test_t_intervals_use_t_at_every_seed_count_beyond_30():
    """The old table switched to 1.96 above 30 seeds (too narrow); scipy's t: 2.0395 at 31 degrees."""
    from scipy import stats

    from dcorr.pipelines.intervals import t975

    assert t975(31) == pytest.approx(2.0395, abs=1e-4) and t975(31) > 1.96
    v = np.random.default_rng(0).normal(0, 1, 40)
    m, lo, hi = t_interval(v)
    assert hi - m == pytest.approx(stats.t.ppf(0.975, 39) * v.std(ddof=1) / np.sqrt(40))


def _cell(setting, seed, k, value, x=None):
    return {"setting": setting, "seed": seed, "finetune_seed": seed + 1000 * k, "pairs": [{"ap": value}],
            "input_outlier_gt": x, "curve": []}


def test_nested_seeds_average_within_a_pretraining_seed_and_pair_by_it():
    """--finetune-seeds K: a pre-training seed's value is the mean of its K fine-tunings, the unit of
    replication is the pre-training seed (S − 1 degrees of freedom, not S·K − 1), contrasts pair seeds."""
    from scipy import stats

    from dcorr.pipelines.ablate_report import pretraining_contrast, seed_values, summarise_rows

    cells = []
    vals = {"none": {0: (0.50, 0.52), 1: (0.40, 0.44), 2: (0.45, 0.47)},
            "sift-nn+gt": {0: (0.60, 0.58), 1: (0.47, 0.49), 2: (0.50, 0.56)}}
    for arm, by in vals.items():
        for seed, vs in by.items():
            cells += [_cell(arm, seed, k, v, 0.0 if arm == "sift-nn+gt" else None) for k, v in enumerate(vs)]
    assert seed_values([c for c in cells if c["setting"] == "none"], "ap") == pytest.approx({0: 0.51, 1: 0.42,
                                                                                             2: 0.46})
    rows, _ = summarise_rows(cells, "ap")
    gt = next(r for r in rows if r["setting"] == "sift-nn+gt")
    d = np.array([0.59 - 0.51, 0.48 - 0.42, 0.53 - 0.46])
    assert gt["seeds"] == 3 and gt["finetune_seeds"] == 2
    assert gt["vs_none"] == pytest.approx(d.mean())
    half = stats.t.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)  # df = 2: pre-training seeds
    assert gt["vs_none_hi"] - gt["vs_none"] == pytest.approx(half)
    tc = pretraining_contrast(rows)
    assert tc["lo"] == pytest.approx(d.mean() - stats.t.ppf(0.95, 2) * d.std(ddof=1) / np.sqrt(3))
    assert tc["separates"] is True and tc["seeds"] == 3


def test_the_endpoint_window_averages_the_evaluations_inside_it():
    from dcorr.pipelines.ablate_report import endpoint_steps, endpoint_value

    row = {"pairs": [{"ap": 0.9}], "curve": [{"step": s, "ap": s / 1000} for s in (25, 50, 75, 100, 125, 150)]}
    assert endpoint_steps(row, "ap", (25, 100)) == [25, 50, 75, 100]
    assert endpoint_value(row, "ap", (25, 100)) == pytest.approx(0.0625)
    assert endpoint_value(row, "ap") == pytest.approx(0.125)  # default: the last 3 (100, 125, 150)


def test_the_outlier_curves_slope_interval_holds_its_rate_at_four_seeds():
    """The percentile bootstrap of ρ over 4 seeds excluded 0 in 12 % of experiments without an effect;
    the t-interval of the per-seed slope: at most its nominal 5 % (here, 400 null experiments)."""
    from dcorr.pipelines.ablate_report import outlier_curve

    rng = np.random.default_rng(1)
    x = [0.0, 0.25, 0.6, 1.0]
    false = 0
    for _ in range(400):
        seed_effect = rng.normal(0, 0.02, 4)  # shared by every arm of a pre-training seed
        rows = {}
        for a, xi in enumerate(x):
            per = list(0.5 + seed_effect + rng.normal(0, 0.01, 4))
            rows[f"arm{a}"] = {"setting": f"arm{a}", "input_outlier_gt": xi, "per_seed": per, "seed_list": [0, 1, 2, 3],
                              "value": float(np.mean(per))}
        c = outlier_curve(rows)
        false += c["lo"] > 0 or c["hi"] < 0
    assert false / 400 <= 0.075
