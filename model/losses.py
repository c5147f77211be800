"""Fine-tuning losses (CLNet classification with adaptive temperature; essential loss on virtual
correspondences) and the CorrMAE pre-training loss."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import sampson, sym_epipolar


def classification_loss(logits: list[torch.Tensor], indices: list[torch.Tensor], gt_dist: torch.Tensor,
                        th: float = 1e-4) -> torch.Tensor:
    """Σ over logit sets of BCE-with-logits(μ ⊙ logit, label), per set averaged over the batch.

    gt_dist: (B, N) GT symmetric epipolar distance of each putative match; label = gt_dist < th.
    μ = exp(−|d − th| / th) for positives, 1 for negatives (CLNet's adaptive temperature); positives
    re-weighted by max(#neg / #pos, 1) per sample (counts floored at 1).
    """
    total = gt_dist.new_zeros(())
    for logit, idx in zip(logits, indices):
        d = torch.gather(gt_dist, 1, idx)
        pos = (d < th).to(logit.dtype)
        with torch.no_grad():
            n_pos = pos.sum(-1, keepdim=True).clamp(min=1)
            n_neg = (1 - pos).sum(-1, keepdim=True).clamp(min=1)
            pos_w = torch.maximum(n_neg / n_pos, torch.ones_like(n_pos))
            mu = torch.where(pos > 0, torch.exp(-(d - th).abs() / th), torch.ones_like(d)).to(logit.dtype)
        total = total + F.binary_cross_entropy_with_logits(mu * logit, pos, pos_weight=pos_w)
    return total


def essential_loss(e_hat: torch.Tensor, virt: torch.Tensor, clamp: float = 0.1, kind: str = "sym") -> torch.Tensor:
    """mean(min(d(virt; ê), clamp)); virt: (B, V, 4) virtual correspondences consistent with the GT
    pose. kind 'sym' (symmetric epipolar, as OANet/CLNet) or 'sampson' (the paper's Eq. 15)."""
    d = (sym_epipolar if kind == "sym" else sampson)(virt.to(e_hat.dtype), e_hat)
    return torch.clamp(d, max=clamp).mean()


def beta_schedule(step: int, start: int = 20000, beta: float = 0.5) -> float:
    """Weight of the essential loss: 0 for the first `start` steps, then beta (paper: 20k, 0.5)."""
    return 0.0 if step < start else beta


def corrmae_loss(pred_a: torch.Tensor, pred_b: torch.Tensor, gt: torch.Tensor, lam: float = 0.1,
                 use_dist: bool = True) -> dict[str, torch.Tensor]:
    """L_rec^A + L_rec^B + λ·L_dist.

    pred_a: (B, M, 2) reconstructed image-A keypoints, pred_b: (B, M, 2) image-B keypoints,
    gt: (B, M, 4) the masked correspondences. L_rec: squared L2 per keypoint, averaged. L_dist: L1
    between the complete-graph edge lengths of the reconstructed A and B keypoints, averaged.
    """
    rec_a = ((pred_a - gt[..., :2]) ** 2).sum(-1).mean()
    rec_b = ((pred_b - gt[..., 2:]) ** 2).sum(-1).mean()
    dist = (torch.cdist(pred_a, pred_a) - torch.cdist(pred_b, pred_b)).abs().mean() if use_dist else pred_a.new_zeros(())
    return {"loss": rec_a + rec_b + lam * dist, "rec_a": rec_a, "rec_b": rec_b, "dist": dist}
