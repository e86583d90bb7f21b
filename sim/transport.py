"""NLOS light transport: the empty room's radiance and the hidden person's effect on it.

Units as in sim/scene.py: radiance L in W m^-2 sr^-1, irradiance H and radiosity B in W m^-2,
per linear RGB channel; a Lambertian surface of albedo rho under irradiance H has
``L = rho H / pi`` (+ its emission).

Once per scene (``LightTransport(scene, options)``):
1. the static radiosity of the empty room (sim/radiosity.py): patches of ``patch_size``,
   form factors with visibility (light passes between spaces only through the openings),
   exact reciprocity, a direct solve (energy conserving);
2. the background radiance textures: a final gather of the patches' radiosity at each
   surface's sample points (relay walls every ``relay_sample`` m, other surfaces at their
   texels, ``other_texel`` m), bilinearly upsampled to the texels and multiplied by the
   texel's albedo (texture included); lights add their emission;
3. everything the per-frame perturbation needs that does not depend on the person:
   - a radiance field of the hidden space: on a grid every ``field_spacing`` m, an
     octahedral map (``map_size``^2 directions) of the background radiance arriving there,
     without the small lights' emission (those are handled analytically, see below), and
     each light's visible fraction (3 x 3 points on the light);
   - visibility tables: from every receiver (the relay walls' direct-term samples every
     ``relay_direct`` m, the perturbation patches that see the hidden space) to every grid
     point, one segment test each (uint8);
   - the resolvent ``(I - F rho)^-1`` of the perturbation patches restricted to the columns
     that can see the hidden space, and its composition with the occluded form factors from
     the relay walls' indirect points (every ``relay_indirect`` m) to the patches;
   - sparse bilinear upsampling matrices from each sample grid to the texels.

Per frame (``radiance(person)``), first order in the person's solid angle:
a. the body's capsules are cut into elements (at most ``element_length`` long); each element
   takes its incident background field from the radiance field (trilinear blend of the
   eight surrounding grid maps, grid points inside furniture left out) and each small light
   (area <= ``light_max_area``) as a delta of its exact solid angle, weighted by the light's
   visible fraction (from the field) and blocked by the person's other capsules (a segment
   test: the torso shadows the legs from an overhead panel);
b. each element's own outgoing radiance towards a direction v is that of a Lambertian
   cylinder (its side) and sphere (its share of the capsule's end caps) in that field, both
   exact up to second order: for the side ``L(v) = rho [a0^2 Q0 + a1^2/2 Q1(phi_v) +
   a2^2/2 Q2(phi_v)]`` with ``a_m`` the Fourier coefficients of the clamped cosine and
   ``Q_m`` the azimuthal moments of ``L_in |w_perp|`` about the element's axis; for the caps
   the Lambert-sphere phase kernel projected on Legendre orders 0-2. (A sphere model for a
   whole limb overestimates the side radiance under an overhead light by far: a vertical
   cylinder lit from straight above has dark sides.)
c. overlaps between body parts: per frame, the body is rasterised (``overlap_pixel`` m
   pixels) along ``overlap_map``^2 octahedral directions with a depth test, giving each
   element's visible fraction of its projected area per viewing direction; the direct term
   weights each element by it, so that the two torso capsules, the arms in front of the
   torso and the legs behind each other do not hide (or show) the background twice;
d. each receiver that sees an element gains ``dH = A_vis cos / d^2 (L_p - L_bg)``
   (A_vis: visible projected area towards the receiver; for nearby patches the
   cosine-weighted solid angle is averaged exactly over the patch) with visibility from the
   tables (trilinear in the element's position; exact segment tests in the reference
   model); L_bg is looked up in the element's map along the receiver's line of sight. The
   lights behind an element are occluded exactly in solid angle: the overlap of the two
   angular disks (element, light) seen from the receiver times the light's radiance and the
   receiver's cosine. On the perturbation patches the lights' shadows are splatted instead,
   energy-exact: the power an element intercepts from each light (visible projected area x
   the light's irradiance) is removed where the ray from the light through the element
   lands;
e. the patches' perturbation propagates through the room: ``dH = (I - F rho)^-1 dH_direct``
   (full global illumination; ``perturbation_bounces = k`` truncates it to k indirect
   bounces) - the person is an absorber and a reflector of the room's radiosity, so their
   shadow on the room darkens what each relay texel sees;
f. relay walls in view: ``dH(x) = dH_direct(x) + sum_j G(x, j) rho_j dH_j`` (G: occluded
   form factors from the texel to patch j, at the indirect grid); other surfaces (and relay
   walls not in view) take their patches' ``dH``; all bilinearly upsampled to the texels:
   ``L = L_bg + rho dH / pi``.

Cache. Steps 1-3 depend only on the scene and the options and take ~30 s for the default
scene (13 s on a quiet machine), so their slow arrays (``CACHED``: the radiosity, the
gathered background irradiance, the perturbation's form factors, support, resolvent and
gather operators, the radiance field and the visibility tables) are kept in a persistent
cache: one ``.npz`` per scene (numpy arrays plus a JSON header; read with
``allow_pickle=False``, never pickle), named by :func:`cache_key`, a SHA-256 of the scene as
built (every rect's geometry, albedo, texture, emission and flags; the spaces, openings and
ambient light), the options (the cache's own left out), ``CACHE_FORMAT`` and the source of
sim/transport.py, sim/radiosity.py and sim/raycast.py (any change of the code that computes
them misses by itself). The directory is ``options.cache_dir``, else
``$PATHFINDER_CACHE/transport``, else ``~/.cache/pathfinder/transport``;
``PATHFINDER_CACHE=off`` or ``cache = false`` switches it off. Entries are written to a
temporary file and renamed (atomic; concurrent builders of one scene are harmless); an entry
that cannot be read, is truncated, or carries another key is rebuilt with a warning, never
trusted. A hit runs the same code as a build with those arrays handed in, so the radiance is
bit-identical (tests/sim/test_transport_cache.py); the rest of the set-up (patches, layout,
lights, upsampling) is rebuilt from the scene (~0.7 s for the default scene, 28 MB entry).
The cache never evicts: delete the directory to reclaim the space.

Fast and reference models. ``radiance(person, reference=True)`` evaluates the same physics
without the precomputed shortcuts: the direct term at every relay sample (``relay_sample``
m), visibility and the elements' maps by ray casting, the lights' visibility by rays. The
transport benchmark reports the fast model's error against it.

Self-occlusion. In each element's incident field, the directions in which a ray from the
element's side point facing that direction meets another body part show the body's mean
radiance instead of the room (a segment-capsule test per map direction, bounding cones
first); a light is shadowed for an element when the segment from that side point to the
light's centre meets another part.

Accuracy notes. Other (non-relay) surfaces show the person's effect at patch resolution
(``perturbation_patch_size``). Light bouncing twice off the person is dropped (second order).
A person outside the hidden space (in the passage or the camera space) takes the reference
path (ray casting everywhere), which is slower.

Measured against Mitsuba 3 (scripts/check_pathtracer.py, full GI, common random numbers,
49152 spp; its docstring has the table): in the corridor-and-room scene (walls 0.6, a panel
in each space) the difference images agree to within the path tracer's own noise:
correlation 0.957 / 0.979 (noise ceiling 0.961 / 0.984), norm ratio 0.90 / 1.07, mid-room /
just behind the doorway. Per frame (``pathfinder bench transport``, default scene, every relay
wall): ~10 ms of CPU time; the fast model is within ~5-15 % (L2 over the relay texels) of the
reference model, the largest differences on walls that see the person at grazing angles
through the opening.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numba as nb
import numpy as np
import pydantic
import scipy.sparse as sp
from numpy.typing import NDArray

from perception.config import Options
from sim import radiosity as rad
from sim.errors import ScenarioError
from sim.radiosity import _solid_angle_quad
from sim.raycast import (
    RectSet,
    _blocked_list_one,
    _blocked_one,
    closest_hit_among,
    closest_hit_serial,
    occluder_lists,
    refine_occluders,
)
from sim.scene import PersonPose, Scene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I32 = NDArray[np.int32]

log = logging.getLogger(__name__)
_STACK = 64


class TransportOptions(Options):
    """Resolution and accuracy of the light transport (lengths in metres)."""

    #: Texel size of relay walls' radiance textures.
    relay_texel: float = pydantic.Field(0.05, gt=0, le=2)
    #: Texel size of every other surface's radiance texture.
    other_texel: float = pydantic.Field(0.25, gt=0, le=5)
    #: Spacing of relay walls' sample points (background gather; the reference model's
    #: direct term).
    relay_sample: float = pydantic.Field(0.15, gt=0, le=2)
    #: Spacing of relay walls' samples of the person's direct effect (fast model).
    relay_direct: float = pydantic.Field(0.3, gt=0, le=2)
    #: Spacing of relay walls' gather points for the room's radiosity perturbation.
    relay_indirect: float = pydantic.Field(0.25, gt=0, le=5)
    #: Radiosity patch size (relay walls may use ``relay_patch_size``).
    patch_size: float = pydantic.Field(0.5, gt=0, le=10)
    relay_patch_size: float | None = pydantic.Field(None, gt=0, le=10)
    #: m x m quadrature points (and visibility rays) per patch pair of the form factors.
    quadrature: int = pydantic.Field(2, ge=1, le=8)
    #: g x g visibility rays per (point, patch) pair of the final gather; emitters use
    #: ``emitter_rays`` (sharper shadows of the lights).
    gather_rays: int = pydantic.Field(1, ge=1, le=8)
    emitter_rays: int = pydantic.Field(3, ge=1, le=8)
    #: g x g visibility rays per (relay indirect point, perturbation patch) pair: the coarse
    #: patches seen through a doorway are often partly visible.
    indirect_rays: int = pydantic.Field(3, ge=1, le=8)
    #: Static radiosity solver and its iteration cap (Jacobi only).
    radiosity: Literal["direct", "jacobi"] = "direct"
    radiosity_iterations: int = pydantic.Field(500, ge=1)
    #: Patch size of the person's perturbation of the room's radiosity (coarser than the
    #: static solve: it is smooth and its operators are read every frame). 0.5 m: at 1 m the
    #: non-relay pixels beside an opening (its jamb, the floor before it) missed the path
    #: tracer (correlation 0.887 in the default scene, person behind the doorway; 0.931 at
    #: 0.5 m, scripts/check_pathtracer.py), for 7 ms more per 256 x 256 frame (bench sim:
    #: 45 -> 34 fps on this machine).
    perturbation_patch_size: float = pydantic.Field(0.5, gt=0, le=10)
    #: Indirect bounces of the person's perturbation; None: all (exact resolvent).
    perturbation_bounces: int | None = pydantic.Field(None, ge=0, le=64)
    #: Longest element a body capsule is cut into.
    element_length: float = pydantic.Field(0.3, gt=0, le=5)
    #: Directions per side of each octahedral background map.
    map_size: int = pydantic.Field(16, ge=4, le=256)
    #: Grid spacing of the hidden space's radiance field and visibility tables.
    field_spacing: float = pydantic.Field(0.25, gt=0.02, le=2)
    #: Emitters up to this area (m^2) are lights handled analytically; larger ones (windows)
    #: stay in the background maps.
    light_max_area: float = pydantic.Field(1.0, ge=0)
    #: Directions per side of the octahedral tables of the body parts' mutual overlap, and
    #: the pixel size (m) of the rasterisation that measures it.
    overlap_map: int = pydantic.Field(6, ge=2, le=32)
    overlap_pixel: float = pydantic.Field(0.03, gt=0.002, le=0.2)
    #: Keep the person-independent precomputation in a persistent cache (see "Cache" in the
    #: module docstring); False: always build. Where it lives changes no result, so neither
    #: field is dumped (scenario digests, e.g. a data set's, stay as they were).
    cache: bool = pydantic.Field(True, exclude=True)
    #: Cache directory; None: ``$PATHFINDER_CACHE/transport`` or
    #: ``~/.cache/pathfinder/transport``.
    cache_dir: str | None = pydantic.Field(None, exclude=True)


@dataclass(frozen=True)
class TexelGrid:
    """A rect's radiance texture layout: texel (i, j) has its centre at wall coordinates
    ``a = (j + 0.5) * width / cols``, ``b = height - (i + 0.5) * height / rows`` (row 0 at
    the top, as ``Rect.texture``)."""

    rows: int
    cols: int
    width: float
    height: float

    @property
    def texel(self) -> tuple[float, float]:
        """Texel size (along u, along v) in metres."""
        return self.width / self.cols, self.height / self.rows

    def centres(self) -> tuple[F64, F64]:
        """Wall coordinates (a, b) of the texel centres, each (rows, cols)."""
        w, h = self.width, self.height
        a = (np.arange(self.cols) + 0.5) * (w / self.cols)
        b = h - (np.arange(self.rows) + 0.5) * (h / self.rows)
        return (np.broadcast_to(a[None, :], (self.rows, self.cols)),
                np.broadcast_to(b[:, None], (self.rows, self.cols)))


@dataclass(frozen=True)
class Elements:
    """The person for transport: capsule pieces with centre, unit axis (and two unit vectors
    e1, e2 completing it to a frame), length, radius, the share of their capsule's end caps
    and the capsule they belong to."""

    centre: F64
    axis: F64
    length: F64
    radius: F64
    cap: F64  # share of the capsule's end caps (pi r^2 total) carried by the element
    albedo: F64
    capsule: I32
    e1: F64
    e2: F64

    def __len__(self) -> int:
        return len(self.centre)

    def projected_area(self, direction: F64) -> F64:
        """Projected area (m^2) of each element seen along unit ``direction`` (E, 3)."""
        c = np.abs(np.sum(self.axis * direction, axis=-1)).clip(0, 1)
        return (2 * self.radius * self.length * np.sqrt(1 - c * c)
                + np.pi * self.radius ** 2 * self.cap)

    @property
    def surface_area(self) -> F64:
        """Surface area (m^2) of each element: its cylinder side plus its share of the caps."""
        return 2 * np.pi * self.radius * self.length + 4 * np.pi * self.radius ** 2 * self.cap


def _frame(axis: F64) -> tuple[F64, F64]:
    """Two unit vectors completing each unit axis (E, 3) to a right-handed frame."""
    helper = np.where(np.abs(axis[:, :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(axis, e1)


def person_elements(person: PersonPose, element_length: float) -> Elements:
    """Cut the person's capsules into elements of at most ``element_length``."""
    cs, ax, ln, rd, cp, ci = [], [], [], [], [], []
    for c, part in enumerate(person.parts):
        a, b = np.asarray(part.a, float), np.asarray(part.b, float)
        seg = b - a
        length = float(np.linalg.norm(seg))
        n = max(1, int(np.ceil(length / element_length - 1e-9)))
        axis = seg / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
        for k in range(n):
            cs.append(a + (k + 0.5) / n * seg)
            ax.append(axis)
            ln.append(length / n)
            rd.append(float(part.radius))
            cp.append(1.0 / n)
            ci.append(c)
    if not cs:
        raise ValueError("the person has no body parts")
    axis = np.array(ax)
    e1, e2 = _frame(axis)
    return Elements(np.array(cs), axis, np.array(ln), np.array(rd), np.array(cp),
                    np.asarray(person.albedo, dtype=float), np.array(ci, np.int32), e1, e2)


