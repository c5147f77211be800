"""The model: exact geometry, hand-computed metrics and losses, parameter budgets, and real training
steps that must learn (CorrMAE reconstruction; a tiny pruner overfitting a batch)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dcorr.model.conf import CorrMAEConf, PrunerConf
from dcorr.model.corrmae import CorrMAE
from dcorr.model.pruner import Pruner
from dcorr.model.blocks import knn
from dcorr.model.encoders import SpectralGCN
from dcorr.model.geometry import sym_epipolar, weighted_eight_point
from dcorr.model.losses import classification_loss, essential_loss
from dcorr.model import pose
from dcorr.model.metrics import oanet_map, pose_auc, pose_error, precision_recall_f1
from dcorr.model.pruner import load_encoder_weights
from helpers import synthetic_correspondences


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def ref_sym_epipolar(x, E):
    """float64 reference, written out per correspondence."""
    out = []
    for x1, y1, x2, y2 in x:
        p1, p2 = np.array([x1, y1, 1.0]), np.array([x2, y2, 1.0])
        Ep1, Etp2 = E @ p1, E.T @ p2
        out.append((p2 @ E @ p1) ** 2 * (1 / (Ep1[0] ** 2 + Ep1[1] ** 2) + 1 / (Etp2[0] ** 2 + Etp2[1] ** 2)))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weighted_eight_point_recovers_E_exactly(seed):
    rng = np.random.default_rng(seed)
    corr, inl, R, t = synthetic_correspondences(rng, 300, 0.5)
    E_gt = skew(t) @ R
    E_gt /= np.linalg.norm(E_gt)
    x = torch.from_numpy(corr)[None]
    w = torch.from_numpy(inl.astype(np.float64))[None]  # outliers get zero weight
    E = weighted_eight_point(x, w)[0].numpy()
    assert min(np.abs(E - E_gt).max(), np.abs(E + E_gt).max()) < 1e-8
    # and the pose decomposed from it is exact
    assert pose_error(R, t, pose.from_essential(E, corr[inl, :2], corr[inl, 2:])) < 1e-4


def test_sym_epipolar_matches_float64_reference():
    rng = np.random.default_rng(3)
    corr, _, R, t = synthetic_correspondences(rng, 50, 0.3)
    E = skew(t) @ R
    ref = ref_sym_epipolar(corr, E)
    got = sym_epipolar(torch.from_numpy(corr)[None], torch.from_numpy(E)[None])[0].numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-15)
    from dcorr.datagen.labels import sym_epipolar as np_sym

    np.testing.assert_allclose(np_sym(corr[:, :2], corr[:, 2:], E), ref, rtol=1e-9, atol=1e-15)


def test_auc_and_oanet_map_on_a_hand_made_list():
    errs = [1.0, 3.0, float("inf"), 7.0]
    # recall curve (0,0) (1,.25) (3,.5) (7,.75), flat after; trapezoids by hand:
    # @5: (.125 + .75 + 1.0) / 5; @10: (.125 + .75 + 2.5 + 2.25) / 10; @20: (.125 + .75 + 2.5 + 9.75) / 20
    np.testing.assert_allclose(pose_auc(errs), [0.375, 0.5625, 0.65625])
    # OANet: per-5° accuracy cumulated [.5, .75, .75, .75], averaged up to t
    np.testing.assert_allclose(oanet_map(errs), [0.5, 0.625, 0.6875])
    assert all(m >= a for m, a in zip(oanet_map(errs), pose_auc(errs), strict=False))


def test_pose_error_definition():
    rng = np.random.default_rng(0)
    R = np.eye(3)
    import cv2

    R10 = cv2.Rodrigues(np.array([0, 0, np.radians(10)]))[0]
    t = rng.normal(size=3)
    assert pose_error(R, t, pose.PoseEstimate(R10, t)) == pytest.approx(10.0, abs=1e-9)
    assert pose_error(R, t, pose.PoseEstimate(R, -t)) == pytest.approx(0.0, abs=1e-6)  # the sign of t is not observable
    assert pose_error(R, t, pose.failed("no model")) == float("inf")


def test_precision_recall_f1():
    pred = np.array([1, 1, 0, 0, 1], bool)
    gt = np.array([1, 0, 1, 0, 1], bool)
    p, r, f = precision_recall_f1(pred, gt)
    assert (p, r) == (pytest.approx(2 / 3), pytest.approx(2 / 3)) and f == pytest.approx(2 / 3)
    assert precision_recall_f1(np.zeros(5, bool), gt) == (0.0, 0.0, 0.0)


def test_classification_loss_equals_direct_formula():
    th = 1e-4
    d = torch.tensor([[0.5e-4, 2e-4, 0.9e-4, 5e-3], [1e-5, 1e-5, 3e-4, 1e-3]])
    logit = torch.tensor([[0.3, -1.2, 2.0, 0.1], [1.0, -0.5, 0.2, -2.0]])
    idx = torch.arange(4).expand(2, 4)
    got = classification_loss([logit], [idx], d, th)
    # by hand: label, μ, pos weight = max(#neg/#pos, 1) per row
    y = (d < th).float()
    mu = torch.where(y > 0, torch.exp(-(d - th).abs() / th), torch.ones_like(d))
    pw = torch.tensor([[max(2 / 2, 1.0)], [max(2 / 2, 1.0)]])
    z = mu * logit
    per = -(pw * y * torch.log(torch.sigmoid(z)) + (1 - y) * torch.log(1 - torch.sigmoid(z)))
    assert got.item() == pytest.approx(per.mean().item(), rel=1e-6)
    # an unbalanced row: 1 positive, 3 negatives → weight 3
    d2 = torch.tensor([[1e-5, 1.0, 1.0, 1.0]])
    got2 = classification_loss([logit[:1]], [idx[:1]], d2, th)
    ref2 = F.binary_cross_entropy_with_logits(torch.tensor([[torch.exp(torch.tensor(-0.9)) * 0.3, -1.2, 2.0, 0.1]]),
                                              (d2 < th).float(), pos_weight=torch.tensor([[3.0]]))
    assert got2.item() == pytest.approx(ref2.item(), rel=1e-6)


def ref_eq15(x, E_hat, E_gt, clamp=0.1):
    """Eq. 15 in float64, one virtual correspondence at a time: (p′ᵀ Ê p)² over the GT's
    ‖Ep‖²₍₁,₂₎ + ‖Eᵀp′‖²₍₁,₂₎, clamped, averaged."""
    E_hat = E_hat / np.linalg.norm(E_hat)
    E_gt = E_gt / np.linalg.norm(E_gt)
    vals = []
    for x1, y1, x2, y2 in x:
        p, q = np.array([x1, y1, 1.0]), np.array([x2, y2, 1.0])
        Ep, Etq = E_gt @ p, E_gt.T @ q
        vals.append(min((q @ E_hat @ p) ** 2 / (Ep[0] ** 2 + Ep[1] ** 2 + Etq[0] ** 2 + Etq[1] ** 2), clamp))
    return float(np.mean(vals))


def ref_reference_form(corr, E_hat, clamp=0.1) -> float:
    """OANet / CLNet code: mean of min(symmetric epipolar distance under Ê, 0.1), float64."""
    return float(np.mean(np.minimum(ref_sym_epipolar(corr, E_hat), clamp)))


def test_essential_loss_both_forms_against_float64_references():
    rng = np.random.default_rng(5)
    corr, inl, R, t = synthetic_correspondences(rng, 400, 1.0)
    E = skew(t) @ R
    E /= np.linalg.norm(E)
    x = torch.from_numpy(corr)[None]
    for form in ("reference", "printed"):  # zero at the GT
        assert essential_loss(torch.from_numpy(E)[None], x, torch.from_numpy(E)[None], form).item() < 1e-12
    for k in range(3):  # estimates near and far from the GT: unclamped and clamped values
        E_hat = E + rng.normal(0, [0.01, 0.1, 1.0][k], (3, 3))
        E_hat /= np.linalg.norm(E_hat)
        args = (torch.from_numpy(E_hat)[None].float(), x.float(), torch.from_numpy(E)[None].float())
        assert essential_loss(*args).item() == pytest.approx(ref_reference_form(corr, E_hat), rel=1e-4, abs=1e-9)
        assert essential_loss(*args, "printed").item() == pytest.approx(ref_eq15(corr, E_hat, E), rel=1e-4, abs=1e-9)
    E_hat = E + rng.normal(0, 0.05, (3, 3))  # the two forms are different numbers
    E_hat /= np.linalg.norm(E_hat)
    assert abs(ref_reference_form(corr, E_hat) - ref_eq15(corr, E_hat, E)) > 1e-3 * ref_reference_form(corr, E_hat)


def test_beta_switches_on_at_four_percent_of_the_run():
    from dcorr.model.losses import beta_schedule, ess_start

    assert ess_start(500_000) == 20_000  # the paper: 20 k of 500 k iterations
    start = ess_start(1000)
    assert start == 40 and beta_schedule(39, start) == 0.0 and beta_schedule(40, start) == 0.5
    assert ess_start(25) == 1  # even a tiny run trains the weight head


def test_knn_chunked_equals_brute_force():
    x = torch.randn(2, 16, 700)
    got = knn(x, 9, chunk=128)
    d = ((x.transpose(1, 2)[:, :, None] - x.transpose(1, 2)[:, None]) ** 2).sum(-1)
    ref = d.topk(9, largest=False).indices
    assert (got[..., 0] == torch.arange(700)).all()  # each point is its own first neighbour
    assert torch.equal(torch.sort(got, -1).values, torch.sort(ref, -1).values)


def test_low_rank_gcn_equals_dense_graph():
    torch.manual_seed(0)
    gcn = SpectralGCN(8).eval()
    x, logit = torch.randn(2, 8, 50, 1), torch.randn(2, 50)
    w = torch.relu(torch.tanh(logit))
    A = w[:, :, None] * w[:, None, :] + torch.eye(50)
    Dm = torch.diag_embed(A.sum(-1).rsqrt())
    L = Dm @ A @ Dm
    dense = gcn.conv((L @ x.squeeze(-1).transpose(1, 2)).transpose(1, 2).unsqueeze(-1))
    torch.testing.assert_close(gcn(x, logit), dense, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name,interaction,count", [
    ("corrformer-small", "shared", 1_296_056),  # Eq. 9 as written, k = 9 in both stages (paper: 2.51 M; encoders.py)
    ("corrformer-base", "shared", 2_089_144),  # (paper: 4.10 M)
    ("corrformer-small", "cross", 2_491_576),  # row (d) + local residual blocks: the earlier model
    ("corrformer-base", "cross", 4_077_752),
    ("clnet", "shared", 1_267_334),  # CLNet's published count exactly (its own k = 9, 6)
])
def test_parameter_counts(name, interaction, count):
    assert sum(p.numel() for p in Pruner(PrunerConf(encoder=name, interaction=interaction)).parameters()) == count


class _Eq9Reference(torch.nn.Module):
    """Eq. 9 written out from the blocks: F = LTR(Proj C) + LTR(DGCNN(Proj C)), one LTR for both."""

    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, x):
        from dcorr.model.blocks import from_tokens, to_tokens

        g = to_tokens(x)
        h = to_tokens(self.enc.aconv(self.enc.gattn(x)))
        for blk in self.enc.self_blocks:
            g = blk(g)
        for blk in self.enc.self_blocks:
            h = blk(h)
        return from_tokens(g + h)


def test_corrformer_eq9_forward_equals_a_hand_written_reference():
    from dcorr.model.encoders import CorrFormer

    torch.manual_seed(0)
    enc = CorrFormer(16, 9, layers=2).eval()
    assert not hasattr(enc, "cross_blocks") and not hasattr(enc, "local")  # no cross block, no extra local blocks
    x = torch.randn(2, 16, 64, 1)
    with torch.no_grad():
        torch.testing.assert_close(enc(x)[0], _Eq9Reference(enc)(x), rtol=1e-5, atol=1e-5)


class _EarlierCorrFormer(torch.nn.Module):
    """dcorr's encoder before Eq. 9 (self + cross block per layer, 6 local residual blocks), verbatim."""

    def __init__(self, channels=16, k=9, layers=2, heads=4):
        super().__init__()
        from dcorr.model.blocks import AnnularConv, FlowBlock, GraphAttention, ResBlock

        self.k = k
        self.gattn = GraphAttention(channels, k)
        self.aconv = AnnularConv(channels, channels, k)
        self.local = torch.nn.Sequential(*[ResBlock(channels) for _ in range(6)])
        self.self_blocks = torch.nn.ModuleList(FlowBlock(channels, heads) for _ in range(layers))
        self.cross_blocks = torch.nn.ModuleList(FlowBlock(channels, heads) for _ in range(layers))

    def forward(self, x):
        from dcorr.model.blocks import from_tokens, to_tokens

        loc = self.local(self.aconv(self.gattn(x)))
        g, h = to_tokens(x), to_tokens(loc)
        for sa, ca in zip(self.self_blocks, self.cross_blocks, strict=False):
            g, h = sa(g), sa(h)
            g, h = ca(g, h), ca(h, g)
        return from_tokens(g + h)


