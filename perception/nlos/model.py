"""The NLOS-Patch network: two NaViT-style plane-patch transformers (MPP-T and DPP-T).

A compact file in the style of vit-pytorch's ``na_vit``: a linear patch embedding plus
factorised height/width position embeddings (and, optionally, a Fourier embedding of each
patch's metric position on the wall), token dropout, pre-norm transformer blocks whose
attention is block-diagonal (a token attends only to tokens of its own plane slot, through
``torch.nn.functional.scaled_dot_product_attention`` with a boolean mask), masked mean pooling
per plane and a two-layer MLP head. MPP-T reads the raw planes and predicts the position
``X_m``; DPP-T reads the difference planes and predicts the velocity ``V_m``; each also
predicts a log-variance per component. Outputs are in normalised units (see
``perception.nlos.normalise``); ``NlosEstimator`` converts them to metres.

Choices the paper leaves open: no per-patch LayerNorm on the input (it would erase each
patch's mean brightness, which carries the NLOS signal); instead fixed per-channel input
standardisation buffers (set from training data). Padding tokens form a block of their own
(slot -1), so no attention row is ever fully masked (which gives NaN in SDPA). The log-variance
outputs are soft-clamped to [-12, 12]. ``center_offset`` models (see
``perception.nlos.normalise``) add an embedding of the hidden space's centre in the plane's
frame to each plane's pooled feature; their zero output is the room-centre predictor.

Attention implementation (measured with ``pathfinder bench nlos --attention`` on this project's
2-core AMX Xeon, contended, so indicative): at one step's shapes (3 planes, 13-48 tokens)
the block-masked SDPA takes ~50 us per call against ~70-100 us for a per-plane loop of SDPA
calls, ~0.1-0.2 ms for compiled FlexAttention (plus 5-35 s of compilation, and C++ compile
failures at some shapes) and tens of ms for nested jagged tensors (their construction
dominates). Only for long multi-step sequences (8 steps, ~400 tokens) does the per-plane loop
win (~0.5 vs ~0.7-1 ms), and attention is a small part of the cost there. So: SDPA with a mask.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from perception.errors import InputError
from perception.nlos.options import NetOptions
from perception.nlos.packing import METRIC_FEATURES, PackedBatch

#: Frequencies (octaves) of the metric position embedding.
_FOURIER_OCTAVES = 6
_LOGVAR_LIMIT = 12.0


@dataclass
class NlosOutput:
    """Per-plane outputs in input order (``m`` planes), normalised units.

    position, log_var_position, velocity, log_var_velocity: ``m 2`` each.
    """

    position: torch.Tensor
    log_var_position: torch.Tensor
    velocity: torch.Tensor
    log_var_velocity: torch.Tensor


def block_mask(slot: torch.Tensor) -> torch.Tensor:
    """Attention mask ``b 1 n n``: True where query and key share a plane slot."""
    return (slot[:, :, None] == slot[:, None, :])[:, None]


def metric_features(metric: torch.Tensor, freqs: torch.Tensor, scale_m: float) -> torch.Tensor:
    """Fourier features of the patch centres plus the patch extent and valid fraction.

    metric ``... 5`` (see ``packing.METRIC_FEATURES``) -> ``... 4 * octaves + 3``.
    """
    uv = metric[..., :2, None] * freqs.to(metric.dtype)  # ... 2 octaves
    rest = torch.cat([metric[..., 2:4] / scale_m * 10.0, metric[..., 4:]], dim=-1)
    return torch.cat([uv.sin().flatten(-2), uv.cos().flatten(-2), rest], dim=-1)


def drop_tokens(slot: torch.Tensor, p: float) -> tuple[torch.Tensor, torch.Tensor]:
    """NaViT token dropout: keep each token with probability ``1 - p`` (at least one per plane).

    Returns ``index`` (``b n'``, positions of kept tokens, kept ones first in order) and the new
    ``slot`` (``b n'``; -1 for padding), so the sequence really gets shorter.
    """
    b = slot.shape[0]
    real = slot >= 0
    keep = (torch.rand(slot.shape, device=slot.device) >= p) & real
    s = int(slot.max().item()) + 1 if real.any() else 1
    key = torch.where(real, torch.arange(b, device=slot.device)[:, None] * s + slot, b * s)
    kept = torch.zeros(b * s + 1, device=slot.device).index_add_(
        0, key.reshape(-1), keep.reshape(-1).float())
    prev = torch.cat([torch.full_like(slot[:, :1], -2), slot[:, :-1]], dim=1)
    first = real & (slot != prev)  # tokens of a plane are contiguous after packing
    keep |= first & (kept[key] == 0)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
    n_new = max(int(keep.sum(1).max().item()), 1)
    index = order[:, :n_new]
    new_slot = torch.gather(torch.where(keep, slot, -1), 1, index)
    return index, new_slot


class Attention(nn.Module):
    """Multi-head self-attention with a boolean block mask."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        inner = heads * dim_head
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x: ``b n dim``, mask: ``b 1 n n`` -> ``b n dim``."""
        q, k, v = rearrange(self.to_qkv(self.norm(x)), "b n (t h d) -> t b h n d", t=3,
                            h=self.heads)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(rearrange(out, "b h n d -> b n (h d)"))


class FeedForward(nn.Module):
    """Pre-norm MLP block."""

    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(),
                                 nn.Dropout(dropout), nn.Linear(hidden, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``b n dim`` -> ``b n dim``."""
        return self.net(x)


class PlanePatchTransformer(nn.Module):
    """One stream: packed plane patches -> per-slot (mean 2, log-variance 2)."""

    def __init__(self, opts: NetOptions):
        super().__init__()
        self.opts = opts
        p, c, dim = opts.patch, opts.channels, opts.dim
        self.register_buffer("in_mean", torch.zeros(c))
        self.register_buffer("in_std", torch.ones(c))
        self.to_tokens = nn.Linear(p * p * c, dim)
        #: True once ``fold_input_standardisation`` moved the buffers into ``to_tokens``.
        self.input_folded = False
        self.pos_h = nn.Parameter(torch.randn(opts.max_grid, dim) * 0.02)
        self.pos_w = nn.Parameter(torch.randn(opts.max_grid, dim) * 0.02)
        n_fourier = 2 * 2 * _FOURIER_OCTAVES + (METRIC_FEATURES - 2)
        self.metric = nn.Linear(n_fourier, dim) if opts.metric_embedding else None
        self.register_buffer(
            "freqs", math.pi * 2.0 ** torch.arange(_FOURIER_OCTAVES) / opts.metric_scale_m,
            persistent=False)
        self.emb_drop = nn.Dropout(opts.emb_dropout)
        self.blocks = nn.ModuleList(
            nn.ModuleList([Attention(dim, opts.heads, opts.dim_head, opts.dropout),
                           FeedForward(dim, opts.mlp_dim, opts.dropout)])
            for _ in range(opts.depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Sequential(nn.Linear(dim, opts.head_hidden), nn.GELU(),
                                  nn.Linear(opts.head_hidden, 4))
        #: ``center_offset`` models: the hidden space's centre in the plane frame (normalised),
        #: embedded and added to the pooled plane feature.
        self.prior = nn.Linear(2, dim) if opts.target == "center_offset" else None
        if self.prior is not None:
            # A zero mean output is the room-centre (position) and standing-still (velocity)
            # predictor; zero biases start near it. Zeroing the weights as well would start
            # exactly there but starves the body of gradient (measured on the synthetic set,
            # 3 epochs: 1.97 m against 1.58 m without), so they keep their usual init.
            with torch.no_grad():
                self.head[2].bias[:2].zero_()

    @torch.no_grad()
    def fold_input_standardisation(self) -> None:
        """Fold the input standardisation into the patch embedding (for inference)."""
        if self.input_folded:
            return
        reps = self.to_tokens.in_features // self.opts.channels
        scale = (1.0 / self.in_std).repeat(reps)
        shift = (-self.in_mean / self.in_std).repeat(reps)
        w = self.to_tokens.weight
        self.to_tokens.bias += w @ shift
        w *= scale
        self.input_folded = True

    def _metric_features(self, metric: torch.Tensor) -> torch.Tensor:
        return metric_features(metric, self.freqs, self.opts.metric_scale_m)

    def forward(self, patches: torch.Tensor, grid: torch.Tensor, metric: torch.Tensor,
                slot: torch.Tensor, num_slots: int, prior: torch.Tensor | None = None
                ) -> torch.Tensor:
        """patches ``b n d``, grid ``b n 2``, metric ``b n 5``, slot ``b n``, prior ``b s 2``
        (``center_offset`` models) -> ``b s 4``."""
        if self.training and self.opts.token_dropout > 0:
            index, slot = drop_tokens(slot, self.opts.token_dropout)
            patches = torch.gather(patches, 1, index[..., None].expand(-1, -1, patches.shape[-1]))
            grid = torch.gather(grid, 1, index[..., None].expand(-1, -1, 2))
            metric = torch.gather(metric, 1, index[..., None].expand(-1, -1, metric.shape[-1]))
        x = patches
        if not self.input_folded:
            # Per-channel standardisation as one fused multiply-add over the flattened patch
            # (channels are its fastest axis: "(p1 p2 c)").
            reps = patches.shape[-1] // self.opts.channels
            scale = (1.0 / self.in_std).repeat(reps).to(patches.dtype)
            shift = (-self.in_mean / self.in_std).repeat(reps).to(patches.dtype)
            x = torch.addcmul(shift, patches, scale)
        grid = grid.clamp(0, self.opts.max_grid - 1)
        # The body may run in another precision than the patch embedding (see infer.py).
        dtype = self.pos_h.dtype
        x = self.to_tokens(x).to(dtype) + self.pos_h[grid[..., 0]] + self.pos_w[grid[..., 1]]
        if self.metric is not None:
            x = x + self.metric(self._metric_features(metric).to(dtype))
        x = self.emb_drop(x)
        mask = block_mask(slot)
        for attn, ff in self.blocks:
            x = x + attn(x, mask)
            x = x + ff(x)
        x = self.norm(x)
        # Masked mean pooling per slot; padding (slot -1) belongs to no slot.
        real = (slot >= 0).to(x.dtype)
        onehot = F.one_hot(slot.clamp(min=0), num_slots).to(x.dtype) * real[..., None]
        count = onehot.sum(1).clamp(min=1.0)  # b s; empty slots stay finite
        pooled = torch.einsum("bns,bnd->bsd", onehot, x) / count[..., None]
        if self.prior is not None:
            if prior is None:
                raise ValueError("a center_offset model needs the prior (PackedBatch.prior)")
            pooled = pooled + self.prior(prior.to(pooled.dtype))
        return self.head(pooled)


def _split(out: torch.Tensor, batch: PackedBatch) -> tuple[torch.Tensor, torch.Tensor]:
    per_plane = out[batch.plane_seq, batch.plane_slot].float()
    log_var = _LOGVAR_LIMIT * torch.tanh(per_plane[:, 2:] / _LOGVAR_LIMIT)
    return per_plane[:, :2], log_var


class NlosPatchNet(nn.Module):
    """MPP-T (raw planes -> position) and DPP-T (difference planes -> velocity)."""

    def __init__(self, opts: NetOptions):
        super().__init__()
        self.opts = opts
        self.mppt = PlanePatchTransformer(opts)
        self.dppt = PlanePatchTransformer(opts)

    def forward(self, batch: PackedBatch) -> NlosOutput:
        """Per-plane estimates (normalised units) for every plane in ``batch``."""
        prior = batch.prior_slots() if self.opts.target == "center_offset" else None
        if prior is not None and batch.prior is None:
            raise InputError("this model predicts offsets from the hidden space's centre: "
                             "the batch needs its prior (PackedBatch.with_prior)")
        pos, lv_pos = _split(self.mppt(batch.raw, batch.grid, batch.metric, batch.slot,
                                       batch.num_slots, prior), batch)
        vel, lv_vel = _split(self.dppt(batch.diff, batch.grid, batch.metric, batch.slot,
                                       batch.num_slots, prior), batch)
        return NlosOutput(pos, lv_pos, vel, lv_vel)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