def capsule_arrays(person: PersonPose, el: Elements) -> tuple[F64, F64, F64, I32, I32]:
    """The person's capsules as arrays: ends a, b (C, 3), radii (C,), and per capsule the
    index of its first element and its number of elements."""
    a = np.array([np.asarray(p.a, float) for p in person.parts])
    b = np.array([np.asarray(p.b, float) for p in person.parts])
    r = np.array([float(p.radius) for p in person.parts])
    count = np.bincount(el.capsule, minlength=len(a)).astype(np.int32)
    first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int32)
    return a, b, r, first, count
# --- octahedral direction maps -----------------------------------------------------------

def octahedral_decode(uv: F64) -> F64:
    """Unit directions of octahedral map coordinates uv in [0, 1]^2, (..., 2) -> (..., 3)."""
    p = 2.0 * np.asarray(uv, float) - 1.0
    x, y = p[..., 0], p[..., 1]
    z = 1.0 - np.abs(x) - np.abs(y)
    neg = z < 0
    x2 = np.where(neg, (1.0 - np.abs(y)) * np.sign(x), x)
    y2 = np.where(neg, (1.0 - np.abs(x)) * np.sign(y), y)
    d = np.stack([x2, y2, z], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@nb.njit(cache=True, inline="always")
def _oct_encode(dx, dy, dz):
    s = abs(dx) + abs(dy) + abs(dz)
    x, y, z = dx / s, dy / s, dz / s
    if z < 0:
        sx = 1.0 if x >= 0 else -1.0
        sy = 1.0 if y >= 0 else -1.0
        x, y = (1.0 - abs(y)) * sx, (1.0 - abs(x)) * sy
    return 0.5 * (x + 1.0), 0.5 * (y + 1.0)


def octahedral_encode(d: F64) -> F64:
    """Octahedral map coordinates in [0, 1]^2 of unit directions (..., 3)."""
    d = np.asarray(d, float)
    s = np.abs(d).sum(axis=-1, keepdims=True)
    p = d / s
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    sx, sy = np.where(x >= 0, 1.0, -1.0), np.where(y >= 0, 1.0, -1.0)
    neg = z < 0
    u = np.where(neg, (1.0 - np.abs(y)) * sx, x)
    v = np.where(neg, (1.0 - np.abs(x)) * sy, y)
    return np.stack([(u + 1) / 2, (v + 1) / 2], axis=-1)


def octahedral_grid(n: int) -> tuple[F64, F64]:
    """Directions (n*n, 3) at the texel centres of an n x n octahedral map (row = v) and each
    texel's solid angle (sr, summing to 4 pi), measured by binning a fine Fibonacci sphere."""
    g = (np.arange(n) + 0.5) / n
    uv = np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1).reshape(-1, 2)
    dirs = octahedral_decode(uv)
    m = max(200_000, 400 * n * n)
    k = np.arange(m) + 0.5
    z = 1 - 2 * k / m
    phi = np.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z * z)
    fib = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    e = octahedral_encode(fib)
    col = np.minimum((e[:, 0] * n).astype(int), n - 1)
    row = np.minimum((e[:, 1] * n).astype(int), n - 1)
    counts = np.bincount(row * n + col, minlength=n * n)
    return dirs, 4 * np.pi * counts / m


@nb.njit(cache=True, inline="always")
def _map_lookup(maps, k, dx, dy, dz, c):
    """Bilinear value of channel c of element k's octahedral map in direction d."""
    n = maps.shape[1]
    u, v = _oct_encode(dx, dy, dz)
    fx = min(max(u * n - 0.5, 0.0), n - 1.0)
    fy = min(max(v * n - 0.5, 0.0), n - 1.0)
    x0 = min(int(fx), n - 1)
    y0 = min(int(fy), n - 1)
    x1 = min(x0 + 1, n - 1)
    y1 = min(y0 + 1, n - 1)
    wx = fx - x0
    wy = fy - y0
    return ((1 - wy) * ((1 - wx) * maps[k, y0, x0, c] + wx * maps[k, y0, x1, c])
            + wy * ((1 - wx) * maps[k, y1, x0, c] + wx * maps[k, y1, x1, c]))


@nb.njit(cache=True, inline="always")
def _map_lookup3(maps, k, dx, dy, dz):
    """Bilinear RGB value of element k's octahedral map in direction d."""
    n = maps.shape[1]
    u, v = _oct_encode(dx, dy, dz)
    fx = min(max(u * n - 0.5, 0.0), n - 1.0)
    fy = min(max(v * n - 0.5, 0.0), n - 1.0)
    x0 = min(int(fx), n - 1)
    y0 = min(int(fy), n - 1)
    x1 = min(x0 + 1, n - 1)
    y1 = min(y0 + 1, n - 1)
    wx = fx - x0
    wy = fy - y0
    w00, w01 = (1 - wy) * (1 - wx), (1 - wy) * wx
    w10, w11 = wy * (1 - wx), wy * wx
    return (w00 * maps[k, y0, x0, 0] + w01 * maps[k, y0, x1, 0] + w10 * maps[k, y1, x0, 0]
            + w11 * maps[k, y1, x1, 0],
            w00 * maps[k, y0, x0, 1] + w01 * maps[k, y0, x1, 1] + w10 * maps[k, y1, x0, 1]
            + w11 * maps[k, y1, x1, 1],
            w00 * maps[k, y0, x0, 2] + w01 * maps[k, y0, x1, 2] + w10 * maps[k, y1, x0, 2]
            + w11 * maps[k, y1, x1, 2])


def _legendre_kernel() -> F64:
    """Legendre coefficients k_0..k_2 of the Lambert-sphere phase kernel
    K(cos a) = 2/(3 pi) (sin a + (pi - a) cos a), so that a Lambertian sphere of albedo rho in
    an incident field L_in shows the disk-averaged radiance
    rho/pi * sum_l k_l int L_in(w) P_l(w . v) dw towards v."""
    c = np.linspace(-1, 1, 200001)
    a = np.arccos(c)
    K = 2 / (3 * np.pi) * (np.sin(a) + (np.pi - a) * c)
    P = [np.ones_like(c), c, 0.5 * (3 * c * c - 1)]
    return np.array([(2 * ll + 1) / 2 * np.trapezoid(K * P[ll], c) for ll in range(3)])


LAMBERT_SPHERE_KERNEL = _legendre_kernel()




#: Fourier coefficients a_0..a_2 of the clamped cosine max(cos phi, 0).
CLAMPED_COSINE = np.array([1 / np.pi, 0.5, 2 / (3 * np.pi)])