def test_interaction_cross_reproduces_the_earlier_model():
    from dcorr.model.encoders import CorrFormer

    torch.manual_seed(3)
    new = CorrFormer(16, 9, layers=2, interaction="cross").eval()
    torch.manual_seed(3)
    old = _EarlierCorrFormer(16, 9, 2).eval()
    assert new.state_dict().keys() == old.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(new.state_dict().values(), old.state_dict().values(), strict=False))
    x = torch.randn(2, 16, 64, 1)
    with torch.no_grad():
        torch.testing.assert_close(new(x)[0], old(x))


def test_flow_block_parameter_count():
    from dcorr.model.blocks import FlowBlock

    assert sum(p.numel() for p in FlowBlock(128).parameters()) == 198_272


def test_k_is_9_in_both_stages_and_the_stage_2_stem_loads_its_coordinate_channels():
    torch.manual_seed(0)
    mae = CorrMAE(CorrMAEConf(channels=32))
    with torch.no_grad():
        for p in mae.parameters():
            p.add_(torch.randn_like(p))  # distinct from any fresh init
    pruner = Pruner(PrunerConf(channels=32))
    assert [s.encoder.k for s in pruner.stages] == [9, 9]
    fresh = {k: v.clone() for k, v in pruner.state_dict().items()}
    report = load_encoder_weights(pruner, mae.state_dict())
    st, src = pruner.state_dict(), mae.encoder_state()
    for s in (0, 1):  # every projection / encoder tensor of both stages, from the one pre-trained encoder
        for k, v in src.items():
            got = st[f"stages.{s}.{k}"]
            if s == 1 and k == "proj.0.weight":  # 5 input channels: the 4 coordinates pre-trained, the weight fresh
                assert torch.equal(got[:, :4], v) and torch.equal(got[:, 4:], fresh[f"stages.1.{k}"][:, 4:])
            else:
                assert torch.equal(got, v), (s, k)
    assert report[0]["missing"] == [] and report[1]["missing"] == []
    assert report[1]["partial"] == ["stages.1.proj.0.weight"]
    assert len(report[0]["loaded"]) == len(src) == len(report[1]["loaded"]) + 1


