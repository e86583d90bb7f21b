"""Normalisation of the network's targets, stored in every checkpoint's config.

Positions (u, n) in a plane's frame are normalised by the room size, as in the paper ("all
values of the NLOS object's position were normalised by the size of the room"), after
subtracting the training set's mean position so that the mean predictor is zero:
``x_norm = (x - position_offset) / position_scale`` with ``position_scale`` the largest
horizontal extent of the hidden rooms in the training data (m). Velocities are divided by
``velocity_scale`` (m/s; the RMS velocity component of the training data), so the position
and velocity terms of the loss have comparable size and ``alpha`` keeps its meaning.
A log-variance in normalised units becomes one in SI units by adding ``2 log(scale)``.

Centre-relative targets (``relative_to_center``; the network's ``target = "center_offset"``),
our reasoned deviation from the paper: the person's (u, n) in a wall's frame varies by metres
from wall to wall (each wall has its own origin and orientation), and nothing in a wall's image
says where the room lies relative to that wall, so one global offset leaves the network an
unlearnable prior (measured on the default scenario: the global-mean predictor 6.7 m RMSE
against 1.8 m for the room's centre). So the target is the offset of the person from the
hidden space's centre, expressed in the plane's frame:
``x_norm = (x - c_plane) / position_scale``, where ``c_plane`` is the centre's floor point in
that plane's frame. At run time the scene / floor plan gives the hidden space, so the
estimator takes its centre as an input (``NlosEstimator.set_hidden_center``); a zero output is
then exactly the room-centre predictor, and "beat the centre" is what training optimises.
The network also reads ``c_plane / position_scale`` (see ``prior_input``), so it can place an
image cue (which is relative to the wall) against the centre it must predict an offset from.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from perception.errors import CheckpointError


@dataclass(frozen=True)
class Normalisation:
    """Affine maps between SI units (m, m/s) and the network's normalised units."""

    position_offset: tuple[float, float] = (0.0, 0.0)
    position_scale: float = 10.0
    velocity_scale: float = 1.0
    #: Positions are offsets from the hidden space's centre in each plane's frame (see above).
    relative_to_center: bool = False

    def __post_init__(self) -> None:
        if not (self.position_scale > 0 and self.velocity_scale > 0
                and all(math.isfinite(v) for v in self.position_offset)):
            raise ValueError(f"invalid normalisation {self}")

    def _offset(self, center: np.ndarray | torch.Tensor | None, like: Any) -> Any:
        if not self.relative_to_center:
            off = np.asarray(self.position_offset, np.float32)
        elif center is None:
            raise ValueError("centre-relative positions need the hidden space's centre in "
                             "each plane's frame")
        else:
            off = center
        if isinstance(like, torch.Tensor):
            return torch.as_tensor(off, dtype=like.dtype, device=like.device)
        return np.asarray(off)

    def encode_position(self, x: np.ndarray | torch.Tensor,
                        center: np.ndarray | torch.Tensor | None = None
                        ) -> np.ndarray | torch.Tensor:
        """Metres in the plane frame -> normalised (``center``: the hidden space's centre in
        the plane frame, ``... 2``; needed, and only used, with ``relative_to_center``)."""
        if not isinstance(x, torch.Tensor):
            x = np.asarray(x)
        return (x - self._offset(center, x)) / self.position_scale

    def decode_position(self, y: np.ndarray | torch.Tensor,
                        center: np.ndarray | torch.Tensor | None = None
                        ) -> np.ndarray | torch.Tensor:
        """Normalised -> metres in the plane frame (``center`` as in ``encode_position``)."""
        if not isinstance(y, torch.Tensor):
            y = np.asarray(y)
        return y * self.position_scale + self._offset(center, y)

    def prior_features(self, center: np.ndarray) -> np.ndarray:
        """The network's prior input: the centre in the plane frame over the room scale."""
        return np.asarray(center, np.float32) / np.float32(self.position_scale)

    def encode_velocity(self, v: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """m/s -> normalised."""
        return v / self.velocity_scale

    def decode_velocity(self, y: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Normalised -> m/s."""
        return y * self.velocity_scale

    def position_log_var_si(self, lv: np.ndarray) -> np.ndarray:
        """Normalised log-variance of a position -> log m^2."""
        return lv + 2.0 * math.log(self.position_scale)

    def velocity_log_var_si(self, lv: np.ndarray) -> np.ndarray:
        """Normalised log-variance of a velocity -> log (m/s)^2."""
        return lv + 2.0 * math.log(self.velocity_scale)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        d = asdict(self)
        d["position_offset"] = list(self.position_offset)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> Normalisation:
        """Inverse of ``to_dict``; a malformed entry raises ``CheckpointError`` naming source."""
        try:
            off = tuple(float(v) for v in d["position_offset"])
            if len(off) != 2:
                raise ValueError("position_offset must have 2 components")
            relative = d.get("relative_to_center", False)
            if not isinstance(relative, bool):
                raise TypeError("relative_to_center must be true or false")
            return cls(off, float(d["position_scale"]), float(d["velocity_scale"]), relative)
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{source}: bad 'normalisation' entry: {err}") from None


def center_in_planes(world_from_plane: np.ndarray, center_xy: np.ndarray) -> np.ndarray:
    """Floor point(s) ``center_xy`` (world x, y; ``2`` or ``k 2``) in each plane's frame:
    ``k 2`` (u, n), as the targets are (``perception.nlos.data.plane_targets``)."""
    T = np.asarray(world_from_plane, np.float64).reshape(-1, 4, 4)
    c = np.asarray(center_xy, np.float64).reshape(-1, 2)
    p = np.zeros((len(T), 3))
    p[:, :2] = np.broadcast_to(c, (len(T), 2))
    q = np.einsum("kji,kj->ki", T[:, :3, :3], p - T[:, :3, 3])
    return q[:, [0, 2]]