@nb.njit(cache=True)
def _moments_kernel(W, D, e1, e2):
    """Moments of the incident fields W (E, K, 3) over directions D (E, K, 3): order 0-2
    about the origin (M0 (E, 3), M1 (E, 3, 3), M2 (E, 9, 3)) and the azimuthal ones about
    each element's axis, Q (E, 5, 3) of |w_perp|, x, y, (x^2 - y^2)/|w_perp|, 2xy/|w_perp|
    (x, y: components along e1, e2)."""
    E, K = W.shape[0], W.shape[1]
    M0 = np.zeros((E, 3))
    M1 = np.zeros((E, 3, 3))
    M2 = np.zeros((E, 9, 3))
    Q = np.zeros((E, 5, 3))
    for e in range(E):
        for k in range(K):
            w0, w1, w2 = W[e, k, 0], W[e, k, 1], W[e, k, 2]
            if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
                continue
            d = D[e, k]
            x = d[0] * e1[e, 0] + d[1] * e1[e, 1] + d[2] * e1[e, 2]
            y = d[0] * e2[e, 0] + d[1] * e2[e, 1] + d[2] * e2[e, 2]
            rp = np.sqrt(x * x + y * y)
            inv = 1.0 / rp if rp > 1e-9 else 0.0
            q = (rp, x, y, (x * x - y * y) * inv, 2 * x * y * inv)
            for c in range(3):
                w = W[e, k, c]
                M0[e, c] += w
                for i in range(3):
                    M1[e, i, c] += d[i] * w
                    for j in range(3):
                        M2[e, 3 * i + j, c] += d[i] * d[j] * w
                for m in range(5):
                    Q[e, m, c] += q[m] * w
    return M0, M1, M2, Q


def radiance_coefficients(W: F64, D: F64, el: Elements) -> tuple[F64, F64]:
    """The elements' outgoing-radiance coefficients from their incident fields.

    ``W`` (E, K, 3): radiance times solid angle arriving from directions ``D`` (E, K, 3) (the
    map's texels and the lights as deltas). Returns the caps' sphere coefficients (E, 13, 3),
    radiance towards unit v = ``c0 + c[1:4] . v + v^T c[4:13] v``, and the side's cylinder
    coefficients (E, 5, 3), radiance towards v of azimuth phi about the axis (from e1 towards
    e2) = ``s0 + s1 cos phi + s2 sin phi + s3 cos 2phi + s4 sin 2phi``."""
    E = len(W)
    rho = np.asarray(el.albedo, float)[None, :]
    k0, k1, k2 = LAMBERT_SPHERE_KERNEL
    M0, M1, M2, Q = _moments_kernel(np.ascontiguousarray(W, float),
                                    np.ascontiguousarray(D, float), el.e1, el.e2)
    s = rho / np.pi
    sph = np.empty((E, 13, 3))
    sph[:, 0] = s * (k0 - 0.5 * k2) * M0
    sph[:, 1:4] = s[:, None] * k1 * M1
    sph[:, 4:13] = s[:, None] * 1.5 * k2 * M2
    a0, a1, a2 = CLAMPED_COSINE
    scale = np.array([a0 * a0, 0.5 * a1 * a1, 0.5 * a1 * a1, 0.5 * a2 * a2, 0.5 * a2 * a2])
    side = Q * scale[None, :, None] * rho[:, None, :]               # (E, 5, 3)
    return sph, side


def mean_radiance(W: F64, D: F64, el: Elements) -> F64:
    """Each element's outgoing radiance averaged over its surface and all directions (E, 3):
    rho/pi times its mean irradiance (side: ``Q0 / pi``; caps: ``M0 / 4``)."""
    M0, _, _, Q = _moments_kernel(np.ascontiguousarray(W, float),
                                  np.ascontiguousarray(D, float), el.e1, el.e2)
    a_side = 2 * np.pi * el.radius * el.length
    a_caps = 4 * np.pi * el.radius ** 2 * el.cap
    H = (a_side[:, None] * Q[:, 0] / np.pi + a_caps[:, None] * M0 / 4) / (a_side + a_caps)[:, None]
    return np.asarray(el.albedo, float)[None, :] / np.pi * H


# --- per-frame kernels ----------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _oct_lookup1(tab, k, dx, dy, dz):
    """Bilinear value of element k's scalar octahedral table (E, n, n) in direction d."""
    n = tab.shape[1]
    u, v = _oct_encode(dx, dy, dz)
    fx = min(max(u * n - 0.5, 0.0), n - 1.0)
    fy = min(max(v * n - 0.5, 0.0), n - 1.0)
    x0 = min(int(fx), n - 1)
    y0 = min(int(fy), n - 1)
    x1 = min(x0 + 1, n - 1)
    y1 = min(y0 + 1, n - 1)
    wx = fx - x0
    wy = fy - y0
    return ((1 - wy) * ((1 - wx) * tab[k, y0, x0] + wx * tab[k, y0, x1])
            + wy * ((1 - wx) * tab[k, y1, x0] + wx * tab[k, y1, x1]))


@nb.njit(cache=True)
def _visible_fraction_kernel(ca, cb, cr, first, count, E, dirs, pix):
    """Per element (E, Q): the visible fraction of its projected area seen along each unit
    direction ``dirs`` (Q, 3) (the viewer looks along +d), from a z-buffered rasterisation of
    the capsules with square pixels of ``pix`` metres."""
    Q = dirs.shape[0]
    C = ca.shape[0]
    out = np.ones((E, Q))
    au = np.empty(C)
    av = np.empty(C)
    bu = np.empty(C)
    bv = np.empty(C)
    az = np.empty(C)
    bz = np.empty(C)
    own = np.zeros(E)
    seen = np.zeros(E)
    for q in range(Q):
        dx, dy, dz = dirs[q, 0], dirs[q, 1], dirs[q, 2]
        if abs(dx) < 0.9:
            hx, hy, hz = 1.0, 0.0, 0.0
        else:
            hx, hy, hz = 0.0, 1.0, 0.0
        # b1 = d x h, b2 = d x b1
        b1x, b1y, b1z = dy * hz - dz * hy, dz * hx - dx * hz, dx * hy - dy * hx
        nb1 = np.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
        b1x, b1y, b1z = b1x / nb1, b1y / nb1, b1z / nb1
        b2x, b2y, b2z = dy * b1z - dz * b1y, dz * b1x - dx * b1z, dx * b1y - dy * b1x
        umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
        for c in range(C):
            au[c] = ca[c, 0] * b1x + ca[c, 1] * b1y + ca[c, 2] * b1z
            av[c] = ca[c, 0] * b2x + ca[c, 1] * b2y + ca[c, 2] * b2z
            bu[c] = cb[c, 0] * b1x + cb[c, 1] * b1y + cb[c, 2] * b1z
            bv[c] = cb[c, 0] * b2x + cb[c, 1] * b2y + cb[c, 2] * b2z
            az[c] = ca[c, 0] * dx + ca[c, 1] * dy + ca[c, 2] * dz
            bz[c] = cb[c, 0] * dx + cb[c, 1] * dy + cb[c, 2] * dz
            umin = min(umin, min(au[c], bu[c]) - cr[c])
            umax = max(umax, max(au[c], bu[c]) + cr[c])
            vmin = min(vmin, min(av[c], bv[c]) - cr[c])
            vmax = max(vmax, max(av[c], bv[c]) + cr[c])
        nu = int((umax - umin) / pix) + 1
        nv = int((vmax - vmin) / pix) + 1
        zbuf = np.full((nv, nu), np.inf)
        ibuf = np.full((nv, nu), -1, np.int32)
        own[:] = 0.0
        for c in range(C):
            r = cr[c]
            su, sv = bu[c] - au[c], bv[c] - av[c]
            L2 = su * su + sv * sv
            i0 = max(0, int((min(au[c], bu[c]) - r - umin) / pix))
            i1 = min(nu - 1, int((max(au[c], bu[c]) + r - umin) / pix))
            j0 = max(0, int((min(av[c], bv[c]) - r - vmin) / pix))
            j1 = min(nv - 1, int((max(av[c], bv[c]) + r - vmin) / pix))
            for j in range(j0, j1 + 1):
                pv = vmin + (j + 0.5) * pix
                for i in range(i0, i1 + 1):
                    pu = umin + (i + 0.5) * pix
                    t = 0.0
                    if L2 > 1e-16:
                        t = min(max(((pu - au[c]) * su + (pv - av[c]) * sv) / L2, 0.0), 1.0)
                    ex = pu - au[c] - t * su
                    ey = pv - av[c] - t * sv
                    e2 = ex * ex + ey * ey
                    if e2 >= r * r:
                        continue
                    piece = min(int(t * count[c]), count[c] - 1)
                    k = first[c] + piece
                    own[k] += 1.0
                    z = az[c] + t * (bz[c] - az[c]) - np.sqrt(r * r - e2)
                    if z < zbuf[j, i]:
                        zbuf[j, i] = z
                        ibuf[j, i] = k
        seen[:] = 0.0
        for j in range(nv):
            for i in range(nu):
                if ibuf[j, i] >= 0:
                    seen[ibuf[j, i]] += 1.0
        for k in range(E):
            if own[k] > 0:
                out[k, q] = seen[k] / own[k]
    return out


@nb.njit(cache=True, inline="always")
def _segment_hits_capsule(px, py, pz, qx, qy, qz, ax, ay, az, bx, by, bz, r):
    """Whether the segment p-q passes within r of the segment a-b (closest points)."""
    d1x, d1y, d1z = qx - px, qy - py, qz - pz
    d2x, d2y, d2z = bx - ax, by - ay, bz - az
    rx, ry, rz = px - ax, py - ay, pz - az
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    c = d1x * rx + d1y * ry + d1z * rz
    b = d1x * d2x + d1y * d2y + d1z * d2z
    den = a * e - b * b
    s = 0.0
    if den > 1e-14:
        s = min(max((b * f - c * e) / den, 0.0), 1.0)
    t = (b * s + f) / e if e > 1e-14 else 0.0
    if t < 0.0:
        t = 0.0
        s = min(max(-c / a, 0.0), 1.0) if a > 1e-14 else 0.0
    elif t > 1.0:
        t = 1.0
        s = min(max((b - c) / a, 0.0), 1.0) if a > 1e-14 else 0.0
    wx = rx + s * d1x - t * d2x
    wy = ry + s * d1y - t * d2y
    wz = rz + s * d1z - t * d2z
    return wx * wx + wy * wy + wz * wz < r * r


@nb.njit(cache=True, inline="always")
def _surface_origin(cx, cy, cz, ax, ay, az, r, dx, dy, dz):
    """The point of an element's side (axis a, radius r, centre c) whose normal faces d,
    pushed just outside it (on the axis' extension for d along the axis)."""
    t = dx * ax + dy * ay + dz * az
    px, py, pz = dx - t * ax, dy - t * ay, dz - t * az
    pn = np.sqrt(px * px + py * py + pz * pz)
    if pn > 1e-6:
        s = 1.001 * r / pn
        return cx + s * px, cy + s * py, cz + s * pz
    return cx + 1.001 * r * dx, cy + 1.001 * r * dy, cz + 1.001 * r * dz


@nb.njit(cache=True)
def _body_blocks_kernel(p, axis, rad_, q, own, ca, cb, cr):
    """(E, L) whether the segment from element e's side point facing q[l] to q[l] is
    blocked by a capsule other than own[e] (the body's self-shadowing of the lights)."""
    E, L, C = p.shape[0], q.shape[0], ca.shape[0]
    out = np.zeros((E, L), np.bool_)
    for e in range(E):
        for m in range(L):
            dx, dy, dz = q[m, 0] - p[e, 0], q[m, 1] - p[e, 1], q[m, 2] - p[e, 2]
            dn = np.sqrt(dx * dx + dy * dy + dz * dz)
            ox, oy, oz = _surface_origin(p[e, 0], p[e, 1], p[e, 2], axis[e, 0], axis[e, 1],
                                         axis[e, 2], rad_[e], dx / dn, dy / dn, dz / dn)
            for c in range(C):
                if c == own[e]:
                    continue
                if _segment_hits_capsule(ox, oy, oz, q[m, 0], q[m, 1], q[m, 2],
                                         ca[c, 0], ca[c, 1], ca[c, 2], cb[c, 0], cb[c, 1],
                                         cb[c, 2], cr[c]):
                    out[e, m] = True
                    break
    return out


