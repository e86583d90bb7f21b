"""Shipped NLOS-Patch checkpoints (see MODEL_CARD.md beside this file).

``DEFAULT_CHECKPOINT`` is the small model trained on simulated episodes with
``pathfinder dataset generate`` and ``pathfinder train --preset small``; its config is
``small.json`` beside it (the copy embedded in the safetensors header is authoritative), its
training options ``small-train.toml``. It is a ``center_offset`` model: give the estimator the
hidden space's centre (``NlosEstimator.set_hidden_center``); without one it uses the default
scenario's hidden room, the one it was trained on.
"""

from pathlib import Path

#: The shipped small model (safetensors).
DEFAULT_CHECKPOINT: Path = Path(__file__).resolve().parent / "small.safetensors"
