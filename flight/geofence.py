"""Geofence: inclusion/exclusion polygons and circles in the world frame, plus a maximum altitude.

Semantics follow PX4's ``Geofence::isInsidePolygonOrCircle``: a point is allowed when it lies
inside at least one inclusion area (if any inclusion area exists) and outside every exclusion
area, and (if set) no higher than ``max_altitude_m`` above home (world z). Points exactly on a
polygon's edge count as inside (the fence is a closed set), so a waypoint placed on the fence
line by a planner is not rejected by rounding.

Coordinates are world metres (x east, y north) relative to the home the fence was expressed
in; a ``.plan`` file's ``geoFence`` section (lat/lon vertices, QGC format version 2) converts
through :class:`flight.frames.GeodeticHome`. QGC files carry no altitude limit (PX4 keeps it in
the parameter ``GF_MAX_VER_DIST``); PathFinder reads an optional ``maxAltitude`` key (metres
above home) in the ``geoFence`` section and otherwise takes the limit from the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flight.frames import GeodeticHome

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Polygon:
    """A simple polygon (N x 2 world x, y vertices, N >= 3, not closed), inclusion or not."""

    vertices: F64
    inclusion: bool = True

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError(f"a polygon needs at least 3 (x, y) vertices, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("polygon vertices must be finite")
        if len(v) > 3 and np.allclose(v[0], v[-1]):
            v = v[:-1]  # accept an explicitly closed ring
        if abs(_signed_area(v)) < 1e-9:
            raise ValueError("polygon has zero area")
        object.__setattr__(self, "vertices", v)

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Which of the points (..., 2) lie inside or on the boundary."""
        return _in_polygon(np.asarray(xy, dtype=float), self.vertices)