@nb.njit(cache=True)
def _body_mask_kernel(c, axis, rad_, own, dirs, ca, cb, cr, reach):
    """(E, K) the capsule (other than own[e]) that the ray along dirs[k] from the surface
    point of element e facing it (its side at radius rad_[e] from the axis) meets first
    tested within ``reach`` m, -1 where none; bounding cones first."""
    E, K, C = c.shape[0], dirs.shape[0], ca.shape[0]
    out = np.full((E, K), -1, np.int32)
    for e in range(E):
        for j in range(C):
            if j == own[e]:
                continue
            mx = 0.5 * (ca[j, 0] + cb[j, 0]) - c[e, 0]
            my = 0.5 * (ca[j, 1] + cb[j, 1]) - c[e, 1]
            mz = 0.5 * (ca[j, 2] + cb[j, 2]) - c[e, 2]
            hx, hy, hz = cb[j, 0] - ca[j, 0], cb[j, 1] - ca[j, 1], cb[j, 2] - ca[j, 2]
            R = 0.5 * np.sqrt(hx * hx + hy * hy + hz * hz) + cr[j]
            dm = np.sqrt(mx * mx + my * my + mz * mz)
            if dm <= R:
                cos_cone = -1.0  # inside the bounding sphere: test every direction
            else:
                cos_cone = np.sqrt(1.0 - (R / dm) ** 2)
            for k in range(K):
                if out[e, k] >= 0:
                    continue
                if dm > R and (dirs[k, 0] * mx + dirs[k, 1] * my + dirs[k, 2] * mz) < \
                        cos_cone * dm:
                    continue
                ox, oy, oz = _surface_origin(c[e, 0], c[e, 1], c[e, 2], axis[e, 0],
                                             axis[e, 1], axis[e, 2], rad_[e], dirs[k, 0],
                                             dirs[k, 1], dirs[k, 2])
                if _segment_hits_capsule(ox, oy, oz, ox + reach * dirs[k, 0],
                                         oy + reach * dirs[k, 1], oz + reach * dirs[k, 2],
                                         ca[j, 0], ca[j, 1], ca[j, 2], cb[j, 0], cb[j, 1],
                                         cb[j, 2], cr[j]):
                    out[e, k] = j
    return out


@nb.njit(cache=True, inline="always")
def _lens_area(r1, r2, d):
    """Area of the intersection of two disks of radii r1, r2 with centres d apart."""
    if d >= r1 + r2:
        return 0.0
    lo = min(r1, r2)
    if d <= abs(r1 - r2):
        return np.pi * lo * lo
    c1 = min(max((d * d + r1 * r1 - r2 * r2) / (2 * d * r1), -1.0), 1.0)
    c2 = min(max((d * d + r2 * r2 - r1 * r1) / (2 * d * r2), -1.0), 1.0)
    k = (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)
    return r1 * r1 * np.arccos(c1) + r2 * r2 * np.arccos(c2) - 0.5 * np.sqrt(max(k, 0.0))


@nb.njit(cache=True, fastmath=True)
def _direct_kernel(x, n, quads, area, mode, vrow, vistab, cidx, cw, group, cand_ptr, cand,
                   ec, ea, ee1, ee2, el, er, ecap, maps, stab, side, sph, lc, ln, larea, lem,
                   lvis, overlap, origin, u, v, rnormal, size, nlo, nhi, left, right, start,
                   count, order):
    """Irradiance change (P, 3) at receivers from the person's elements: occlusion of the
    background behind each element (surfaces from its map; the lights by solid-angle overlap
    if ``overlap``) and the element's own radiance. ``quads`` (P, 4, 3) with ``area`` > 0
    average over a patch where it is near; area <= 0 takes the point. Visibility: ``mode``
    0: trilinear in the table row ``vistab[vrow[i]]`` at the element's grid corners
    (``cidx``, weights ``cw``); 1: a segment test against the candidate rects of group[i];
    2: the BVH."""
    # Serial: per frame, threads cost more than they give on two shared cores.
    P = x.shape[0]
    E = ec.shape[0]
    NL = lc.shape[0]
    out = np.zeros((P, 3))
    eps = 1e-5
    stack = np.empty(_STACK, np.int32)
    for i in range(P):
        px = x[i, 0] + eps * n[i, 0]
        py = x[i, 1] + eps * n[i, 1]
        pz = x[i, 2] + eps * n[i, 2]
        for k in range(E):
            dx = ec[k, 0] - px
            dy = ec[k, 1] - py
            dz = ec[k, 2] - pz
            d2 = dx * dx + dy * dy + dz * dz
            d = np.sqrt(d2)
            cos_r = (n[i, 0] * dx + n[i, 1] * dy + n[i, 2] * dz) / d
            if cos_r <= 0.0:
                continue
            if mode == 0:
                r = vrow[i]
                vis = 0.0
                for c in range(8):
                    vis += cw[k, c] * vistab[r, cidx[k, c]]
                if vis <= 0.0:
                    continue
            elif mode == 1:
                g = group[i]
                if _blocked_list_one(px, py, pz, ec[k, 0], ec[k, 1], ec[k, 2], 1e-6,
                                     cand[cand_ptr[g]:cand_ptr[g + 1]], origin, u, v,
                                     rnormal, size):
                    continue
                vis = 1.0
            else:
                if _blocked_one(px, py, pz, ec[k, 0], ec[k, 1], ec[k, 2], 1e-6, stack,
                                origin, u, v, rnormal, size, nlo, nhi, left, right, start,
                                count, order):
                    continue
                vis = 1.0
            wx, wy, wz = dx / d, dy / d, dz / d
            ca = min(abs(ea[k, 0] * wx + ea[k, 1] * wy + ea[k, 2] * wz), 1.0)
            a_side = 2 * er[k] * el[k] * np.sqrt(1 - ca * ca)
            a_cap = np.pi * er[k] ** 2 * ecap[k]
            a_vis = (a_side + a_cap) * _oct_lookup1(stab, k, wx, wy, wz)
            if a_vis <= 0.0:
                continue
            if area[i] > 0 and d2 < 4.0 * area[i]:
                geo = a_vis * _solid_angle_quad(ec[k], quads[i]) / area[i]
            else:
                geo = a_vis * cos_r / d2
            geo *= vis
            # The element's own radiance back towards the receiver (v = -w): side + caps.
            vx, vy, vz = -wx, -wy, -wz
            xe = vx * ee1[k, 0] + vy * ee1[k, 1] + vz * ee1[k, 2]
            ye = vx * ee2[k, 0] + vy * ee2[k, 1] + vz * ee2[k, 2]
            rp = np.sqrt(xe * xe + ye * ye)
            cp, spp = 0.0, 0.0
            if rp > 1e-9:
                cp, spp = xe / rp, ye / rp
            c2, s2 = cp * cp - spp * spp, 2 * cp * spp
            bg = _map_lookup3(maps, k, wx, wy, wz)
            ws = a_side / (a_side + a_cap)
            for c in range(3):
                ls = (side[k, 0, c] + side[k, 1, c] * cp + side[k, 2, c] * spp
                      + side[k, 3, c] * c2 + side[k, 4, c] * s2)
                lc_ = (sph[k, 0, c] + sph[k, 1, c] * vx + sph[k, 2, c] * vy
                       + sph[k, 3, c] * vz
                       + vx * (sph[k, 4, c] * vx + sph[k, 5, c] * vy + sph[k, 6, c] * vz)
                       + vy * (sph[k, 7, c] * vx + sph[k, 8, c] * vy + sph[k, 9, c] * vz)
                       + vz * (sph[k, 10, c] * vx + sph[k, 11, c] * vy
                               + sph[k, 12, c] * vz))
                lp = max(ws * ls + (1 - ws) * lc_, 0.0)
                out[i, c] += geo * (lp - bg[c])
            if not overlap:
                continue
            # Lights behind the element: the overlap of the two angular disks seen from x.
            ae = np.sqrt(a_vis / np.pi) / d
            for m in range(NL):
                if lvis[k, m] <= 0.0:
                    continue
                lx, ly, lz = lc[m, 0] - px, lc[m, 1] - py, lc[m, 2] - pz
                dl2 = lx * lx + ly * ly + lz * lz
                if dl2 <= d2:
                    continue
                dl = np.sqrt(dl2)
                lx, ly, lz = lx / dl, ly / dl, lz / dl
                # Cheap rejection first: 1 - cos(theta) > (ae + the light's largest angular
                # radius)^2 / 2 means the disks cannot overlap.
                reach = ae + np.sqrt(larea[m] / np.pi) / dl
                if 1.0 - (wx * lx + wy * ly + wz * lz) > 0.5 * reach * reach:
                    continue
                cos_l = -(lx * ln[m, 0] + ly * ln[m, 1] + lz * ln[m, 2])
                cos_x = n[i, 0] * lx + n[i, 1] * ly + n[i, 2] * lz
                if cos_l <= 0.0 or cos_x <= 0.0:
                    continue
                al = np.sqrt(larea[m] * cos_l / (np.pi * dl2))
                hx, hy, hz = wx - lx, wy - ly, wz - lz
                theta = 2 * np.arcsin(min(0.5 * np.sqrt(hx * hx + hy * hy + hz * hz), 1.0))
                if theta >= ae + al:
                    continue
                ov = _lens_area(ae, al, theta) * vis * lvis[k, m] * cos_x
                for c in range(3):
                    out[i, c] -= ov * lem[m, c]
    return out


# --- upsampling -----------------------------------------------------------------------------

def _linear_weights(n_src: int, n_dst: int) -> sp.csr_matrix:
    """(n_dst, n_src) linear interpolation between cell centres of two grids over one length,
    clamped at the ends."""
    x = (np.arange(n_dst) + 0.5) * (n_src / n_dst) - 0.5
    x = np.clip(x, 0.0, n_src - 1.0)
    i0 = np.minimum(np.floor(x).astype(int), n_src - 1)
    i1 = np.minimum(i0 + 1, n_src - 1)
    w = x - i0
    rows = np.repeat(np.arange(n_dst), 2)
    cols = np.stack([i0, i1], axis=1).ravel()
    vals = np.stack([1 - w, w], axis=1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_dst, n_src))


def bilinear_matrix(src: tuple[int, int], dst: tuple[int, int]) -> sp.csr_matrix:
    """Sparse (dst_rows*dst_cols, src_rows*src_cols) bilinear upsampling between two
    row-major cell grids on one rect (cell centres, clamped at the edges)."""
    return sp.kron(_linear_weights(src[0], dst[0]), _linear_weights(src[1], dst[1]),
                   format="csr")


# --- the transport ----------------------------------------------------------------------------


