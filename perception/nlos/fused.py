"""Inference-only fusion of MPP-T and DPP-T into one batched computation.

The two streams have the same architecture, so their weights are stacked (a leading axis of
2) and every layer runs once for both through batched matrix products (``torch.bmm``), with
the block mask, metric features and pooling weights shared. At the CPU batch sizes of live
inference the cost is per-operation overhead (dispatch and thread synchronisation, which a
contended CPU makes worse), so halving the number of operations matters: measured 1.5-2x
faster than the two separate streams for the small preset, outputs equal to float rounding
(tests/perception/nlos/test_nlos_fused.py). Hand-written because no library fuses two
differently weighted transformers; it reads its weights from the trained modules.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from perception.errors import InputError
from perception.nlos.model import (
    _LOGVAR_LIMIT,
    NlosOutput,
    NlosPatchNet,
    block_mask,
    metric_features,
)
from perception.nlos.packing import PackedBatch


def _stack(streams, get, dtype) -> nn.Parameter:
    return nn.Parameter(torch.stack([get(s).detach() for s in streams]).to(dtype),
                        requires_grad=False)


class FusedNlosNet(nn.Module):
    """``NlosPatchNet`` for inference, both streams batched; ``dtype`` float32 or bfloat16.

    In bfloat16 the patch embedding splits its float32 input into two bf16 terms (see
    ``perception.nlos.infer``) and returns float32 before the body runs in bf16.
    """

    def __init__(self, net: NlosPatchNet, dtype: torch.dtype = torch.float32):
        super().__init__()
        a, b = net.mppt, net.dppt
        for s in (a, b):
            if not s.input_folded:
                raise ValueError("fold the input standardisation first (convert_for_inference)")
        self.opts, self.dtype = a.opts, dtype
        m = (a, b)
        self.w_in = _stack(m, lambda s: s.to_tokens.weight.T, dtype)  # 2 d dim
        self.b_in = _stack(m, lambda s: s.to_tokens.bias[None], torch.float32)  # 2 1 dim
        self.pos_h = _stack(m, lambda s: s.pos_h, dtype)  # 2 g dim
        self.pos_w = _stack(m, lambda s: s.pos_w, dtype)
        self.metric = a.metric is not None
        if self.metric:
            self.w_met = _stack(m, lambda s: s.metric.weight.T, dtype)  # 2 f dim
            self.b_met = _stack(m, lambda s: s.metric.bias[None], dtype)
        self.register_buffer("freqs", a.freqs.clone().float(), persistent=False)
        blocks = []
        for (att_a, ff_a), (att_b, ff_b) in zip(a.blocks, b.blocks, strict=True):
            at, ff = (att_a, att_b), (ff_a, ff_b)
            blocks.append(nn.ParameterDict({
                "ln1w": _stack(at, lambda s: s.norm.weight[None], dtype),
                "ln1b": _stack(at, lambda s: s.norm.bias[None], dtype),
                "qkv": _stack(at, lambda s: s.to_qkv.weight.T, dtype),
                "out": _stack(at, lambda s: s.to_out.weight.T, dtype),
                "ln2w": _stack(ff, lambda s: s.net[0].weight[None], dtype),
                "ln2b": _stack(ff, lambda s: s.net[0].bias[None], dtype),
                "w1": _stack(ff, lambda s: s.net[1].weight.T, dtype),
                "b1": _stack(ff, lambda s: s.net[1].bias[None], dtype),
                "w2": _stack(ff, lambda s: s.net[4].weight.T, dtype),
                "b2": _stack(ff, lambda s: s.net[4].bias[None], dtype),
            }))
        self.blocks = nn.ModuleList(blocks)
        self.ln_w = _stack(m, lambda s: s.norm.weight[None], dtype)
        self.ln_b = _stack(m, lambda s: s.norm.bias[None], dtype)
        self.h1_w = _stack(m, lambda s: s.head[0].weight.T, dtype)
        self.h1_b = _stack(m, lambda s: s.head[0].bias[None], dtype)
        self.h2_w = _stack(m, lambda s: s.head[2].weight.T, dtype)
        self.h2_b = _stack(m, lambda s: s.head[2].bias[None], dtype)
        self.has_prior = a.prior is not None
        if self.has_prior:
            self.pr_w = _stack(m, lambda s: s.prior.weight.T, dtype)  # 2 2 dim
            self.pr_b = _stack(m, lambda s: s.prior.bias[None], dtype)

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        if self.dtype == torch.float32:
            return torch.baddbmm(self.b_in, x, self.w_in)
        hi = x.to(self.dtype)
        lo = (x - hi.float()).to(self.dtype)
        # One product over both halves, so the (largest) weight is read once.
        y = torch.bmm(torch.cat([hi, lo], dim=1), self.w_in).float()
        return y[:, : x.shape[1]] + y[:, x.shape[1]:] + self.b_in

    def forward(self, batch: PackedBatch) -> NlosOutput:
        """Per-plane estimates (normalised units), as ``NlosPatchNet.forward``."""
        b, n = batch.slot.shape
        dim, heads = self.opts.dim, self.opts.heads
        x = self._embed(torch.stack([batch.raw, batch.diff]).flatten(1, 2)).to(self.dtype)
        g = batch.grid.clamp(0, self.opts.max_grid - 1).flatten(0, 1)
        x = x + self.pos_h[:, g[:, 0]] + self.pos_w[:, g[:, 1]]
        if self.metric:
            feat = metric_features(batch.metric, self.freqs, self.opts.metric_scale_m)
            feat = feat.flatten(0, 1).to(self.dtype)
            x = x + torch.matmul(feat, self.w_met) + self.b_met
        mask = block_mask(batch.slot).repeat(2, 1, 1, 1)
        for p in self.blocks:
            h = torch.addcmul(p["ln1b"], F.layer_norm(x, (dim,)), p["ln1w"])
            q, k, v = rearrange(torch.bmm(h, p["qkv"]), "s (b n) (t h d) -> t (s b) h n d",
                                b=b, t=3, h=heads)
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            x = torch.baddbmm(x, rearrange(o, "(s b) h n d -> s (b n) (h d)", s=2), p["out"])
            h = torch.addcmul(p["ln2b"], F.layer_norm(x, (dim,)), p["ln2w"])
            h = F.gelu(torch.baddbmm(p["b1"], h, p["w1"]))
            x = torch.baddbmm(x + p["b2"], h, p["w2"])
        x = torch.addcmul(self.ln_b, F.layer_norm(x, (dim,)), self.ln_w).view(2, b, n, dim)
        real = (batch.slot >= 0).to(x.dtype)
        onehot = F.one_hot(batch.slot.clamp(min=0), batch.num_slots).to(x.dtype) * real[..., None]
        count = onehot.sum(1).clamp(min=1.0)
        pooled = (torch.einsum("bns,tbnd->tbsd", onehot, x) / count[None, ..., None]).flatten(1, 2)
        if self.has_prior:
            if batch.prior is None:
                raise InputError("this model predicts offsets from the hidden space's centre: "
                                 "the batch needs its prior (PackedBatch.with_prior)")
            pr = batch.prior_slots().flatten(0, 1).to(self.dtype)  # (b s) 2
            pooled = pooled + torch.baddbmm(self.pr_b, pr.expand(2, -1, -1), self.pr_w)
        h = F.gelu(torch.baddbmm(self.h1_b, pooled, self.h1_w))
        out = torch.baddbmm(self.h2_b, h, self.h2_w).view(2, b, batch.num_slots, 4)
        per = out[:, batch.plane_seq, batch.plane_slot].float()
        log_var = _LOGVAR_LIMIT * torch.tanh(per[..., 2:] / _LOGVAR_LIMIT)
        return NlosOutput(per[0, :, :2], log_var[0], per[1, :, :2], log_var[1])
