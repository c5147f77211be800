"""CorrMAE: masked inlier reconstruction for pre-training a correspondence encoder.

Visible correspondences → projection → encoder → visible tokens. Two branches with shared weights
reconstruct the masked set: branch A's mask tokens are MLP([random A keypoints, true B keypoints]),
branch B's MLP([true A keypoints, random B keypoints]); a flow-attention decoder runs over
[mask tokens ‖ visible tokens] and a head maps each mask token to a 4-vector, of which branch A
reads the A slot and branch B the B slot (one shared head serves both branches this way).
"""
from __future__ import annotations

import torch
from torch import nn

from .blocks import FlowBlock, SoftmaxBlock, to_tokens
from .conf import CorrMAEConf
from .encoders import encoder_spec
from .geometry import gather_points
from .losses import corrmae_loss


class LocalPrompt(nn.Module):
    """`--decoder-knn K` (not the paper's): each mask token gathers the K visible tokens nearest it in
    the image whose keypoint its prompt gives (branch A: image B), embeds each with their offset,
    and adds an attention-weighted sum of them — the locality a linear-attention decoder cannot
    express. It reads only the visible tokens the encoder produced and keypoint offsets in the known
    image, never the visible correspondences' other keypoints, so the encoder still has to carry them.
    tokens (B, Q, C), visible (B, V, C), known_q (B, Q, 2), known_v (B, V, 2) → (B, Q, C)."""

    def __init__(self, c: int, k: int):
        super().__init__()
        self.k = k
        self.pos = nn.Linear(2, c)
        self.edge = nn.Sequential(nn.Linear(2 * c, c), nn.GELU(), nn.Linear(c, c))
        self.score = nn.Linear(c, 1)
        self.out = nn.Linear(c, c)

    def forward(self, tokens, visible, known_q, known_v):
        B, Q, C = tokens.shape
        k = min(self.k, visible.shape[1])
        idx = torch.cdist(known_q.detach(), known_v.detach()).topk(k, dim=-1, largest=False).indices  # (B, Q, k)
        flat = idx.reshape(B, Q * k)
        nb = gather_points(visible, flat).view(B, Q, k, C)
        rel = known_q[:, :, None] - gather_points(known_v, flat).view(B, Q, k, 2)
        e = self.edge(torch.cat([nb, self.pos(rel * 10.0)], -1))  # offsets ~0.05 in normalised units: × 10
        w = torch.softmax(self.score(e), dim=2)
        return tokens + self.out((w * e).sum(2))


class CorrMAE(nn.Module):
    """default_conf: CorrMAEConf(). Parameter names `proj.*` and `encoder.*` match a pruner stage,
    so `model.pruner.load_encoder_weights` transfers them by name."""

    def __init__(self, conf: CorrMAEConf | None = None):
        super().__init__()
        conf = conf or CorrMAEConf()
        self.conf = conf
        c = conf.channels
        self.proj = nn.Sequential(nn.Conv2d(4, c, 1), nn.BatchNorm2d(c), nn.ReLU())
        self.encoder = encoder_spec(conf.encoder).make(c, conf.knn, conf.interaction)
        self.prompt = nn.Sequential(nn.Linear(4, c), nn.GELU(), nn.Linear(c, c))
        block = SoftmaxBlock if conf.decoder_attention == "softmax" else FlowBlock
        self.decoder = nn.ModuleList(block(c) for _ in range(conf.decoder_depth))
        self.local = LocalPrompt(c, conf.decoder_knn) if conf.decoder_knn else None
        self.head = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, c), nn.GELU(), nn.Linear(c, 4))

    def mask(self, corr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """corr: (B, M, 4) → (masked idx (B, rM), visible idx (B, M − rM)), from the global torch RNG."""
        B, M, _ = corr.shape
        n_mask = int(round(M * self.conf.mask_ratio))
        if self.conf.block_mask:
            centre = corr[torch.arange(B), torch.randint(M, (B,), device=corr.device), :2]
            order = (corr[..., :2] - centre[:, None]).norm(dim=-1).argsort(-1)
        else:
            order = torch.rand(B, M, device=corr.device).argsort(-1)
        return order[:, :n_mask], order[:, n_mask:]

    def _random_like(self, pts: torch.Tensor, ref: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        """Uniform random keypoints inside each sample's bounding box of `ref` (B, V, 2), the visible
        correspondences (the masked ones' extent is what the model must not be told); zeros when
        prompt noise is off. u: given uniform [0, 1) draws of pts' shape (held-out scoring)."""
        if not self.conf.prompt_noise:
            return torch.zeros_like(pts)
        lo, hi = ref.amin(1, keepdim=True), ref.amax(1, keepdim=True)
        return lo + (hi - lo) * (torch.rand_like(pts) if u is None else u)

    def _decode(self, tokens: torch.Tensor, visible: torch.Tensor, known_q: torch.Tensor,
                known_v: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[1]
        if self.local is not None:
            tokens = self.local(tokens, visible, known_q, known_v)
        t = torch.cat([tokens, visible], 1)
        for blk in self.decoder:
            t = blk(t)
        return self.head(t[:, :n])

    def forward(self, corr: torch.Tensor, masks: tuple[torch.Tensor, torch.Tensor] | None = None,
                noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """corr: (B, M, 4) normalised (near-)inlier correspondences. masks: given (masked idx (B, rM),
        visible idx (B, M − rM)) and noise: given uniform draws (B, rM, 4) for the prompts' random
        keypoints (A slots, B slots), so held-out scoring is fixed; drawn from the torch RNG otherwise.

        Returns the loss terms (loss, rec_a, rec_b, dist) and pred_a / pred_b (B, rM, 2), gt (B, rM, 4).
        """
        m_idx, v_idx = masks if masks is not None else self.mask(corr)
        ua, ub = (None, None) if noise is None else (noise[..., :2], noise[..., 2:])
        vis, gt = gather_points(corr, v_idx), gather_points(corr, m_idx)
        tok, _ = self.encoder(self.proj(vis.transpose(1, 2).unsqueeze(-1)))
        tok = to_tokens(tok)
        xa, xb = gt[..., :2], gt[..., 2:]
        if self.conf.shuffle_prompts:
            perm = torch.rand(gt.shape[:2], device=gt.device).argsort(-1)
            xa_p, xb_p = gather_points(xa, perm), gather_points(xb, perm)
        else:
            xa_p, xb_p = xa, xb
        ra, rb = self._random_like(xa, vis[..., :2], ua), self._random_like(xb, vis[..., 2:], ub)  # the visible box
        pred_a = self._decode(self.prompt(torch.cat([ra, xb_p], -1)), tok, xb_p, vis[..., 2:])[..., :2]
        pred_b = self._decode(self.prompt(torch.cat([xa_p, rb], -1)), tok, xa_p, vis[..., :2])[..., 2:]
        out = corrmae_loss(pred_a, pred_b, gt, self.conf.lam_dist, self.conf.use_dist)
        return {**out, "pred_a": pred_a, "pred_b": pred_b, "gt": gt}

    def encoder_state(self) -> dict[str, torch.Tensor]:
        """The transferable part: projection + encoder."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(("proj.", "encoder."))}