@nb.njit(cache=True, fastmath=True)
def _matvec3(A, lo, hi, xt):
    """``y[r, c] = sum_s A[c, lo + r, s] xt[c, s]`` (hi - lo, 3) for A (3, R, S) float32: one
    thread, no BLAS (threaded BLAS on small products costs more than it gives on a shared
    machine)."""
    S = A.shape[2]
    y = np.zeros((hi - lo, 3), np.float32)
    for c in range(3):
        xc = xt[c]
        for r in range(lo, hi):
            a = A[c, r]
            acc = np.float32(0.0)
            for k in range(S):
                acc += a[k] * xc[k]
            y[r - lo, c] = acc
    return y


@nb.njit(cache=True)
def _blend_rows(w, idx, table):
    """``out[e] = sum_c w[e, c] table[idx[e, c]]`` for a table (G, M) (one thread)."""
    E, C = idx.shape
    M = table.shape[1]
    out = np.zeros((E, M), table.dtype)
    for e in range(E):
        for c in range(C):
            wc = w[e, c]
            if wc == 0.0:
                continue
            row = idx[e, c]
            for m in range(M):
                out[e, m] += wc * table[row, m]
    return out


@nb.njit(cache=True)
def _solid_angles_serial(x, quads):
    """Solid angles (P, Q) of quads seen from points; serial (small per-frame batches)."""
    out = np.zeros((x.shape[0], quads.shape[0]))
    for i in range(x.shape[0]):
        for j in range(quads.shape[0]):
            out[i, j] = _solid_angle_quad(x[i], quads[j])
    return out


@nb.njit(cache=True)
def _bilinear_add(src, sr, sc, out, o0, dr, dc):
    """``out[o0 + i*dc + j] += `` the bilinear interpolation at texel (i, j) of a dr x dc
    grid of the sr x sc cell grid ``src`` (sr*sc, 3) over the same rect (cell centres,
    clamped at the edges; as ``bilinear_matrix``)."""
    J0 = np.empty(dc, np.int64)
    J1 = np.empty(dc, np.int64)
    WX = np.empty(dc)
    for j in range(dc):
        x = min(max((j + 0.5) * (sc / dc) - 0.5, 0.0), sc - 1.0)
        J0[j] = min(int(x), sc - 1)
        J1[j] = min(J0[j] + 1, sc - 1)
        WX[j] = x - J0[j]
    for i in range(dr):
        y = min(max((i + 0.5) * (sr / dr) - 0.5, 0.0), sr - 1.0)
        i0 = min(int(y), sr - 1)
        i1 = min(i0 + 1, sr - 1)
        wy = y - i0
        a, b = i0 * sc, i1 * sc
        for j in range(dc):
            j0, j1, wx = J0[j], J1[j], WX[j]
            t = o0 + i * dc + j
            for c in range(3):
                out[t, c] += ((1 - wy) * ((1 - wx) * src[a + j0, c] + wx * src[a + j1, c])
                              + wy * ((1 - wx) * src[b + j0, c] + wx * src[b + j1, c]))


# --- precomputed visibility ----------------------------------------------------------------

@nb.njit(cache=True, parallel=True)
def _vis_table_kernel(x, n, xrect, targets, valid, cand_ptr, cand, origin, u, v, rnormal,
                      size):
    """uint8 (P, G): 1 where point x[i] (on rect xrect[i], unit normal n[i]) sees target g in
    front of it, testing only rect xrect[i]'s candidate occluders."""
    P, G = x.shape[0], targets.shape[0]
    out = np.zeros((P, G), np.uint8)
    for i in nb.prange(P):
        px = x[i, 0] + 1e-5 * n[i, 0]
        py = x[i, 1] + 1e-5 * n[i, 1]
        pz = x[i, 2] + 1e-5 * n[i, 2]
        lst = cand[cand_ptr[xrect[i]]:cand_ptr[xrect[i] + 1]]
        for g in range(G):
            if not valid[g]:
                continue
            tx, ty, tz = targets[g, 0], targets[g, 1], targets[g, 2]
            if n[i, 0] * (tx - px) + n[i, 1] * (ty - py) + n[i, 2] * (tz - pz) <= 1e-6:
                continue
            if not _blocked_list_one(px, py, pz, tx, ty, tz, 1e-6, lst, origin, u, v, rnormal,
                                     size):
                out[i, g] = 1
    return out


# --- the persistent cache of the precomputation ---------------------------------------------

#: Bump when what the cache holds, or how, changes. The key also hashes the source of the
#: modules that compute it, so any change of that code misses by itself.
CACHE_FORMAT = 1
#: The precomputed arrays the cache holds: everything slow that does not depend on the person
#: (the rest of the set-up is rebuilt from the scene in well under a second).
CACHED = ("radiosity", "sample_irradiance", "coarse_form_factors", "support", "resolvent",
          "indirect_gather", "indirect_operator", "field_maps", "field_back", "field_light_vis",
          "vis_table")
#: Values of ``$PATHFINDER_CACHE`` that switch the cache off.
CACHE_OFF = ("", "0", "off", "no", "false", "none")
_SOURCES = ("transport.py", "radiosity.py", "raycast.py")
_CODE_DIGEST: list[str] = []


def cache_directory(options: TransportOptions) -> Path | None:
    """Where the transport's cache lives (None: off): ``options.cache_dir``, else
    ``$PATHFINDER_CACHE/transport``, else ``~/.cache/pathfinder/transport``."""
    if not options.cache:
        return None
    if options.cache_dir is not None:
        return Path(options.cache_dir).expanduser()
    env = os.environ.get("PATHFINDER_CACHE")
    if env is not None:
        if env.strip().lower() in CACHE_OFF:
            return None
        return Path(env).expanduser() / "transport"
    return Path.home() / ".cache" / "pathfinder" / "transport"


def _feed(h: Any, obj: Any) -> None:
    """Hash ``obj`` (arrays, dataclasses, sequences, plain values) into ``h``, with type tags
    and lengths so that different structures never collide."""
    if isinstance(obj, np.ndarray | np.generic):
        a = np.ascontiguousarray(obj)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"d{type(obj).__name__}".encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _feed(h, getattr(obj, f.name))
    elif isinstance(obj, list | tuple):
        h.update(f"l{len(obj)}".encode())
        for x in obj:
            _feed(h, x)
    elif obj is None or isinstance(obj, bool | int | float | str):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    else:
        raise TypeError(f"cannot hash a {type(obj).__name__} for the transport cache")


def _code_digest() -> str:
    if not _CODE_DIGEST:
        h = hashlib.sha256()
        here = Path(__file__).parent
        for name in _SOURCES:
            h.update(name.encode())
            h.update((here / name).read_bytes())
        h.update(f"numpy {np.__version__} numba {nb.__version__}".encode())
        _CODE_DIGEST.append(h.hexdigest())
    return _CODE_DIGEST[0]


def cache_key(scene: Scene, options: TransportOptions) -> str:
    """SHA-256 (hex) of everything the precomputation depends on: the scene as built (rects
    with their geometry, albedo, texture, emission and flags; spaces, openings, ambient),
    the transport options (the cache's own left out), the cache format and the code."""
    h = hashlib.sha256(f"pathfinder-transport-cache {CACHE_FORMAT}".encode())
    for f in dataclasses.fields(scene):
        if f.name in ("name", "seed"):  # labels: the physics does not read them
            continue
        h.update(f.name.encode())
        _feed(h, getattr(scene, f.name))
    h.update(json.dumps(options.model_dump(mode="json", exclude={"cache", "cache_dir"}),
                        sort_keys=True).encode())
    h.update(_code_digest().encode())
    return h.hexdigest()


def load_cached(path: Path, key: str) -> dict[str, NDArray | None] | None:
    """The cached arrays at ``path`` if it holds exactly the entry ``key``; None if there is
    none, or (with a warning) if it is unreadable, truncated or for another key."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"][()]))
            if meta.get("format") != CACHE_FORMAT or meta.get("key") != key:
                raise ValueError("it was written for another key or format")
            none = set(meta.get("none", []))
            names = set(z.files) - {"meta"}
            if names & none or names | none != set(CACHED):
                raise ValueError(f"it holds {sorted(names)}, not {sorted(CACHED)}")
            out: dict[str, NDArray | None] = {n: z[n] for n in names}  # reads (CRC checked)
        out.update(dict.fromkeys(none))
        return out
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        log.warning("transport cache: ignoring %s (%s); rebuilding it", path, err)
        return None


def save_cached(path: Path, key: str, arrays: dict[str, NDArray | None]) -> bool:
    """Write the cache entry atomically (a temporary file renamed into place); a failure to
    write only warns (the transport is built either way). True if written."""
    meta = {"format": CACHE_FORMAT, "key": key,
            "none": sorted(k for k, v in arrays.items() if v is None)}
    data = {k: v for k, v in arrays.items() if v is not None}
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(meta)), **data)
        os.replace(tmp, path)
        return True
    except OSError as err:
        log.warning("transport cache: cannot write %s (%s)", path, err)
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        return False



@dataclass
class _Frame:
    """The person's optics of one frame (elements, their maps and radiance coefficients)."""

    el: Elements
    inside: bool
    fast: bool
    maps: F32
    light_vis: F64
    light_omega: F64
    light_dir: F64
    W: F64
    D: F64
    sph: F64
    side: F64
    stab: F64
    cidx: I32
    cw: F64
    #: Occluder lists the kernels test (rect -> candidate occluders): the static ones (rect ->
    #: the hidden space) or this frame's, refined to the person's bounds. Kept per frame, not
    #: on the transport, so that threads may evaluate frames at once (the render thread's
    #: frames and the planner's texture Jacobians).
    occ_ptr: I32 | None = None
    occ_cand: I32 | None = None


