"""The SO(3) helpers of the filter's hot loops under the names the VIO modules use: batched
Rodrigues, its inverse for one matrix and batched skew matrices, plain numpy where scipy's
``Rotation`` objects' per-call overhead dominates for the 3-vectors handled hundreds of times
per frame. They live in ``perception.geometry``.
"""

from __future__ import annotations

from perception.geometry import skew_batch, so3_exp, so3_log

#: Rodrigues' formula (..., 3) -> (..., 3, 3) and its inverse for one matrix.
exp_so3 = so3_exp
log_so3 = so3_log

__all__ = ["exp_so3", "log_so3", "skew_batch"]