def test_clnet_encoder_loads_by_name():
    torch.manual_seed(0)
    mae = CorrMAE(CorrMAEConf(encoder="clnet", channels=32))
    pruner = Pruner(PrunerConf(encoder="clnet", channels=32))
    report = load_encoder_weights(pruner, mae.state_dict())
    assert report[0]["missing"] == [] and all(torch.equal(pruner.state_dict()[f"stages.0.{k}"], v)
                                              for k, v in mae.encoder_state().items())
    assert report[1]["missing"]  # CLNet's stage 2 has k = 6: its annular convolution does not fit


def test_bf16_autocast_gradients_are_finite_on_cpu():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    corr, inl, R, t = synthetic_correspondences(rng, 256, 0.3)
    x = torch.from_numpy(corr).float()[None].repeat(2, 1, 1)
    d = torch.from_numpy(ref_sym_epipolar(corr, skew(t) @ R)).float()[None].repeat(2, 1)
    model = Pruner(PrunerConf(channels=32))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x)
        E = torch.from_numpy(skew(t) @ R).float()[None].repeat(2, 1, 1)
        loss = classification_loss(out["logits"], out["indices"], d) + essential_loss(out["e_hat"], x, E)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def inlier_sets(rng, batch: int, m: int) -> torch.Tensor:
    return torch.from_numpy(np.stack([synthetic_correspondences(rng, m, 1.0)[0] for _ in range(batch)])).float()


