"""Options of the full-frame baselines: their architectures and how they are trained.

The papers' networks were sized for GPUs and their own image sizes; ours are scaled to train on
two CPU cores (64 x 64 input, a few hundred thousand parameters), keeping each paper's
structure. Every choice the papers leave open is written down in the model's module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pydantic

from perception.config import Options

#: The learned baselines, by their evaluation names.
LEARNED: tuple[str, ...] = ("tancik2018", "he2022", "pacnet2023")
#: Every baseline, learned or not.
ALL: tuple[str, ...] = (*LEARNED, "background_centroid")

BaselineName = Literal["tancik2018", "he2022", "pacnet2023"]


class BaselineNetOptions(Options):
    """The architecture of one learned baseline."""

    name: BaselineName
    #: Network input (rows, cols): frames are area-averaged to it (which also averages noise).
    input_size: tuple[int, int] = (64, 64)
    channels: int = pydantic.Field(3, ge=1, le=4)
    #: Base number of convolution channels; stages double it.
    width: int = pydantic.Field(16, ge=2, le=256)
    #: Width of the fully connected / recurrent layers.
    hidden: int = pydantic.Field(128, ge=4, le=4096)
    dropout: float = pydantic.Field(0.2, ge=0.0, lt=1.0)

    @pydantic.field_validator("input_size")
    @classmethod
    def _size(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 16 or max(v) > 512 or v[0] % 16 or v[1] % 16:
            raise ValueError(f"input_size must be multiples of 16 in [16, 512], got {list(v)}")
        return v


class BaselineTrainOptions(Options):
    """One training run of a learned baseline (``pathfinder train-baseline``)."""

    name: BaselineName
    data: Path
    out: Path
    epochs: int = pydantic.Field(15, ge=1)
    #: Windows (sequences of ``seq_len`` consecutive steps) per optimisation step.
    batch_size: int = pydantic.Field(16, ge=1)
    #: Steps per training window; None: 1 for the per-frame models, 12 for PAC-Net.
    seq_len: int | None = pydantic.Field(None, ge=1, le=256)
    lr: float = pydantic.Field(1e-3, gt=0)
    weight_decay: float = pydantic.Field(1e-4, ge=0)
    #: Weight of PAC-Net's velocity loss (MSE of consecutive position differences).
    alpha_v: float = pydantic.Field(1.0, ge=0)
    val_fraction: float = pydantic.Field(0.15, ge=0, lt=1)
    seed: int = pydantic.Field(0, ge=0)
    #: Use only the first N episodes of the data set (None: all).
    max_episodes: int | None = pydantic.Field(None, ge=1)
    threads: int | None = pydantic.Field(None, ge=1)
    verify: bool = True
    progress: bool = True
    #: Architecture overrides (e.g. {"width": 8}).
    model: dict = pydantic.Field(default_factory=dict)
    #: Start from the room-centre predictor (output layer zeroed): the same starting point as
    #: a ``center_offset`` NLOS network, whose zero output is the room centre too.
    zero_init_output: bool = True

    def window(self) -> int:
        """The training window length for this model."""
        if self.seq_len is not None:
            return self.seq_len
        return 12 if self.name == "pacnet2023" else 1
