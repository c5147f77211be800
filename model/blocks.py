"""Small building blocks shared by the encoders: residual point-wise blocks, kNN graphs, graph
attention, annular convolution, and Flowformer-style flow attention."""
from __future__ import annotations

import torch
from torch import nn


class ResBlock(nn.Module):
    """Point-wise residual block: (conv1×1, IN, BN, ReLU) ×2 + shortcut. (B, C, N, 1) → same.

    shortcut_conv: a 1×1 conv on the shortcut. CLNet's blocks allocate this conv but never apply it
    (pre=False); the CLNet encoder here applies it, so the parameter count is the same and none is dead.
    """

    def __init__(self, channels: int, shortcut_conv: bool = False):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 1), nn.InstanceNorm2d(channels), nn.BatchNorm2d(channels), nn.ReLU(),
            nn.Conv2d(channels, channels, 1), nn.InstanceNorm2d(channels), nn.BatchNorm2d(channels),
        )
        self.shortcut = nn.Conv2d(channels, channels, 1) if shortcut_conv else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


def knn(x: torch.Tensor, k: int, chunk: int = 512) -> torch.Tensor:
    """k nearest neighbours in feature space (a point is its own first neighbour).

    x: (B, C, N) → idx (B, N, k). Distances are computed `chunk` query rows at a time, so memory is
    O(B·chunk·N) instead of O(B·N²); no Python loop over points.
    """
    pts = x.detach().transpose(1, 2).float()  # (B, N, C); float32 even under autocast: ties decide
    out = []  # neighbours; detached: only indices leave, so no autograd graph is built for distances
    for s in range(0, pts.shape[1], chunk):
        d = torch.cdist(pts[:, s:s + chunk], pts)  # (B, chunk, N)
        out.append(d.topk(k, dim=-1, largest=False).indices)
    return torch.cat(out, 1)


def graph_feature(x: torch.Tensor, k: int) -> torch.Tensor:
    """Edge features [f_i, f_i − f_ij] over the kNN graph. x: (B, C, N, 1) → (B, 2C, N, k)."""
    B, C, N, _ = x.shape
    f = x.view(B, C, N)
    idx = knn(f, k)  # (B, N, k)
    nb = torch.gather(f, 2, idx.reshape(B, 1, N * k).expand(B, C, N * k)).view(B, C, N, k)
    center = f.unsqueeze(-1).expand(B, C, N, k)
    return torch.cat([center, center - nb], dim=1)


class _Gate(nn.Sequential):
    """Bottleneck 1×1 conv gate: C → C/r → C, BN, producing sigmoid-ready logits."""

    def __init__(self, channels: int, hidden: int):
        super().__init__(nn.Conv2d(channels, hidden, 1), nn.BatchNorm2d(hidden), nn.GELU(),
                         nn.Conv2d(hidden, channels, 1), nn.BatchNorm2d(channels))


