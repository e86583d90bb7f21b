"""NLOS-Patch checkpoints: weights in safetensors, the model's config in its metadata.

A checkpoint is one ``.safetensors`` file whose header metadata holds ``format``
(``pathfinder-nlos-checkpoint``), ``config`` (JSON: the ``NlosOptions``, the target
normalisation, training provenance) and ``sha256`` (over every tensor's name and bytes, in
name order: safetensors checks its header but not the data, so a flipped bit would otherwise
load silently). A readable copy of the config is written next to it as ``<name>.json``; the
embedded one is authoritative. Writes are atomic (temporary file, then rename). Anything
missing, truncated, corrupted or foreign raises ``CheckpointError`` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import pydantic
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from perception.errors import CheckpointError
from perception.files import atomic_write_text
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import NlosOptions

FORMAT = "pathfinder-nlos-checkpoint"
VERSION = 1


def tensors_digest(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over the names and raw bytes of ``tensors`` in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | Path, net: torch.nn.Module, config: dict[str, Any],
                    fmt: str = FORMAT, version: int = VERSION) -> Path:
    """Save ``net``'s weights and ``config`` atomically to ``path`` (a .safetensors file),
    marked as ``fmt`` version ``version`` (the NLOS format unless a caller has its own)."""
    path = Path(path)
    module = net.module if hasattr(net, "module") else net  # unwrap DDP
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}
    meta = {"format": fmt, "version": str(version), "config": json.dumps(config),
            "sha256": tensors_digest(tensors)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=meta)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    atomic_write_text(path.with_suffix(".json"), json.dumps(config, indent=2) + "\n")
    return path


def read_checkpoint(path: str | Path, fmt: str = FORMAT, version: int = VERSION,
                    kind: str = "NLOS") -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read and verify a checkpoint of format ``fmt`` (errors call it a ``kind``
    checkpoint): its tensors and its config."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - not a dict
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({err})") from None
    if meta.get("format") != fmt:
        raise CheckpointError(f"{path}: not a PathFinder {kind} checkpoint "
                              f"(format {meta.get('format')!r}, expected {fmt!r})")
    if meta.get("version") != str(version):
        raise CheckpointError(f"{path}: {kind} checkpoint version {meta.get('version')!r} is "
                              f"not supported (expected {version})")
    if tensors_digest(tensors) != meta.get("sha256"):
        raise CheckpointError(f"{path}: checksum mismatch: the weights are corrupted")
    try:
        config = json.loads(meta["config"])
    except (KeyError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path}: bad config metadata ({err})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: config metadata is not a JSON object")
    return tensors, config


def options_from_config(config: dict[str, Any], source: str) -> NlosOptions:
    """The ``NlosOptions`` stored in a checkpoint's config."""
    try:
        return NlosOptions.model_validate(config["options"])
    except KeyError:
        raise CheckpointError(f"{source}: config has no 'options'") from None
    except pydantic.ValidationError as err:
        fields = "; ".join(f"field 'options.{'.'.join(map(str, e['loc']))}': {e['msg']}"
                           for e in err.errors())
        raise CheckpointError(f"{source}: {fields}") from None


def load_model(path: str | Path) -> tuple[NlosPatchNet, NlosOptions, Normalisation,
                                          dict[str, Any]]:
    """Build the network stored in ``path``: (net in eval mode, options, normalisation, config)."""
    tensors, config = read_checkpoint(path)
    opts = options_from_config(config, str(path))
    norm = Normalisation.from_dict(config.get("normalisation", {}), str(path))
    net = NlosPatchNet(opts.net)
    load_weights(net, tensors, str(path))
    return net.eval(), opts, norm, config


def load_weights(net: torch.nn.Module, tensors: dict[str, torch.Tensor], source: str) -> None:
    """Load ``tensors`` into ``net`` strictly; any mismatch raises ``CheckpointError``."""
    want = net.state_dict()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    bad = sorted(k for k in set(want) & set(tensors) if want[k].shape != tensors[k].shape)
    if missing or extra or bad:
        parts = []
        if missing:
            parts.append(f"missing {missing[:3]}")
        if extra:
            parts.append(f"unexpected {extra[:3]}")
        if bad:
            parts.append(f"shape mismatch {[(k, tuple(tensors[k].shape)) for k in bad[:3]]}")
        raise CheckpointError(f"{source}: weights do not fit the configured model: "
                              + "; ".join(parts))
    net.load_state_dict(tensors, strict=True)