@dataclass(frozen=True)
class Circle:
    """A circle in the world x, y plane, inclusion or not."""

    center: F64
    radius_m: float
    inclusion: bool = True

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float).reshape(2)
        if not np.all(np.isfinite(c)) or not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"circle needs a finite centre and a positive radius, "
                             f"got {c}, {self.radius_m}")
        object.__setattr__(self, "center", c)

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Which of the points (..., 2) lie inside or on the circle."""
        d = np.asarray(xy, dtype=float) - self.center
        return np.einsum("...i,...i->...", d, d) <= self.radius_m ** 2 * (1 + 1e-12)


@dataclass(frozen=True)
class Geofence:
    """The areas a vehicle may fly in, and the highest it may fly (m above home)."""

    polygons: tuple[Polygon, ...] = ()
    circles: tuple[Circle, ...] = ()
    max_altitude_m: float | None = None
    areas: tuple = field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        if self.max_altitude_m is not None and not (
                math.isfinite(self.max_altitude_m) and self.max_altitude_m > 0):
            raise ValueError(f"max altitude must be positive and finite, got {self.max_altitude_m}")
        object.__setattr__(self, "polygons", tuple(self.polygons))
        object.__setattr__(self, "circles", tuple(self.circles))
        object.__setattr__(self, "areas", self.polygons + self.circles)

    @property
    def empty(self) -> bool:
        """True if the fence constrains nothing."""
        return not self.areas and self.max_altitude_m is None

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Which world points (..., 3) (or (..., 2), ignoring altitude) the fence allows."""
        p = np.asarray(points, dtype=float)
        xy = p[..., :2]
        ok = np.ones(p.shape[:-1], dtype=bool)
        inclusions = [a for a in self.areas if a.inclusion]
        if inclusions:
            inside_any = np.zeros_like(ok)
            for area in inclusions:
                inside_any |= area.contains(xy)
            ok &= inside_any
        for area in self.areas:
            if not area.inclusion:
                # The exclusion's boundary itself stays allowed (closed inclusion, open exclusion).
                ok &= ~(area.contains(xy) & ~_on_boundary(area, xy))
        if self.max_altitude_m is not None and p.shape[-1] == 3:
            ok &= p[..., 2] <= self.max_altitude_m
        return ok & np.all(np.isfinite(p), axis=-1)

    def violation(self, point: ArrayLike) -> str | None:
        """Why the world point (3,) breaks the fence, or ``None`` if it is allowed."""
        p = np.asarray(point, dtype=float).reshape(-1)
        if not np.all(np.isfinite(p)):
            return f"position {p.tolist()} is not finite"
        if self.max_altitude_m is not None and len(p) == 3 and p[2] > self.max_altitude_m:
            return f"altitude {p[2]:.2f} m is above the geofence maximum {self.max_altitude_m:g} m"
        xy = p[:2]
        inclusions = [a for a in self.areas if a.inclusion]
        if inclusions and not any(bool(a.contains(xy)) for a in inclusions):
            return f"position ({xy[0]:.2f}, {xy[1]:.2f}) m is outside every inclusion area"
        for i, area in enumerate(self.areas):
            if not area.inclusion and bool(area.contains(xy)) and not bool(_on_boundary(area, xy)):
                return f"position ({xy[0]:.2f}, {xy[1]:.2f}) m is inside exclusion area {i}"
        return None

    def rebased(self, old_home: GeodeticHome, new_home: GeodeticHome) -> Geofence:
        """The same fence on the ground, expressed relative to ``new_home``."""
        def move(xy: F64) -> F64:
            out = []
            for x, y in np.atleast_2d(xy):
                lat, lon, _ = old_home.geodetic_from_world([x, y, 0.0])
                out.append(new_home.world_from_geodetic(lat, lon, new_home.alt_m)[:2])
            return np.array(out)

        dz = old_home.alt_m - new_home.alt_m
        return Geofence(
            polygons=tuple(Polygon(move(p.vertices), p.inclusion) for p in self.polygons),
            circles=tuple(Circle(move(c.center)[0], c.radius_m, c.inclusion)
                          for c in self.circles),
            max_altitude_m=None if self.max_altitude_m is None else self.max_altitude_m + dz,
        )

    # ------------------------------------------------------------------ QGC .plan geoFence
    @classmethod
    def from_plan(cls, section: dict[str, Any], home: GeodeticHome,
                  max_altitude_m: float | None = None) -> Geofence:
        """Build from a QGC ``.plan`` ``geoFence`` section; raises ``KeyError``, ``TypeError``
        or ``ValueError`` with a dotted location (e.g. ``polygons[0].polygon[2]``)."""
        if not isinstance(section, dict):
            raise TypeError(f"expected an object with 'polygons' and 'circles', got {section!r}")
        for key in ("polygons", "circles"):
            if not isinstance(section.get(key) or [], list):
                raise TypeError(f"{key}: expected a list, got {section[key]!r}")
        polygons, circles = [], []
        for i, entry in enumerate(section.get("polygons", []) or []):
            loc = f"polygons[{i}]"
            verts = _require(entry, "polygon", loc)
            if not isinstance(verts, list):
                raise TypeError(f"{loc}.polygon: expected a list of [lat, lon]")
            xy = [_latlon_to_xy(v, home, f"{loc}.polygon[{j}]") for j, v in enumerate(verts)]
            try:
                polygons.append(Polygon(np.array(xy).reshape(-1, 2),
                                        bool(entry.get("inclusion", True))))
            except ValueError as err:
                raise ValueError(f"{loc}: {err}") from None
        for i, entry in enumerate(section.get("circles", []) or []):
            loc = f"circles[{i}]"
            circ = _require(entry, "circle", loc)
            centre = _latlon_to_xy(_require(circ, "center", f"{loc}.circle"), home,
                                   f"{loc}.circle.center")
            radius = _number(_require(circ, "radius", f"{loc}.circle"), f"{loc}.circle.radius")
            try:
                circles.append(Circle(np.array(centre), radius, bool(entry.get("inclusion", True))))
            except ValueError as err:
                raise ValueError(f"{loc}: {err}") from None
        if "maxAltitude" in section and section["maxAltitude"] is not None:
            max_altitude_m = _number(section["maxAltitude"], "maxAltitude")
        try:
            return cls(tuple(polygons), tuple(circles), max_altitude_m)
        except ValueError as err:
            raise ValueError(f"maxAltitude: {err}") from None

    def to_plan(self, home: GeodeticHome) -> dict[str, Any]:
        """The QGC ``.plan`` ``geoFence`` section (version 2) of this fence."""
        def latlon(xy: ArrayLike) -> list[float]:
            lat, lon, _ = home.geodetic_from_world([float(xy[0]), float(xy[1]), 0.0])
            return [lat, lon]

        out: dict[str, Any] = {
            "circles": [{"circle": {"center": latlon(c.center), "radius": c.radius_m},
                         "inclusion": c.inclusion, "version": 1} for c in self.circles],
            "polygons": [{"inclusion": p.inclusion, "polygon": [latlon(v) for v in p.vertices],
                          "version": 1} for p in self.polygons],
            "version": 2,
        }
        if self.max_altitude_m is not None:
            out["maxAltitude"] = self.max_altitude_m
        return out