class GraphAttention(nn.Module):
    """Graph attention over the kNN graph (after VSFormer's GAB): edge features [f_i, f_i − f_ij]
    embedded 2C → C, then three residual sigmoid gates from mean + max pooling: over channels (a
    weight per neighbour slot), over points (per channel and slot), over neighbours (per channel
    and point). x: (B, C, N, 1) → (B, C, N, k).

    The 1×1 embedding is linear in the edge feature, so W·[f_i, f_i − f_j] = (W₁ + W₂) f_i − W₂ f_j
    is computed per point and gathered: k = 9× fewer multiply-adds than embedding every edge, same
    result. VSFormer's point-wise convs *inside* the graph run here after aggregation instead (the
    encoder's local residual blocks): the same parameters at 1/k of the cost.
    """

    def __init__(self, channels: int, k: int):
        super().__init__()
        self.k = k
        self.embed = nn.Conv2d(2 * channels, channels, 1)
        self.norm = nn.Sequential(nn.InstanceNorm2d(channels), nn.BatchNorm2d(channels))
        self.slot_gate = _Gate(k, 3)  # acts on (B, k, N, 1): which neighbour slots matter
        self.nb_gate = _Gate(channels, channels // 4)
        self.ch_gate = _Gate(channels, channels // 4)

    @staticmethod
    def _pool(x: torch.Tensor, dim: int) -> torch.Tensor:
        # max(dim).values, not amax: the same values, and a backward that scatters into the arg-max
        # instead of comparing the whole (B, C, N, k) tensor with the max (1/6 of the block's time)
        return x.mean(dim, keepdim=True) + x.max(dim, keepdim=True).values

    def edges(self, x: torch.Tensor) -> torch.Tensor:
        """The normalised edge embedding, before the gates: (B, C, N, 1) → (B, C, N, k)."""
        B, C, N, _ = x.shape
        f = x.view(B, C, N)
        w = self.embed.weight.view(C, 2 * C)
        centre = torch.einsum("oc,bcn->bon", w[:, :C] + w[:, C:], f) + self.embed.bias.view(1, C, 1)
        other = torch.einsum("oc,bcn->bon", w[:, C:], f)
        idx = knn(f, self.k).reshape(B, 1, N * self.k).expand(B, C, N * self.k)
        return self.norm(centre.unsqueeze(-1) - torch.gather(other, 2, idx).view(B, C, N, self.k))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = self.edges(x)
        # residual gates g + g·σ(s), written g·(1 + σ(s)): one (B, C, N, k) product per gate instead of
        # a product and a sum (the gates are small; the edge tensor is what costs memory and time)
        g = g * (1 + torch.sigmoid(self.slot_gate(self._pool(g, 1).transpose(1, 3)).transpose(1, 3)))
        g = g * (1 + torch.sigmoid(self.nb_gate(self._pool(g, 2))))
        return g * (1 + torch.sigmoid(self.ch_gate(self._pool(g, 3))))


class AnnularConv(nn.Module):
    """Aggregate k neighbours in rings (CLNet): conv (1,3) stride 3, then conv over what is left.
    k = 9 → 3 → 1, k = 6 → 2 → 1. (B, Cin, N, k) → (B, C, N, 1)."""

    def __init__(self, in_channels: int, channels: int, k: int):
        super().__init__()
        if k not in (6, 9):
            raise ValueError("annular convolution is defined for k = 9 or k = 6")
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, channels, (1, 3), stride=(1, 3)), nn.BatchNorm2d(channels), nn.ReLU(),
            nn.Conv2d(channels, channels, (1, k // 3)), nn.BatchNorm2d(channels), nn.ReLU(),
        )

    def forward(self, g: torch.Tensor) -> torch.Tensor:
        return self.net(g)


class FlowAttention(nn.Module):
    """Flow attention (Flowformer, Wu et al. 2022): linear in N. Sigmoid feature maps; incoming /
    outgoing flows normalise, conservation gives each source a competition weight (softmax) and each
    sink an allocation gate (sigmoid). q: (B, L, C), kv: (B, S, C) → (B, L, C)."""

    def __init__(self, dim: int, heads: int = 4, eps: float = 1e-6):
        super().__init__()
        self.h, self.eps = heads, eps
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))

    def forward(self, x: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        S = kv.shape[1]
        def split(t, n):  # (B, n, C) → (B, h, n, d)
            return t.view(B, n, self.h, C // self.h).transpose(1, 2)

        q, k, v = torch.sigmoid(split(self.q(x), L)), torch.sigmoid(split(self.k(kv), S)), split(self.v(kv), S)
        e = self.eps
        qe, ke = q + e, k + e  # each used twice: computed (and kept for backward) once
        incoming = 1.0 / torch.einsum("bhld,bhd->bhl", qe, k.sum(2) + e)
        outgoing = 1.0 / torch.einsum("bhsd,bhd->bhs", ke, q.sum(2) + e)
        conserved_sink = torch.einsum("bhld,bhd->bhl", qe, (k * outgoing[..., None]).sum(2) + e)
        conserved_source = torch.einsum("bhsd,bhd->bhs", ke, (q * incoming[..., None]).sum(2) + e)
        conserved_source = conserved_source.clamp(-1.0, 1.0)
        allocation = torch.sigmoid(conserved_sink * (L / S))
        competition = torch.softmax(conserved_source, dim=-1) * S
        kv_ = torch.einsum("bhsd,bhsm->bhdm", k, v * competition[..., None])
        out = torch.einsum("bhld,bhdm->bhlm", q * incoming[..., None], kv_) * allocation[..., None]
        return self.o(out.transpose(1, 2).reshape(B, L, C))


class FlowBlock(nn.Module):
    """Pre-LN transformer block with flow attention and a GELU MLP (ratio 4): 198,272 params at C = 128.
    Self-attention when called with one argument, cross-attention (keys/values from `other`) with two."""

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), FlowAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x: torch.Tensor, other: torch.Tensor | None = None) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h if other is None else self.norm1(other))
        return x + self.mlp(self.norm2(x))


class SoftmaxBlock(nn.Module):
    """Pre-LN transformer block with exact (softmax) multi-head attention and a GELU MLP: O(N²) in
    the tokens, but a query can attend sharply to a few keys, which a linear kernel cannot. Not the
    paper's (its decoder is linear transformers): CorrMAE's `--decoder-attention softmax` option."""

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


def to_tokens(x: torch.Tensor) -> torch.Tensor:
    """(B, C, N, 1) → (B, N, C)."""
    return x.squeeze(-1).transpose(1, 2)


def from_tokens(t: torch.Tensor) -> torch.Tensor:
    """(B, N, C) → (B, C, N, 1)."""
    return t.transpose(1, 2).unsqueeze(-1)


__all__ = ["ResBlock", "knn", "graph_feature", "GraphAttention", "AnnularConv", "FlowAttention", "FlowBlock",
           "SoftmaxBlock", "to_tokens", "from_tokens"]
