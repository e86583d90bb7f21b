"""Small, fast SO(3) helpers for the filter's hot loops (batched Rodrigues, batched skew):
plain numpy, where scipy's ``Rotation`` objects' per-call overhead dominates for the
3-vectors handled hundreds of times per frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.geometry import so3_exp, so3_log

F64 = NDArray[np.float64]


def skew_batch(v: ArrayLike) -> F64:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


#: Rodrigues' formula (..., 3) -> (..., 3, 3) and its inverse for one matrix: the closed forms
#: in ``perception.geometry``.
exp_so3 = so3_exp
log_so3 = so3_log