def _require(d: Any, key: str, loc: str) -> Any:
    if not isinstance(d, dict):
        raise TypeError(f"{loc}: expected an object")
    if key not in d:
        raise KeyError(f"{loc}.{key}: missing field")
    return d[key]


def _number(x: Any, loc: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"{loc}: expected a number, got {x!r}")
    if not math.isfinite(x):
        raise ValueError(f"{loc}: must be finite, got {x}")
    return float(x)


def _latlon_to_xy(v: Any, home: GeodeticHome, loc: str) -> list[float]:
    if not isinstance(v, (list, tuple)) or len(v) < 2:
        raise ValueError(f"{loc}: expected [lat, lon]")
    lat, lon = _number(v[0], f"{loc}[0]"), _number(v[1], f"{loc}[1]")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{loc}: latitude/longitude out of range: {lat}, {lon}")
    return home.world_from_geodetic(lat, lon, home.alt_m)[:2].tolist()


def _signed_area(v: F64) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _in_polygon(p: F64, v: F64) -> NDArray[np.bool_]:
    # Hand-written even-odd crossing test, vectorised over points and edges: it is a dozen
    # lines, exact on the boundary (which we define as inside), and avoids pulling a plotting
    # or GIS library into the flight stack for one predicate.
    shape = p.shape[:-1]
    q = p.reshape(-1, 1, 2)
    a, b = v[None, :, :], np.roll(v, -1, axis=0)[None, :, :]
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    qx, qy = q[..., 0], q[..., 1]
    straddle = (ay > qy) != (by > qy)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = ax + (qy - ay) * (bx - ax) / (by - ay)
    crossings = np.sum(straddle & (qx < x_cross), axis=1)
    inside = (crossings % 2) == 1
    return (inside | _on_segments(q, a, b)).reshape(shape)


def _on_segments(q: F64, a: F64, b: F64, tol: float = 1e-9) -> NDArray[np.bool_]:
    ab, aq = b - a, q - a
    cross = ab[..., 0] * aq[..., 1] - ab[..., 1] * aq[..., 0]
    dot = np.einsum("...i,...i->...", aq, ab)
    len2 = np.einsum("...i,...i->...", ab, ab)
    on = (np.abs(cross) <= tol * np.sqrt(len2)) & (dot >= -tol) & (dot <= len2 + tol)
    return np.any(on, axis=1)


def _on_boundary(area: Polygon | Circle, xy: F64) -> NDArray[np.bool_]:
    xy = np.asarray(xy, dtype=float)
    if isinstance(area, Circle):
        r = np.linalg.norm(xy - area.center, axis=-1)
        return np.abs(r - area.radius_m) <= 1e-9 * max(1.0, area.radius_m)
    v = area.vertices
    q = xy.reshape(-1, 1, 2)
    return _on_segments(q, v[None], np.roll(v, -1, axis=0)[None]).reshape(xy.shape[:-1])
