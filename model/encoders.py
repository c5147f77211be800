"""Correspondence encoders, by name. Each maps projected features (B, C, N, 1) to features of the
same shape plus a (possibly empty) list of auxiliary logit sets (B, N) that the pruner supervises
and feeds to the next stage.

Parameter budget of the full π = 2 pruner (C = 128; stage 1 k = 9, 4 input channels; stage 2 k = 6,
4 + stage-1 logit sets as input) — printed by `bench/model_bench.py` and checked in tests:

corrformer-small (paper: 2.51 M) = 2,475,165 (−1.4 %); corrformer-base (paper: 4.10 M) = 4,061,341 (−0.9 %)
  per stage (stage 1 / stage 2): projection 896 / 1,024 · graph attention 50,586 / 50,559 · annular
             conv 99,072 / 82,688 · 6 residual blocks on the local stream 201,216 · L layers × 396,544
             · heads (below)
  a *layer* is two flow-attention blocks (198,272 each): self-attention, then cross-attention
  between the streams; both blocks are shared by the global and the local stream. This is what
  makes Base − Small = 2 stages × 2 layers × 2 × 198,272 = 1.59 M, the paper's difference.
  heads: stage 1 classifies with 3 residual blocks + 1×1 conv (100,737); stage 2 classifies with a
  1×1 conv (129) and its weight head (3 residual blocks + conv → 2 channels) runs on the pruned half
  (100,866).
clnet (CLNet: 1,267,334) = 1,267,334: per stage 4 + 4 residual blocks around a DGCNN block, a
  linear logit, a spectral GCN steered by it, one more residual block; stage 2 adds a residual block
  and a 2-channel weight head.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from .blocks import AnnularConv, FlowBlock, GraphAttention, ResBlock, from_tokens, graph_feature, to_tokens


class CorrFormer(nn.Module):
    """Dual-stream encoder: a local stream (kNN graph → graph attention → annular conv → residual
    blocks) and a global stream (the projected features), passed together through L layers of
    weight-shared flow-attention blocks, then summed."""

    def __init__(self, channels: int = 128, k: int = 9, layers: int = 2, heads: int = 4, local_blocks: int = 6):
        super().__init__()
        self.k = k
        self.gattn = GraphAttention(channels, k)
        self.aconv = AnnularConv(channels, channels, k)
        self.local = nn.Sequential(*[ResBlock(channels) for _ in range(local_blocks)])
        self.self_blocks = nn.ModuleList(FlowBlock(channels, heads) for _ in range(layers))
        self.cross_blocks = nn.ModuleList(FlowBlock(channels, heads) for _ in range(layers))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x: (B, C, N, 1) → ((B, C, N, 1), [])."""
        loc = self.local(self.aconv(self.gattn(x)))
        g, h = to_tokens(x), to_tokens(loc)
        for sa, ca in zip(self.self_blocks, self.cross_blocks):
            g, h = sa(g), sa(h)
            g, h = ca(g, h), ca(h, g)
        return from_tokens(g + h), []


class SpectralGCN(nn.Module):
    """CLNet's global step: a graph whose edges are products of inlier weights w = relu(tanh(logit)),
    A = w wᵀ + I, symmetric-normalised, applied to the features. Computed in O(N) through the rank-1
    structure (no N×N matrix); the graph itself is detached, as in CLNet."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels), nn.ReLU())

    def forward(self, x: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            w = torch.relu(torch.tanh(logit)).unsqueeze(1)  # (B, 1, N)
            d = (w * w.sum(-1, keepdim=True) + 1.0).rsqrt()  # D^-1/2 of A = w wᵀ + I
        f = x.squeeze(-1) * d  # (B, C, N)
        out = d * (w * (f * w).sum(-1, keepdim=True) + f)
        return self.conv(out.unsqueeze(-1))


class CLNetEncoder(nn.Module):
    """CLNet-style local-to-global encoder (Zhao et al. 2021): residual blocks, DGCNN with annular
    convolution, a logit that steers a spectral GCN, one more residual block. aux = [that logit]."""

    def __init__(self, channels: int = 128, k: int = 9):
        super().__init__()
        self.k = k
        self.pre = nn.Sequential(*[ResBlock(channels, shortcut_conv=True) for _ in range(4)])
        self.dgcnn = AnnularConv(2 * channels, channels, k)
        self.post = nn.Sequential(*[ResBlock(channels, shortcut_conv=True) for _ in range(4)])
        self.logit = nn.Conv2d(channels, 1, 1)
        self.gcn = SpectralGCN(channels)
        self.final = ResBlock(channels, shortcut_conv=True)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        out = self.pre(x)
        out = self.post(self.dgcnn(graph_feature(out, self.k)))
        w0 = self.logit(out)[:, 0, :, 0]
        out = out + self.gcn(out, w0.detach())
        return self.final(out), [w0]


@dataclass(frozen=True)
class EncoderSpec:
    """How a pruner stage is built around an encoder family."""

    make: Callable[[int, int], nn.Module]  # (channels, k) → encoder
    n_aux: int  # auxiliary logit sets the encoder returns
    cls_blocks: tuple[int, int]  # residual blocks before the classification conv: (first stage, final stage)
    ess_blocks: int  # residual blocks of the final stage's weight head
    shortcut_conv: bool  # residual blocks with a 1×1 conv shortcut


ENCODERS: dict[str, EncoderSpec] = {
    "corrformer-small": EncoderSpec(lambda c, k: CorrFormer(c, k, layers=2), 0, (3, 0), 3, False),
    "corrformer-base": EncoderSpec(lambda c, k: CorrFormer(c, k, layers=4), 0, (3, 0), 3, False),
    "clnet": EncoderSpec(lambda c, k: CLNetEncoder(c, k), 1, (0, 0), 1, True),
}


def encoder_spec(name: str) -> EncoderSpec:
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; known: {', '.join(sorted(ENCODERS))}")
    return ENCODERS[name]