@pytest.mark.slow
def test_corrmae_training_reduces_reconstruction_loss():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    mae = CorrMAE(CorrMAEConf(channels=32))
    opt = torch.optim.AdamW(mae.parameters(), lr=2e-3, weight_decay=0.05)
    data = [inlier_sets(rng, 8, 128) for _ in range(16)]
    first, last = [], []
    for step in range(240):
        out = mae(data[step % len(data)])
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        rec = (out["rec_a"] + out["rec_b"]).item()
        (first if step < 16 else last).append(rec)
    before, after = np.mean(first), np.mean(last[-16:])
    print(f"CorrMAE reconstruction loss {before:.4f} → {after:.4f}")
    assert after < before / 5


@pytest.mark.slow
def test_tiny_pruner_overfits_a_fixed_batch():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    pairs = [synthetic_correspondences(rng, 256, 0.4, noise=1e-4) for _ in range(4)]
    x = torch.from_numpy(np.stack([p[0] for p in pairs])).float()
    d = torch.from_numpy(np.stack([ref_sym_epipolar(p[0], skew(p[3]) @ p[2]) for p in pairs])).float()
    label = d < 1e-4
    from dcorr.model.transforms import virtual_correspondences

    E_np = [skew(p[3]) @ p[2] for p in pairs]
    E_gt = torch.from_numpy(np.stack(E_np)).float()
    virt = torch.from_numpy(np.stack([virtual_correspondences(E / np.linalg.norm(E)) for E in E_np]))  # on the GT
    model = Pruner(PrunerConf(channels=32))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(200):
        out = model(x)
        loss = classification_loss(out["logits"], out["indices"], d)
        if step >= 60:
            loss = loss + 0.5 * essential_loss(out["e_hat"], virt, E_gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(x)
    acc = ((out["logits"][0] > 0) == label).float().mean().item()
    errs = []
    for b, (corr, inl, R, t) in enumerate(pairs):
        E = out["e_hat"][b].double().numpy()
        errs.append(pose_error(R, t, pose.from_essential(E, corr[inl, :2], corr[inl, 2:])))
    print(f"tiny pruner: stage-1 accuracy {acc:.3f}, pose errors {np.round(errs, 2)}")
    assert acc > 0.95
    assert max(errs) < 5.0


def _plain_graph_attention(ga, x):
    """GraphAttention as first written: every edge embedded by the 1×1 conv, amax pooling, g + g·σ."""
    from dcorr.model.blocks import graph_feature

    def pool(t, dim):
        return t.mean(dim, keepdim=True) + t.amax(dim, keepdim=True)

    g = ga.norm(ga.embed(graph_feature(x, ga.k)))
    g = g + g * torch.sigmoid(ga.slot_gate(pool(g, 1).transpose(1, 3)).transpose(1, 3))
    g = g + g * torch.sigmoid(ga.nb_gate(pool(g, 2)))
    return g + g * torch.sigmoid(ga.ch_gate(pool(g, 3)))


def _plain_flow_attention(fa, x, kv):
    """Flowformer's attention as written in its paper, term by term (no shared temporaries)."""
    B, L, C = x.shape
    S, h, e = kv.shape[1], fa.h, fa.eps

    def split(t, n):
        return t.view(B, n, h, C // h).transpose(1, 2)

    q, k, v = torch.sigmoid(split(fa.q(x), L)), torch.sigmoid(split(fa.k(kv), S)), split(fa.v(kv), S)
    incoming = 1.0 / ((q + e) * (k.sum(2) + e)[:, :, None]).sum(-1)
    outgoing = 1.0 / ((k + e) * (q.sum(2) + e)[:, :, None]).sum(-1)
    sink = ((q + e) * ((k * outgoing[..., None]).sum(2) + e)[:, :, None]).sum(-1)
    source = ((k + e) * ((q * incoming[..., None]).sum(2) + e)[:, :, None]).sum(-1).clamp(-1.0, 1.0)
    out = (q * incoming[..., None]) @ (k.transpose(2, 3) @ (v * (torch.softmax(source, -1) * S)[..., None]))
    out = out * torch.sigmoid(sink * (L / S))[..., None]
    return fa.o(out.transpose(1, 2).reshape(B, L, C))


def _value_and_grads(fn, module, *inputs):
    inputs = [t.clone().requires_grad_(True) for t in inputs]
    out = fn(*inputs)
    out.pow(2).sum().backward()
    grads = [t.grad for t in inputs] + [p.grad.clone() for p in module.parameters()]
    module.zero_grad()
    return out.detach(), grads


def test_speed_tuned_blocks_equal_their_plain_formulation_values_and_gradients():
    """The CPU speed work (per-point embedding, max-with-indices pooling, g·(1 + σ), shared q + ε,
    detached kNN) must not change the maths: float32 outputs within 1e-5 of the plain forms on fixed
    inputs (train mode: batch statistics), and every gradient equal in float64 (float32 gradients
    through instance + batch norm at this size differ from float64 by ~1e-3 in either form)."""
    from dcorr.model.blocks import FlowAttention, GraphAttention

    torch.manual_seed(0)
    ga = GraphAttention(16, 9).train()
    x = torch.randn(3, 16, 96, 1)
    with torch.no_grad():
        torch.testing.assert_close(ga(x), _plain_graph_attention(ga, x), rtol=1e-5, atol=1e-5)
    ga.double()
    fast, slow = _value_and_grads(ga, ga, x.double()), _value_and_grads(lambda t: _plain_graph_attention(ga, t), ga,
                                                                        x.double())
    for a, b in zip(fast[1], slow[1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    fa = FlowAttention(32, 4)
    q, kv = torch.randn(2, 50, 32), torch.randn(2, 70, 32)
    with torch.no_grad():
        torch.testing.assert_close(fa(q, kv), _plain_flow_attention(fa, q, kv), rtol=1e-5, atol=1e-5)
    fa.double()
    q, kv = q.double(), kv.double()
    fast = _value_and_grads(fa, fa, q, kv)
    slow = _value_and_grads(lambda a, b: _plain_flow_attention(fa, a, b), fa, q, kv)
    for a, b in zip(fast[1], slow[1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