class LightTransport:
    """The NLOS light transport of one scene: background radiance and the person's effect.

    ``grids[name]`` and ``background[name]`` (rows, cols, 3) float32 radiance textures of the
    empty room (read-only); ``radiance(person)`` the textures with the person present;
    ``person_radiance(person)`` the person's mean outgoing radiance. Texture arrays are views
    into one flat (texels, 3) array in ``scene.rects`` order (``radiance_flat``)."""

    def __init__(self, scene: Scene, options: TransportOptions | None = None) -> None:
        self.scene = scene
        self.options = opt = options or TransportOptions()
        names = [r.name for r in scene.rects]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ScenarioError(f"scene {scene.name!r}: rect names must be unique, got {dup}")
        self.index = {n: k for k, n in enumerate(names)}
        t0 = time.perf_counter()
        # The persistent cache: a hit fills _loaded with every array of CACHED, and _pre
        # then hands them out in place of the computations, so both paths run the same code.
        directory = cache_directory(opt)
        self.cache_path = (directory / f"{cache_key(scene, opt)}.npz" if directory is not None
                           else None)
        self._loaded = (load_cached(self.cache_path, self.cache_path.stem)
                        if self.cache_path is not None else None)
        self._computed: dict[str, NDArray | None] = {}
        self.cache_hit = self._loaded is not None
        self.rectset = RectSet.from_rects(scene.rects)
        self.patches = P = rad.make_patches(scene.rects, opt.patch_size, opt.relay_patch_size)
        self._form_factors: F64 | None = None
        amb = np.asarray(scene.ambient, float)
        self.ambient = amb

        def solve() -> F64:
            F = self.form_factors
            h_amb = np.pi * rad.escape_fraction(F)[:, None] * amb if np.any(amb > 0) else None
            return rad.solve_radiosity(F, P.albedo, np.pi * P.emission, h_amb, opt.radiosity,
                                       opt.radiosity_iterations)

        self.radiosity = self._pre("radiosity", solve)
        t1 = time.perf_counter()
        self._layout()
        self._background()
        t2 = time.perf_counter()
        self.dirs, self.omega = octahedral_grid(opt.map_size)
        self.overlap_dirs = octahedral_grid(opt.overlap_map)[0]
        self._lights()
        self._perturbation_operators()
        t3 = time.perf_counter()
        self._field()
        self._tables()
        t4 = time.perf_counter()
        if self._loaded is None and self.cache_path is not None:
            save_cached(self.cache_path, self.cache_path.stem, self._computed)
        self._loaded, self._computed = None, {}
        t5 = time.perf_counter()
        self.timings = {"radiosity_s": t1 - t0, "background_s": t2 - t1,
                        "operators_s": t3 - t2, "field_s": t4 - t3, "cache_write_s": t5 - t4}
        log.info("transport of %r: %d patches, %d texels, cache %s, %s", scene.name, len(P),
                 self.n_texels, "hit" if self.cache_hit else
                 ("off" if self.cache_path is None else "miss"),
                 {k: round(v, 2) for k, v in self.timings.items()})

    def _pre(self, name: str | tuple[str, ...], compute: Callable[[], Any]) -> Any:
        """The precomputed array ``name`` (of CACHED; a tuple of names: a tuple of arrays):
        from the cache entry when it was loaded, else computed (and kept for the entry)."""
        names = name if isinstance(name, tuple) else (name,)
        if self._loaded is not None:
            values = tuple(self._loaded[k] for k in names)
        else:
            value = compute()
            values = value if isinstance(name, tuple) else (value,)
            self._computed.update(zip(names, values, strict=True))
        return values if isinstance(name, tuple) else values[0]

    @property
    def form_factors(self) -> F64:
        """The static radiosity's form factors (N, N) (computed on first use after a cache
        hit: only the solve needs them)."""
        if self._form_factors is None:
            self._form_factors = rad.form_factors(self.patches, self.rectset,
                                                  self.options.quadrature)
        return self._form_factors

    # -- layout
    def _layout(self) -> None:
        opt = self.options
        self.grids: dict[str, TexelGrid] = {}
        self.samples: dict[str, tuple[int, int]] = {}
        offs, soffs, n, ns = [], [], 0, 0
        for r in self.scene.rects:
            rows, cols = rad.grid_shape(r, opt.relay_texel if r.relay else opt.other_texel)
            self.grids[r.name] = TexelGrid(rows, cols, float(r.size[0]), float(r.size[1]))
            srows, scols = (rad.grid_shape(r, opt.relay_sample) if r.relay else (rows, cols))
            srows, scols = min(srows, rows), min(scols, cols)
            self.samples[r.name] = (srows, scols)
            offs.append(n)
            soffs.append(ns)
            n += rows * cols
            ns += srows * scols
        self.texel_offset = np.array(offs + [n])
        self.sample_offset = np.array(soffs + [ns])
        self.n_texels = n
        # Sample points and normals, texel albedo (texture included) over pi.
        pts, nrm, alb = [], [], []
        for r in self.scene.rects:
            g = self.grids[r.name]
            sr, sc = self.samples[r.name]
            a, b = rad.cell_centres(r, sr, sc)
            pts.append(r.points(a, b).reshape(-1, 3))
            nrm.append(np.broadcast_to(r.normal, (sr * sc, 3)))
            alb.append((r.albedo * rad.texture_mean(r, g.rows, g.cols)).reshape(-1, 3))
        self.sample_points = np.concatenate(pts)
        self.sample_rect = np.concatenate([
            np.full(int(np.prod(self.samples[r.name])), k, np.int32)
            for k, r in enumerate(self.scene.rects)])
        self.sample_normals = np.ascontiguousarray(np.concatenate(nrm))
        self.rho_over_pi = (np.concatenate(alb).clip(0, 1) / np.pi).astype(np.float32)
        # Sparse upsampling: samples -> texels (block diagonal over rects).
        blocks = []
        for r in self.scene.rects:
            g = self.grids[r.name]
            s = self.samples[r.name]
            blocks.append(sp.identity(g.rows * g.cols, format="csr") if s == (g.rows, g.cols)
                          else bilinear_matrix(s, (g.rows, g.cols)))
        self.up_samples = sp.block_diag(blocks, format="csr").astype(np.float32)
        self.relay_rects = [k for k, r in enumerate(self.scene.rects) if r.relay]
        # The fast model's direct-term samples on the relay walls.
        dp, dn, dr, self.direct_offset, self.direct_shape = [], [], [], {}, {}
        m = 0
        for k in self.relay_rects:
            r = self.scene.rects[k]
            g = self.grids[r.name]
            rows, cols = rad.grid_shape(r, opt.relay_direct)
            rows, cols = min(rows, g.rows), min(cols, g.cols)
            a, b = rad.cell_centres(r, rows, cols)
            dp.append(r.points(a, b).reshape(-1, 3))
            dn.append(np.broadcast_to(r.normal, (rows * cols, 3)))
            dr.append(np.full(rows * cols, k, np.int32))
            self.direct_offset[k] = (m, m + rows * cols)
            self.direct_shape[k] = (rows, cols)
            m += rows * cols
        self.direct_points = np.concatenate(dp) if dp else np.zeros((0, 3))
        self.direct_normals = np.ascontiguousarray(np.concatenate(dn)) if dn else np.zeros(
            (0, 3))
        self.direct_rect = np.concatenate(dr) if dr else np.zeros(0, np.int32)

    def _sample_slice(self, k: int) -> slice:
        return slice(int(self.sample_offset[k]), int(self.sample_offset[k + 1]))

    def _texel_slice(self, k: int) -> slice:
        return slice(int(self.texel_offset[k]), int(self.texel_offset[k + 1]))

    # -- background
    def _background(self) -> None:
        self.sample_irradiance = E = self._pre("sample_irradiance", self._gather_background)
        self.emission_flat = np.concatenate([
            np.broadcast_to(r.emission, (self.grids[r.name].rows * self.grids[r.name].cols, 3))
            for r in self.scene.rects])
        flat = self.rho_over_pi * (self.up_samples @ E.astype(np.float32)) + self.emission_flat
        self.background_flat = flat.astype(np.float32)
        self.background_flat.flags.writeable = False
        self.background = self._views(self.background_flat)

    def _gather_background(self) -> F64:
        """Irradiance (S, 3) at every sample point: the final gather of the radiosity."""
        opt = self.options
        P = self.patches
        E = np.empty((len(self.sample_points), 3))
        emitter = np.any(P.emission > 0, axis=1)
        # Emitter patches get more visibility rays: the lights' shadows are the sharpest.
        for s in range(0, len(E), 2048):
            x = self.sample_points[s:s + 2048]
            nx = self.sample_normals[s:s + 2048]
            xr = self.sample_rect[s:s + 2048]
            G = rad.gather_matrix(x, nx, xr, P, self.rectset, opt.gather_rays)
            if emitter.any() and opt.emitter_rays != opt.gather_rays:
                sub = _subset(P, emitter)
                G[:, emitter] = rad.gather_matrix(x, nx, xr, sub, self.rectset,
                                                  opt.emitter_rays)
            E[s:s + 2048] = G @ self.radiosity.astype(np.float32)
            if np.any(self.ambient > 0):
                esc = np.clip(1 - G.sum(axis=1, dtype=np.float64), 0, 1)
                E[s:s + 2048] += np.pi * esc[:, None] * self.ambient
        return E

    def _views(self, flat: F32) -> dict[str, F32]:
        out = {}
        for k, r in enumerate(self.scene.rects):
            g = self.grids[r.name]
            out[r.name] = flat[self._texel_slice(k)].reshape(g.rows, g.cols, 3)
        return out

    # -- lights
    def _lights(self) -> None:
        """The small emitters handled analytically; the background without their emission
        (what the elements' maps hold)."""
        lim = self.options.light_max_area
        self.light_rects = np.array([k for k, r in enumerate(self.scene.rects)
                                     if r.is_emitter and r.area <= lim], np.int32)
        rs = [self.scene.rects[k] for k in self.light_rects]
        self.light_centre = np.array([r.centre for r in rs]).reshape(-1, 3)
        self.light_normal = np.array([r.normal for r in rs]).reshape(-1, 3)
        self.light_area = np.array([r.area for r in rs])
        self.light_emission = np.array([r.emission for r in rs]).reshape(-1, 3)
        self.light_corners = np.array([r.corners for r in rs]).reshape(-1, 4, 3)
        g = (np.arange(3) + 0.5) / 3
        self.light_points = np.array([r.points(*np.meshgrid(g * r.size[0], g * r.size[1]))
                                      .reshape(-1, 3) for r in rs]).reshape(-1, 9, 3)
        surf = np.array(self.background_flat, dtype=np.float32)
        for k in self.light_rects:
            surf[self._texel_slice(k)] -= self.scene.rects[k].emission.astype(np.float32)
        self.surface_flat = np.maximum(surf, 0.0)

    def _light_visibility(self, points: F64) -> F64:
        """(P, L) visible fraction of each light's 3 x 3 points from points in front of it."""
        L = len(self.light_rects)
        out = np.zeros((len(points), L))
        for m in range(L):
            front = (points - self.light_centre[m]) @ self.light_normal[m] > 1e-6
            if not front.any():
                continue
            p = np.repeat(points[front], 9, axis=0)
            q = np.tile(self.light_points[m], (int(front.sum()), 1))
            blocked = self.rectset.occluded(p, q).reshape(-1, 9)
            out[front, m] = 1.0 - blocked.mean(axis=1)
        return out

    # -- operators for the per-frame perturbation
    def _perturbation_operators(self) -> None:
        opt = self.options
        # The perturbation lives on its own, coarser patches: it is smooth over the room, and
        # its operators are read every frame.
        if opt.perturbation_patch_size == opt.patch_size and opt.relay_patch_size is None:
            self.coarse = self.patches
            F = self._pre("coarse_form_factors", lambda: self.form_factors)
        else:
            self.coarse = rad.make_patches(self.scene.rects, opt.perturbation_patch_size)
            F = self._pre("coarse_form_factors",
                          lambda: rad.form_factors(self.coarse, self.rectset, opt.quadrature))
        self.coarse_form_factors = F
        P = self.coarse
        self.support = self._pre("support",
                                 lambda: self._patches_seeing(P, self.scene.hidden_space))
        N = len(P)

        def resolvent() -> F32 | None:
            # Columns of dH = (I - F rho)^-1 dH_direct, dH_direct nonzero on the support.
            if opt.perturbation_bounces is not None:
                return None
            cols = np.zeros((N, len(self.support)))
            cols[self.support, np.arange(len(self.support))] = 1.0
            return np.stack([np.linalg.solve(np.eye(N) - F * P.albedo[None, :, c], cols)
                             for c in range(3)]).astype(np.float32)          # (3, N, |S|)

        self.resolvent = self._pre("resolvent", resolvent)
        self._F32 = F.astype(np.float32)
        # Relay walls: gather points for the indirect term, upsampled to their texels.
        pts, nrm, prs, self.indirect_offset, self.indirect_shape = [], [], [], {}, {}
        m = 0
        for k in self.relay_rects:
            r = self.scene.rects[k]
            g = self.grids[r.name]
            ir, ic = rad.grid_shape(r, opt.relay_indirect)
            ir, ic = min(ir, g.rows), min(ic, g.cols)
            a, b = rad.cell_centres(r, ir, ic)
            pts.append(r.points(a, b).reshape(-1, 3))
            nrm.append(np.broadcast_to(r.normal, (ir * ic, 3)))
            prs.append(np.full(ir * ic, k, np.int32))
            self.indirect_shape[k] = (ir, ic)
            self.indirect_offset[k] = (m, m + ir * ic)
            m += ir * ic
        self.indirect_gather = self._pre("indirect_gather", lambda: (
            rad.gather_matrix(np.concatenate(pts), np.concatenate(nrm), np.concatenate(prs), P,
                              self.rectset, opt.indirect_rays)
            if m else np.zeros((0, N), np.float32)))

        def composite() -> F32 | None:
            # The support's direct change -> the indirect points' irradiance.
            if self.resolvent is None:
                return None
            return np.stack([self.indirect_gather @ (P.albedo[:, c, None].astype(np.float32)
                                                     * self.resolvent[c]) for c in range(3)])

        self.indirect_operator = self._pre("indirect_operator", composite)
        # Visibility of the person from each rect while they are inside the hidden space:
        # culled occluder lists (rect -> hidden space box).
        R = len(self.scene.rects)
        ptr, cand = occluder_lists(self.rectset, [self.scene.hidden_space])
        rows = np.arange(R) * (R + 1) + R
        counts = ptr[rows + 1] - ptr[rows]
        self._cand_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        self._cand = (np.concatenate([cand[ptr[i]:ptr[i + 1]] for i in rows]).astype(np.int32)
                      if counts.sum() else np.zeros(0, np.int32))
        self._map_rects = np.unique(P.rect[self.support]).astype(np.int32)
        self._all_rects = np.arange(R, dtype=np.int32)

    def _patches_seeing(self, P: rad.Patches, space) -> NDArray[np.int64]:
        """Patches with a line of sight to some point of ``space`` (a Box): the only ones the
        person can perturb directly while inside it."""
        lo, hi = space.lo + 0.05, space.hi - 0.05
        g = [np.linspace(lo[i], hi[i], m) for i, m in enumerate((9, 9, 5))]
        targets = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = np.all((P.centre >= space.lo - 1e-6) & (P.centre <= space.hi + 1e-6), axis=1)
        sees = inside.copy()
        for j in np.flatnonzero(~inside):
            x = P.centre[j] + 1e-4 * P.normal[j]
            front = (targets - x) @ P.normal[j] > 1e-6
            if not front.any():
                continue
            t = targets[front]
            sees[j] = not self.rectset.occluded(np.broadcast_to(x, t.shape), t).all()
        return np.flatnonzero(sees)

    # -- the hidden space's radiance field and visibility tables
    def _field(self) -> None:
        opt = self.options
        hs = self.scene.hidden_space
        self.field_dims = np.maximum(1, np.ceil(hs.size / opt.field_spacing - 1e-9)).astype(int)
        self.field_step = hs.size / self.field_dims
        axes = [hs.lo[i] + (np.arange(self.field_dims[i]) + 0.5) * self.field_step[i]
                for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.field_points = pts
        n, K = self.options.map_size, len(self.dirs)
        step = max(1, 400_000 // K)

        def cast() -> tuple[F32, F64]:
            maps = np.empty((len(pts), K, 3), np.float32)
            back = np.zeros(len(pts))
            for s in range(0, len(pts), step):
                L, b = self._cast_maps(pts[s:s + step])
                maps[s:s + step] = L
                back[s:s + step] = b
            return maps.reshape(len(pts), n, n, 3), back

        self.field_maps, back = self._pre(("field_maps", "field_back"), cast)
        # A point inside furniture sees only back faces: left out of the interpolation.
        self.field_valid = back < 0.02
        self.field_light_vis = self._pre("field_light_vis", lambda: self._light_visibility(pts))

    def _cast_maps(self, points: F64, among: NDArray | None = None) -> tuple[F32, F64]:
        """Background radiance (P, K, 3) without the lights' emission arriving at points
        from the map directions, and each point's fraction of back-face hits."""
        K = len(self.dirs)
        o = np.repeat(points, K, axis=0)
        d = np.tile(self.dirs, (len(points), 1))
        hits = (closest_hit_among(self.rectset, among, o, d) if among is not None
                else self.rectset.closest_hit(o, d))
        L = np.empty((len(o), 3), np.float32)
        L[:] = self.ambient
        ok = hits.hit & hits.front
        L[hits.hit & ~hits.front] = 0.0
        L[ok] = self._lookup(hits.index[ok], hits.a[ok], hits.b[ok], self.surface_flat)
        backs = (hits.hit & ~hits.front).reshape(len(points), K).mean(axis=1)
        return L.reshape(len(points), K, 3), backs

    def _tables(self) -> None:
        """Visibility from every fast receiver to every field point (uint8 rows)."""
        P = self.coarse
        x = np.concatenate([self.direct_points, P.centre[self.support]])
        nrm = np.concatenate([self.direct_normals, P.normal[self.support]])
        xr = np.concatenate([self.direct_rect, P.rect[self.support]]).astype(np.int32)
        self.vis_table = self._pre("vis_table", lambda: _vis_table_kernel(
            np.ascontiguousarray(x), np.ascontiguousarray(nrm), xr, self.field_points,
            self.field_valid, self._cand_ptr, self._cand, self.rectset.origin, self.rectset.u,
            self.rectset.v, self.rectset.normal, self.rectset.size))
        nd = len(self.direct_points)
        active = self.vis_table[:nd].any(axis=1)
        # Per relay wall, its direct samples that can see the hidden space at all.
        self.direct_active = {k: lo + np.flatnonzero(active[lo:hi])
                              for k, (lo, hi) in self.direct_offset.items()}
        self.patch_rows = (nd + np.arange(len(self.support))).astype(np.int32)
        # Contiguous per-frame receiver arrays (the kernels take them as they are).
        S = self.support
        self._support_recv = tuple(np.ascontiguousarray(a) for a in (
            P.centre[S], P.normal[S], P.corners[S], P.area[S]))
        self._sup_rect = np.ascontiguousarray(P.rect[S], np.int32)
        self._direct_recv = {}
        for k, act in self.direct_active.items():
            m = len(act)
            self._direct_recv[k] = (np.ascontiguousarray(self.direct_points[act]),
                                    np.ascontiguousarray(self.direct_normals[act]),
                                    np.zeros((m, 4, 3)), np.zeros(m), act.astype(np.int32),
                                    np.zeros(m, np.int32))

    def _field_weights(self, c: F64) -> tuple[I32, F64]:
        """Trilinear corners (E, 8) of points c in the field grid and their weights (invalid
        grid points left out, the rest renormalised)."""
        hs = self.scene.hidden_space
        dims = self.field_dims
        f = (c - hs.lo) / self.field_step - 0.5
        i0 = np.clip(np.floor(f).astype(int), 0, np.maximum(dims - 2, 0))
        t = np.clip(f - i0, 0.0, 1.0)
        t = np.where(dims > 1, t, 0.0)
        i1 = np.minimum(i0 + 1, dims - 1)
        idx = np.empty((len(c), 8), np.int32)
        w = np.empty((len(c), 8))
        for corner in range(8):
            bits = [(corner >> a) & 1 for a in range(3)]
            ii = [np.where(bits[a], i1[:, a], i0[:, a]) for a in range(3)]
            idx[:, corner] = (ii[0] * dims[1] + ii[1]) * dims[2] + ii[2]
            w[:, corner] = np.prod([np.where(bits[a], t[:, a], 1 - t[:, a]) for a in range(3)],
                                   axis=0)
        w *= self.field_valid[idx]
        s = w.sum(axis=1, keepdims=True)
        return idx, np.where(s > 0, w / np.maximum(s, 1e-12), 0.0)

    def _lookup(self, idx: NDArray, a: F64, b: F64, flat: F32 | None = None) -> F32:
        """Nearest-texel radiance at wall coordinates (a, b) of rects idx (background)."""
        rows = np.array([self.grids[r.name].rows for r in self.scene.rects])[idx]
        cols = np.array([self.grids[r.name].cols for r in self.scene.rects])[idx]
        w = self.rectset.size[idx, 0]
        h = self.rectset.size[idx, 1]
        j = np.clip((a / w * cols).astype(int), 0, cols - 1)
        i = np.clip(((h - b) / h * rows).astype(int), 0, rows - 1)
        src = self.background_flat if flat is None else flat
        return src[self.texel_offset[idx] + i * cols + j]

    # -- per frame: the person's optics
    def person_maps(self, el: Elements) -> F32:
        """Background radiance (E, n, n, 3) without the lights' emission that reaches each
        element from each direction of its map, by ray casting."""
        n = self.options.map_size
        among = self._map_rects if self._inside(el) else None
        L, _ = self._cast_maps(el.centre, among)
        return L.reshape(len(el), n, n, 3)

    def _frame(self, person: PersonPose, reference: bool = False) -> _Frame:
        """The elements of ``person`` with their incident fields and radiance coefficients."""
        opt = self.options
        el = person_elements(person, opt.element_length)
        inside = self._inside(el)
        fast = inside and not reference
        E, K, NL = len(el), len(self.dirs), len(self.light_rects)
        if fast:
            cidx, cw = self._field_weights(el.centre)
            G = self.field_maps.reshape(len(self.field_maps), -1)
            maps = _blend_rows(cw.astype(np.float32), cidx, G).reshape(
                (E,) + self.field_maps.shape[1:])
            lvis = _blend_rows(cw, cidx, self.field_light_vis)
        else:
            cidx, cw = np.zeros((E, 8), np.int32), np.zeros((E, 8))
            maps = self.person_maps(el)
            lvis = self._light_visibility(el.centre)
        ca, cb, cr, first, count = capsule_arrays(person, el)
        if NL:
            lvis = np.where(_body_blocks_kernel(el.centre, el.axis, el.radius,
                                                self.light_centre, el.capsule, ca, cb, cr),
                            0.0, lvis)
            omega = _solid_angles_serial(el.centre, self.light_corners)
            # Each light as nine deltas (its 3 x 3 points, a ninth of its solid angle each):
            # a panel close above the head lights the sides of the body from off its axis.
            ldir = self.light_points[None] - el.centre[:, None, None]
            ldir /= np.linalg.norm(ldir, axis=-1, keepdims=True)       # (E, L, 9, 3)
        else:
            omega, ldir = np.zeros((E, 0)), np.zeros((E, 0, 9, 3))
        lw = ((omega * lvis / 9)[..., None, None] * self.light_emission[None, :, None])
        W = np.concatenate([maps.reshape(E, K, 3) * self.omega[None, :, None],
                            np.broadcast_to(lw, (E, NL, 9, 3)).reshape(E, 9 * NL, 3)], axis=1)
        D = np.concatenate([np.broadcast_to(self.dirs, (E, K, 3)),
                            ldir.reshape(E, 9 * NL, 3)], axis=1)
        # The body's other parts in each element's view show the body, not the room: their
        # directions take the mean radiance of the part they meet (first order: from the
        # field without the body's shadows).
        body = _body_mask_kernel(el.centre, el.axis, el.radius, el.capsule, self.dirs, ca, cb,
                                 cr, 3.0)
        hit = body >= 0
        if hit.any():
            area = el.surface_area
            Lm = area[:, None] * mean_radiance(W, D, el)
            L_part = np.zeros((len(ca), 3))
            np.add.at(L_part, el.capsule, Lm)
            L_part /= np.maximum(np.bincount(el.capsule, area, len(ca)), 1e-12)[:, None]
            e_, k_ = np.nonzero(hit)
            W[e_, k_] = self.omega[k_, None] * L_part[body[e_, k_]]
        sph, side = radiance_coefficients(W, D, el)
        m = opt.overlap_map
        stab = _visible_fraction_kernel(ca, cb, cr, first, count, E, self.overlap_dirs,
                                        opt.overlap_pixel).reshape(E, m, m)
        return _Frame(el, inside, fast, np.ascontiguousarray(maps, np.float32), lvis, omega,
                      ldir, W, D, sph, side, stab, cidx, cw, self._cand_ptr, self._cand)

    def _direct(self, fr: _Frame, x, n, quads, area, mode: int, vrow, group,
                overlap: bool) -> F64:
        el = fr.el
        c = np.ascontiguousarray
        return _direct_kernel(
            c(x, float), c(n, float), c(quads, float), c(area, float), mode,
            c(vrow, np.int32), self.vis_table, fr.cidx, fr.cw,
            c(group, np.int32), fr.occ_ptr, fr.occ_cand,
            el.centre, el.axis, el.e1, el.e2, el.length, el.radius, el.cap, fr.maps, fr.stab,
            fr.side, fr.sph, self.light_centre, self.light_normal, self.light_area,
            self.light_emission, fr.light_vis, bool(overlap), *self.rectset._arrays())

    def _light_splats(self, fr: _Frame) -> F64:
        """Irradiance change (N, 3) of the perturbation patches by the lights' shadows: the
        power each element intercepts from each light, removed where the ray from the light
        through the element lands."""
        P = self.coarse
        out = np.zeros((len(P), 3))
        el = fr.el
        e, m = np.nonzero(fr.light_vis * fr.light_omega > 0)
        if len(e) == 0:
            return out
        # Nine rays per (element, light): one per light point, a ninth of the power each.
        e, m = np.repeat(e, 9), np.repeat(m, 9)
        d = fr.light_dir[e, m, np.tile(np.arange(9), len(e) // 9)]   # element -> light
        c = np.abs(np.sum(el.axis[e] * d, axis=1)).clip(0, 1)
        aproj = (2 * el.radius[e] * el.length[e] * np.sqrt(1 - c * c)
                 + np.pi * el.radius[e] ** 2 * el.cap[e])
        m_ = self.options.overlap_map
        uv = octahedral_encode(-d)
        # visible fraction seen from the light (nearest entry of the overlap table)
        col = np.minimum((uv[:, 0] * m_).astype(int), m_ - 1)
        row = np.minimum((uv[:, 1] * m_).astype(int), m_ - 1)
        s = fr.stab[e, row, col]
        power = (aproj * s * fr.light_omega[e, m] * fr.light_vis[e, m] / 9)[:, None] * \
            self.light_emission[m]
        hits = closest_hit_serial(self.rectset, el.centre[e], -d)
        ok = hits.hit & hits.front
        k = hits.index[ok]
        w, h = self.rectset.size[k, 0], self.rectset.size[k, 1]
        j = np.clip((hits.a[ok] / w * P.cols[k]).astype(int), 0, P.cols[k] - 1)
        i = np.clip(((h - hits.b[ok]) / h * P.rows[k]).astype(int), 0, P.rows[k] - 1)
        patch = P.offset[k] + i * P.cols[k] + j
        np.add.at(out, patch, -power[ok] / P.area[patch, None])
        return out

    # -- per frame: the perturbation
    def perturbation(self, person: PersonPose, relay: Iterable[str] | None = None,
                     reference: bool = False
                     ) -> tuple[F64, dict[int, list[tuple[F64, tuple[int, int]]]]]:
        """The person's irradiance change: at every perturbation patch (N, 3), and for each
        relay wall in ``relay`` (default: all), by rect index, the grids (values (n, 3),
        (rows, cols)) whose bilinear upsamplings add up to its texels' change."""
        opt = self.options
        P = self.coarse
        fr = self._frame(person, reference)
        el = fr.el
        if fr.inside and not fr.fast:
            fr.occ_ptr, fr.occ_cand = self._frame_occluders(el)
        # The perturbation patches' direct change.
        d_patch = np.zeros((len(P), 3))
        if fr.inside:
            recv = self.support
            mode = 0 if fr.fast else 1
        else:
            recv = np.arange(len(P))
            mode = 2
        if fr.fast:
            d_patch[recv] = self._direct(fr, *self._support_recv, 0, self.patch_rows,
                                         self._sup_rect, False)
        else:
            d_patch[recv] = self._direct(fr, P.centre[recv], P.normal[recv], P.corners[recv],
                                         P.area[recv], mode, np.zeros(len(recv)),
                                         P.rect[recv], False)
        d_patch += self._light_splats(fr)
        d_S = d_patch[self.support]
        d_S32 = np.ascontiguousarray(d_S.T, np.float32)               # (3, |S|)
        if opt.perturbation_bounces is None and fr.inside:
            dH = _matvec3(self.resolvent, 0, len(P), d_S32).astype(np.float64)
        else:
            k = opt.perturbation_bounces if opt.perturbation_bounces is not None else 16
            dH = d_patch.copy()
            term = d_patch
            for _ in range(k):
                term = self._F32 @ (P.albedo * term).astype(np.float32)
                dH += term
        # Relay walls: the direct change at their samples, and the room's change they see.
        names = ([self.scene.rects[k].name for k in self.relay_rects] if relay is None
                 else list(relay))
        walls: dict[int, list[tuple[F64, tuple[int, int]]]] = {}
        for name in names:
            k = self.index[name]
            rect = self.scene.rects[k]
            if not rect.relay:
                continue
            lo, hi = self.indirect_offset[k]
            if self.indirect_operator is not None and fr.inside:
                ind = _matvec3(self.indirect_operator, lo, hi, d_S32)
            else:
                ind = self.indirect_gather[lo:hi] @ (P.albedo * dH).astype(np.float32)
            srcs = [(ind, self.indirect_shape[k])]
            if np.any((el.centre - self.rectset.origin[k]) @ self.rectset.normal[k] > 0):
                if fr.fast:
                    lo, hi = self.direct_offset[k]
                    act = self.direct_active[k]
                    if len(act):
                        d = np.zeros((hi - lo, 3))
                        x, nx, q, ar, rows, grp = self._direct_recv[k]
                        d[act - lo] = self._direct(fr, x, nx, q, ar, 0, rows, grp, True)
                        srcs.append((d, self.direct_shape[k]))
                else:
                    sl = self._sample_slice(k)
                    m = sl.stop - sl.start
                    d = self._direct(fr, self.sample_points[sl], self.sample_normals[sl],
                                     np.zeros((m, 4, 3)), np.zeros(m), 1 if fr.inside else 2,
                                     np.zeros(m), np.full(m, k), True)
                    srcs.append((d, self.samples[rect.name]))
            walls[k] = srcs
        return dH, walls

    def _frame_occluders(self, el: Elements) -> tuple[I32, I32]:
        """This frame's occluder lists (rect -> the person's bounds), in place of the static
        ones (rect -> the hidden space) for its kernels."""
        lo = (el.centre - el.radius[:, None]).min(axis=0)
        hi = (el.centre + el.radius[:, None]).max(axis=0)
        return refine_occluders(self.rectset, np.arange(len(self.scene.rects)), self._cand_ptr,
                                self._cand, lo, hi)

    def _inside(self, el: Elements) -> bool:
        hs = self.scene.hidden_space
        return bool(np.all((el.centre - el.radius[:, None] >= hs.lo)
                           & (el.centre + el.radius[:, None] <= hs.hi)))

    def direct_irradiance(self, points: F64, normals: F64, person: PersonPose) -> F64:
        """The person's direct irradiance change (P, 3), W m^-2, at differential areas
        (points, unit normals): their own radiance minus the background they hide (the
        lights' by solid-angle overlap), with visibility through the whole scene."""
        fr = self._frame(person, reference=True)
        x = np.atleast_2d(np.asarray(points, float))
        n = np.broadcast_to(np.asarray(normals, float), x.shape)
        m = len(x)
        return self._direct(fr, x, n, np.zeros((m, 4, 3)), np.zeros(m), 2, np.zeros(m),
                            np.zeros(m), True)

    def radiance_flat(self, person: PersonPose | None, relay: Iterable[str] | None = None,
                      reference: bool = False, rects: Iterable[int] | None = None) -> F32:
        """All radiance textures with the person present, flat (texels, 3) in rect order.
        ``rects`` (indices) limits the work to those rects (e.g. the ones in view): the
        others then hold the background, not the person's effect."""
        if person is None:
            return self.background_flat
        dH, walls = self.perturbation(person, relay, reference)
        P = self.coarse
        dE = np.zeros((self.n_texels, 3), np.float32)
        todo = range(len(self.scene.rects)) if rects is None else sorted({int(k) for k in rects})
        for k in todo:
            g = self.grids[self.scene.rects[k].name]
            o = int(self.texel_offset[k])
            srcs = walls.get(k)
            if srcs is None:
                srcs = [(dH[P.of_rect(k)], (int(P.rows[k]), int(P.cols[k])))]
            for src, (sr, sc) in srcs:
                _bilinear_add(np.ascontiguousarray(src, np.float32), sr, sc, dE, o, g.rows,
                              g.cols)
        if rects is None:
            out = self.rho_over_pi * dE
            out += self.background_flat
            return out
        out = self.background_flat.copy()
        for k in todo:
            sl = self._texel_slice(k)
            out[sl] = self.rho_over_pi[sl] * dE[sl] + self.background_flat[sl]
        return out

    def radiance(self, person: PersonPose | None, relay: Iterable[str] | None = None,
                 reference: bool = False) -> dict[str, F32]:
        """Radiance textures (rows, cols, 3) of every rect with the person present (None: the
        background). ``relay`` limits the fine relay-wall treatment (the direct effect at a
        few cm, the room's change at ``relay_indirect``) to those relay walls (e.g. the ones
        in view); the others show the room's perturbation at patch resolution.
        ``reference`` evaluates the slow reference model (see the module docstring)."""
        if person is None:
            return dict(self.background)
        return self._views(self.radiance_flat(person, relay, reference))

    def person_radiance(self, person: PersonPose) -> F64:
        """The person's outgoing radiance (3,), W m^-2 sr^-1: averaged over the body's
        surface and all directions (the Lambertian body in the room's light)."""
        fr = self._frame(person)
        L = mean_radiance(fr.W, fr.D, fr.el)
        area = fr.el.surface_area
        return area @ L / area.sum()


def _subset(P: rad.Patches, mask: NDArray[np.bool_]) -> rad.Patches:
    """The patches selected by ``mask`` (rect bookkeeping dropped)."""
    return rad.Patches(P.rect[mask], P.centre[mask], P.normal[mask], P.corners[mask],
                       P.area[mask], P.albedo[mask], P.emission[mask], P.rows, P.cols,
                       P.offset)
