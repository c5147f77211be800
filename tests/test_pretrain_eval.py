"""The pre-training sanity report: each trivial predictor against a hand computation on constructed
sets, the report scoring the model on exactly the masks the predictors see, and `pretrain
--eval-shards` writing pretrain_eval.json with the curve."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from helpers import dcorr

from dcorr.model.baselines import FUNCS, PREDICTORS, reconstruction_loss


def planar_set(rng, n=200, H=None):
    """Correspondences (a, b) with a = H(b) exactly."""
    H = H if H is not None else np.array([[1.1, 0.05, 0.02], [-0.04, 0.95, -0.03], [0.3, -0.2, 1.0]])
    b = rng.uniform(-0.5, 0.5, (n, 2))
    p = np.c_[b, np.ones(n)] @ H.T
    return np.c_[p[:, :2] / p[:, 2:], b]  # columns: a (image A), b (image B)


def test_the_homography_predictor_is_exact_on_a_planar_scene_and_the_affine_is_not():
    rng = np.random.default_rng(0)
    corr = planar_set(rng)
    masked, visible = np.arange(120), np.arange(120, 200)
    # branch A maps b → a = H(b); branch B maps a → b = H⁻¹(a): both exact homographies
    assert reconstruction_loss("homography", corr, masked, visible) < 1e-14
    assert reconstruction_loss("affine", corr, masked, visible) > 1e-5  # a projective map is not affine
    assert reconstruction_loss("mean", corr, masked, visible) > reconstruction_loss("copy_nearest", corr, masked,
                                                                                     visible)


def test_affine_and_local_affine_are_exact_on_an_affine_scene():
    rng = np.random.default_rng(1)
    corr = planar_set(rng, H=np.array([[0.9, 0.2, 0.1], [-0.1, 1.2, -0.05], [0, 0, 1.0]]))
    masked, visible = np.arange(100), np.arange(100, 200)
    for name in ("affine", "local_affine", "homography"):
        assert reconstruction_loss(name, corr, masked, visible) < 1e-14, name


def test_copy_nearest_and_mean_by_hand():
    # visible: b = (0, 0) → a = (1, 1); b = (1, 0) → a = (5, 5); query b = (0.2, 0) is nearest to (0, 0)
    vis_b, vis_a, q = np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0, 1.0], [5.0, 5.0]]), np.array([[0.2, 0.0]])
    np.testing.assert_array_equal(FUNCS["copy_nearest"](vis_b, vis_a, q), [[1.0, 1.0]])
    np.testing.assert_array_equal(FUNCS["mean"](vis_b, vis_a, q), [[3.0, 3.0]])
    # the loss counts both branches: set {visible 0, 1; masked 2}, masked a = (2, 1), b = (0.2, 0)
    corr = np.array([[1.0, 1.0, 0.0, 0.0], [5.0, 5.0, 1.0, 0.0], [2.0, 1.0, 0.2, 0.0]])
    # branch A: copy a of visible 0 → (1, 1): error (1² + 0²) = 1; branch B: a = (2, 1) is nearest a = (1, 1)
    # (distance √1 against √25) → b = (0, 0): error 0.2² = 0.04
    assert reconstruction_loss("copy_nearest", corr, np.array([2]), np.array([0, 1])) == pytest.approx(1.04)


def test_local_affine_uses_the_k_nearest_only():
    """Two affine maps on the two halves of the image: a local affine with k neighbours from one
    half is exact there; the global affine is not."""
    rng = np.random.default_rng(2)
    b = rng.uniform(-1, 1, (400, 2))
    left = b[:, 0] < 0
    a = np.where(left[:, None], b @ [[1.0, 0.1], [0.0, 1.0]] + 0.2, b @ [[0.8, 0.0], [0.1, 1.3]] - 0.1)
    far = np.flatnonzero(np.abs(b[:, 0]) > 0.3)  # a gap between the halves: no neighbour across it
    vis, rest = far[::2], far[1::2]
    q = rest[np.abs(b[rest, 0]) > 0.5][:20]
    assert len(q) == 20
    pred = FUNCS["local_affine"](b[vis], a[vis], b[q])
    np.testing.assert_allclose(pred, a[q], atol=1e-9)
    assert np.abs(FUNCS["affine"](b[vis], a[vis], b[q]) - a[q]).max() > 0.05


def test_the_report_scores_the_model_on_the_masks_the_predictors_see(tmp_path, monkeypatch):
    from dcorr.model.conf import CorrMAEConf, LoaderConf
    from dcorr.model.corrmae import CorrMAE
    from dcorr.model.pretrain_eval import HeldOut

    ds = tmp_path / "held"
    dcorr("build", "--source", "synthetic:small@2", "--out", str(ds), "--max-pairs", "4", "--quiet", "--workers", "1")
    conf = CorrMAEConf(channels=16)
    held = HeldOut([str(ds)], LoaderConf(num_kept=64, min_kept=16), conf, seed=3)
    assert held.on == "gt" and len(held.sets) >= 3
    torch.manual_seed(0)
    model = CorrMAE(conf)
    seen = []
    real = CorrMAE.forward

    def spy(self, corr, masks=None, noise=None):
        out = real(self, corr, masks=masks, noise=noise)
        seen.append((corr.clone(), masks[0].clone(), masks[1].clone(), out["gt"].clone()))
        return out

    monkeypatch.setattr(CorrMAE, "forward", spy)
    rep = held.report(model, "cpu")
    got = {}
    for corr, m_idx, v_idx, gt in seen:
        for b in range(len(corr)):
            got[tuple(np.round(corr[b, 0].numpy(), 6))] = (m_idx[b].numpy(), v_idx[b].numpy(), gt[b].numpy(),
                                                           corr[b].numpy())
    for s in held.sets:
        m, v, gt, corr = got[tuple(np.round(s.corr[0], 6))]
        np.testing.assert_array_equal(m, s.masked)  # the model was scored on the predictors' split
        np.testing.assert_array_equal(v, s.visible)
        np.testing.assert_array_equal(gt, s.corr[s.masked])
        assert len(np.intersect1d(s.masked, s.visible)) == 0 and len(s.masked) + len(s.visible) == len(s.corr)
        assert len(s.masked) == round(0.6 * len(s.corr))
    assert set(PREDICTORS) <= set(rep) and rep["pairs"] == len(held.sets)
    # the same seed gives the same sets: every arm and step is scored alike
    again = HeldOut([str(ds)], LoaderConf(num_kept=64, min_kept=16), conf, seed=3)
    assert all(np.array_equal(a.masked, b.masked) for a, b in zip(held.sets, again.sets, strict=True))


@pytest.mark.slow
def test_pretrain_eval_shards_writes_the_report_and_its_curve(tmp_path):
    tr, ev = tmp_path / "tr", tmp_path / "ev"
    dcorr("build", "--source", "synthetic:small@1", "--out", str(tr), "--max-pairs", "4", "--quiet", "--workers", "1")
    dcorr("build", "--source", "synthetic:small@2", "--out", str(ev), "--max-pairs", "4", "--quiet", "--workers", "1")
    run = tmp_path / "run"
    p = dcorr("pretrain", "--shards", str(tr), "--eval-shards", str(ev), "--out", str(run), "--preset", "tiny",
              "--steps", "4", "--eval-every", "2", "--pretrain-on", "gt", "--quiet")
    rep = json.loads((run / "pretrain_eval.json").read_text())
    assert {"model", "mean", "copy_nearest", "affine", "homography", "local_affine", "seed", "pairs",
            "masked_per_pair"} <= set(rep)
    assert [c["step"] for c in rep["curve"]] == [2, 4] and rep["curve"][-1]["model"] == rep["model"]
    assert rep["model_over_copy_nearest"] == pytest.approx(rep["model"] / rep["copy_nearest"])
    assert "held-out reconstruction" in p.stdout and "copy_nearest" in p.stdout
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "pretrain_eval" in r] == [2, 4]
