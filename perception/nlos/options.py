"""Options of the NLOS-Patch network, its packing, loss and inference, with named presets.

``paper`` is the paper's configuration (section "Training Procedure": patch 64, attention
width 1024, depth 4, head dimension 128, token dropout 0.4, embedding dropout 0.2). The paper
does not give the number of heads or the MLP width; 8 heads of 128 (an inner width equal to the
model width, as in vit-pytorch) and an MLP of twice the width give about 46 M parameters per
stream, the figure the issue quotes. ``small`` is sized for real-time CPU inference.
"""

from __future__ import annotations

from typing import Literal

import pydantic

from perception.config import Options
from perception.errors import ConfigError


class NetOptions(Options):
    """Architecture of one plane-patch transformer stream (MPP-T and DPP-T share it)."""

    patch: int = pydantic.Field(32, ge=2, le=256, description="patch side (px)")
    channels: int = pydantic.Field(3, ge=1, le=4)
    dim: int = pydantic.Field(192, ge=8, description="token width (attention dimension)")
    depth: int = pydantic.Field(4, ge=1, le=48)
    heads: int = pydantic.Field(4, ge=1)
    dim_head: int = pydantic.Field(48, ge=4)
    mlp_dim: int = pydantic.Field(384, ge=8)
    head_hidden: int = pydantic.Field(192, ge=4, description="hidden width of the 2-layer head")
    #: Largest patch grid per side of one plane; larger planes are downsampled to fit
    #: (NaViT's resolution sampling). It also sizes the factorised position tables.
    max_grid: int = pydantic.Field(16, ge=1, le=512)
    #: A patch is kept only if at least this fraction of its pixels is valid.
    min_valid_fraction: float = pydantic.Field(0.5, gt=0.0, le=1.0)
    token_dropout: float = pydantic.Field(0.0, ge=0.0, lt=1.0)
    emb_dropout: float = pydantic.Field(0.0, ge=0.0, lt=1.0)
    dropout: float = pydantic.Field(0.0, ge=0.0, lt=1.0)
    #: Add a Fourier embedding of each patch's metric position on the wall (m) to the paper's
    #: grid-index embeddings, so planes rectified at different pixel densities agree.
    metric_embedding: bool = True
    #: Length scale (m) of the metric embedding's lowest frequency.
    metric_scale_m: float = pydantic.Field(16.0, gt=0.0)
    #: What the position output means: ``plane`` (the paper: the person's (u, n) in the
    #: plane's frame, less one global offset) or ``center_offset`` (the person's offset from
    #: the hidden space's centre in the plane's frame; the network then also reads that centre,
    #: see ``perception.nlos.normalise``; our deviation, for a learnable prior).
    target: Literal["plane", "center_offset"] = "plane"
    #: What MPP-T reads: ``raw`` (the paper: the masked rectified plane) or ``relative``
    #: (the plane's change against the wall's running background, image / background - 1,
    #: perception/planes/background.py; our deviation: it divides the unseen room's texture and
    #: lighting out, which a raw plane leaves ~100 times above the person's signal).
    mpp_input: Literal["raw", "relative"] = "raw"
    #: With ``relative``: changes larger than this are not the person's (who changes a wall
    #: by a few percent at most) but a mask edge or a wall's first views: they read as 0.
    #: Measured on the default data: median |relative| 0.4 %, 99th percentile 14 %.
    relative_clip: float = pydantic.Field(0.05, gt=0.0)
    #: With ``relative``: Gaussian low-pass of the relative change (sigma in metres on the
    #: wall, normalised over the valid pixels; 0 = none). The person's effect is smooth over
    #: tens of centimetres, the pixel noise is not.
    relative_blur_m: float = pydantic.Field(0.0, ge=0.0)
    #: What DPP-T reads: ``raw`` (the paper: the difference image, in linear intensity) or
    #: ``relative`` (the difference over the previous view, ``diff / (image - diff)``; changes
    #: beyond ``relative_clip`` read as 0): the wall's texture divided out, as for MPP-T.
    dpp_input: Literal["raw", "relative"] = "raw"

    @pydantic.model_validator(mode="after")
    def _check(self) -> NetOptions:
        if self.dim % 2:
            raise ValueError("dim must be even")
        return self


