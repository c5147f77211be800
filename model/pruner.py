"""The iterative pruner (CLNet / NCMNet skeleton, π stages) around any registered encoder.

Fixed N per batch: the loader samples or pads every pair to the same N (no padding mask), which
keeps BatchNorm, kNN and the top-k pruning exact. Stage s sees the surviving correspondences and,
from stage 2 on, the detached weights relu(tanh(logit)) of the previous stage as extra channels.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .blocks import ResBlock
from .encoders import encoder_spec
from .geometry import gather_points, sym_epipolar, weighted_eight_point


@dataclass(frozen=True)
class PrunerConf:
    encoder: str = "corrformer-small"  # a name in ENCODERS
    channels: int = 128
    interaction: str = "shared"  # CorrFormer: shared (Eq. 9) | cross (Table "encoder" row (d))
    knn: tuple[int, ...] = (9, 6)  # k of each stage's kNN graph; len = number of stages π
    keep: float = 0.5  # fraction kept between stages and before the weight head
    verify_th: float = 1e-4  # full-size verification: inlier if symmetric epipolar distance < th


def _head(blocks: int, channels: int, out: int, shortcut: bool) -> nn.Sequential:
    return nn.Sequential(*[ResBlock(channels, shortcut) for _ in range(blocks)], nn.Conv2d(channels, out, 1))


class Stage(nn.Module):
    def __init__(self, encoder: str, in_ch: int, channels: int, k: int, final: bool, interaction: str = "shared"):
        super().__init__()
        spec = encoder_spec(encoder)
        self.final = final
        self.proj = nn.Sequential(nn.Conv2d(in_ch, channels, 1), nn.BatchNorm2d(channels), nn.ReLU())
        self.encoder = spec.make(channels, k, interaction)
        self.cls_head = _head(spec.cls_blocks[1 if final else 0], channels, 1, spec.shortcut_conv)
        if final:
            self.ess_head = _head(spec.ess_blocks, channels, 2, spec.shortcut_conv)

    def forward(self, inp: torch.Tensor):
        """inp: (B, in_ch, n, 1) → features (B, C, n, 1), logit sets [(B, n)] (aux first, cls last)."""
        feats, aux = self.encoder(self.proj(inp))
        return feats, aux + [self.cls_head(feats)[:, 0, :, 0]]


def weights_from_logits(w2: torch.Tensor) -> torch.Tensor:
    """(B, 2, n) [mask logit, weight logit] → normalised weights exp(w)·sigmoid(m) / Σ, computed with
    the max subtracted (same result, no overflow)."""
    m, w = w2[:, 0], w2[:, 1]
    w = torch.exp(w - w.amax(-1, keepdim=True)) * torch.sigmoid(m)
    return w / (w.sum(-1, keepdim=True) + 1e-12)


class Pruner(nn.Module):
    """π-stage correspondence pruner with weighted eight-point and full-size verification.

    default_conf: PrunerConf() — CorrFormer-Small, C = 128, k = 9 then 6, keep 50 %, threshold 1e-4.
    """

    def __init__(self, conf: PrunerConf = PrunerConf()):
        super().__init__()
        self.conf = conf
        spec = encoder_spec(conf.encoder)
        n_sets = spec.n_aux + 1
        self.stages = nn.ModuleList(
            Stage(conf.encoder, 4 if s == 0 else 4 + n_sets, conf.channels, k, final=s == len(conf.knn) - 1,
                  interaction=conf.interaction)
            for s, k in enumerate(conf.knn))

    def forward(self, corr: torch.Tensor) -> dict:
        """corr: (B, N, 4) normalised correspondences.

        Returns dict with
          logits:  list of (B, n_i) logit sets, every stage's, in order (for the classification loss)
          indices: list of (B, n_i) long, the original index of each logit's correspondence
          e_hat:   (B, 3, 3) essential matrix of the final stage (unit norm)
          weights: (B, n_final) eight-point weights; weight_idx: (B, n_final) their original indices
          dist:    (B, N) symmetric epipolar distance of *all* N under e_hat (full-size verification)
          inlier:  (B, N) bool, dist < verify_th
        """
        B, N, _ = corr.shape
        idx = torch.arange(N, device=corr.device).expand(B, N)
        x, extra = corr, None
        logits, indices = [], []
        for stage in self.stages:
            inp = x if extra is None else torch.cat([x, extra], -1)
            feats, sets = stage(inp.transpose(1, 2).unsqueeze(-1))
            logits += sets
            indices += [idx] * len(sets)
            n_keep = max(8, int(x.shape[1] * self.conf.keep))
            top = sets[-1].topk(n_keep, dim=-1).indices
            if stage.final:
                f = torch.gather(feats, 2, top.view(B, 1, -1, 1).expand(-1, feats.shape[1], -1, -1))
                w2 = stage.ess_head(f)[:, :, :, 0]
                top_idx = torch.gather(idx, 1, top)
                logits.append(w2[:, 0])
                indices.append(top_idx)
                weights = weights_from_logits(w2)
                e_hat = weighted_eight_point(gather_points(x, top), weights)
            else:
                extra = torch.stack([torch.relu(torch.tanh(torch.gather(s, 1, top))) for s in sets], -1).detach()
                x = gather_points(x, top)
                idx = torch.gather(idx, 1, top)
        dist = sym_epipolar(corr.to(e_hat.dtype), e_hat)
        return {"logits": logits, "indices": indices, "e_hat": e_hat, "weights": weights, "weight_idx": top_idx,
                "dist": dist, "inlier": dist < self.conf.verify_th}


    @torch.no_grad()
    def predict(self, x) -> tuple:
        """One pair in network coordinates, (N, 4) numpy → (symmetric epipolar distance (N,) under Ê,
        Ê (3, 3)), numpy float64. The entry point the build's pruner filter uses."""
        import numpy as np

        device = next(self.parameters()).device
        out = self(torch.as_tensor(np.asarray(x, np.float32))[None].to(device))
        return out["dist"][0].double().cpu().numpy(), out["e_hat"][0].double().cpu().numpy()


def load_encoder_weights(pruner: Pruner, state: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
    """Load pre-trained `proj.*` / `encoder.*` weights (a CorrMAE state dict) into every pruner stage
    where names and shapes match. Returns (loaded pruner keys, skipped source keys)."""
    own = pruner.state_dict()
    loaded, skipped = [], []
    src = {k: v for k, v in state.items() if k.startswith(("proj.", "encoder."))}
    for key, val in src.items():
        hit = False
        for s in range(len(pruner.stages)):
            tgt = f"stages.{s}.{key}"
            if tgt in own and own[tgt].shape == val.shape:
                own[tgt] = val.clone()
                loaded.append(tgt)
                hit = True
        if not hit:
            skipped.append(key)
    pruner.load_state_dict(own)
    return loaded, skipped
