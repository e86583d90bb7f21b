"""Checkpoints of the learned baselines: safetensors weights with their config as metadata.

The NLOS-Patch checkpoints' scheme and code (``perception.nlos.checkpoint``): the header holds
``format`` (``pathfinder-baseline-checkpoint``), ``version``, ``config`` (JSON: the
``BaselineNetOptions`` under ``model``, training provenance and validation figures) and
``sha256`` over every tensor; a JSON copy sits next to the file. Anything missing, corrupted or
foreign raises ``CheckpointError`` naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pydantic
import torch

from perception.baselines.factory import build_baseline
from perception.baselines.layers import FrameBaseline
from perception.baselines.options import BaselineNetOptions
from perception.errors import CheckpointError
from perception.nlos.checkpoint import load_weights, read_checkpoint, save_checkpoint

FORMAT = "pathfinder-baseline-checkpoint"
VERSION = 1


def save_baseline(path: str | Path, net: FrameBaseline, config: dict[str, Any]) -> Path:
    """Write ``net``'s weights and ``config`` (``model`` is added) atomically to ``path``."""
    config = {**config, "model": net.opts.model_dump(mode="json")}
    return save_checkpoint(path, net, config, FORMAT, VERSION)


def load_baseline(path: str | Path) -> tuple[FrameBaseline, dict[str, Any]]:
    """The network stored in ``path`` (eval mode) and its config."""
    tensors, config = read_checkpoint(path, FORMAT, VERSION, kind="baseline")
    try:
        opts = BaselineNetOptions.model_validate(config["model"])
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: bad config metadata ({err})") from None
    except pydantic.ValidationError as err:
        raise CheckpointError(f"{path}: bad model options: {err.errors()[0]['msg']}") from None
    net = build_baseline(opts)
    load_weights(net, tensors, str(path))
    return net.eval(), config


def parameters_of(net: torch.nn.Module) -> int:
    """All parameters (for the model card)."""
    return sum(p.numel() for p in net.parameters())