class LossOptions(Options):
    """The training loss: the paper's MSE sum, or a Gaussian negative log-likelihood."""

    kind: Literal["mse", "nll"] = "mse"
    alpha: float = pydantic.Field(1.0, ge=0.0, description="weight of the velocity term")
    #: In ``mse`` mode, weight of a Gaussian NLL on the log-variances with the means detached
    #: (trains the variances fusion needs without touching the paper's mean loss); 0 = paper.
    logvar_weight: float = pydantic.Field(0.1, ge=0.0)


class InferOptions(Options):
    """How inference runs on this machine (measured by ``pathfinder bench nlos``)."""

    precision: Literal["fp32", "bf16", "int8", "auto"] = "auto"
    #: Run MPP-T and DPP-T as one batched computation (fp32/bf16; see perception.nlos.fused).
    fused: bool = True
    threads: int | None = pydantic.Field(None, ge=1)


class NlosOptions(Options):
    """Everything that defines an NLOS-Patch model and how it is trained."""

    preset: str = "small"
    net: NetOptions = NetOptions()
    loss: LossOptions = LossOptions()
    #: Planes per step the network reads (the paper: the three largest).
    planes_per_step: int = pydantic.Field(3, ge=1, le=64)
    #: Which planes those are (perception.nlos.selection): "hidden_first", the walls facing and
    #: nearest the hidden space's centre (ours), or "largest", the paper's.
    plane_order: Literal["hidden_first", "largest"] = "hidden_first"
    #: Token budget of one packed training sequence (several steps share one sequence).
    max_tokens_per_sequence: int = pydantic.Field(512, ge=1)


_PRESETS: dict[str, dict] = {
    "paper": {
        "net": {
            "patch": 64, "dim": 1024, "depth": 4, "heads": 8, "dim_head": 128,
            "mlp_dim": 2048, "head_hidden": 1024, "max_grid": 16,
            "token_dropout": 0.4, "emb_dropout": 0.2, "dropout": 0.0,
        },
        "max_tokens_per_sequence": 256,
    },
    "small": {
        "net": {
            "patch": 32, "dim": 128, "depth": 4, "heads": 4, "dim_head": 32,
            "mlp_dim": 256, "head_hidden": 128, "max_grid": 16,
            "token_dropout": 0.2, "emb_dropout": 0.1, "dropout": 0.0,
        },
        "max_tokens_per_sequence": 512,
    },
    # For unit tests and smoke runs: trains in seconds on one core.
    "tiny": {
        "net": {
            "patch": 8, "dim": 32, "depth": 2, "heads": 2, "dim_head": 16,
            "mlp_dim": 64, "head_hidden": 32, "max_grid": 16,
            "token_dropout": 0.0, "emb_dropout": 0.0, "dropout": 0.0,
        },
        "max_tokens_per_sequence": 256,
    },
}

PRESETS: tuple[str, ...] = tuple(_PRESETS)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(
            out.get(key), dict) else value
    return out


def preset(name: str, **overrides: dict) -> NlosOptions:
    """The named preset (``paper``, ``small``, ``tiny``), with optional nested overrides."""
    if name not in _PRESETS:
        raise ConfigError(f"unknown NLOS preset {name!r} (choose from {', '.join(PRESETS)})")
    data = _merge({"preset": name, **_PRESETS[name]}, overrides)
    try:
        return NlosOptions.model_validate(data)
    except pydantic.ValidationError as err:
        fields = "; ".join(
            f"field '{'.'.join(map(str, e['loc']))}': {e['msg']}" for e in err.errors())
        raise ConfigError(f"preset {name!r}: {fields}") from None
