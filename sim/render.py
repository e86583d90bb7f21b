"""Headless cameras: visibility from pyrender (EGL), radiance composed in numpy.

How a frame is made (measured choice, see ``pathfinder bench sim``): uploading the light
transport's radiance textures into OpenGL every frame is slow, so pyrender does only what it
is good at -- visibility. Every ``Rect`` of the scene is one quad of ONE merged mesh whose
vertex colour encodes the rect's index (24-bit RGB), drawn FLAT with multisampling off so the
colour of every pixel is exactly one rect's code; the person's mesh gets its own code. One pass
gives the ID image and the depth buffer. Per pixel the camera ray is then intersected with the
plane of its rect analytically (exact depth, exact wall coordinates
``(a, b) = ((p - origin).u, (p - origin).v)``), and the radiance texel is gathered bilinearly
from the transport's textures, in one pass over the pixels (:func:`compose_radiance`):
the transport's textures are read in place from its one flat texel array
(:class:`TextureLayout`), the static fine-albedo detail from one array packed once
(:class:`DetailTextures`). Plane masks come for free (``plane_id`` of the rect).

Anti-aliasing: a real pixel integrates the wall over its footprint, a point sample does not.
Textured rects are therefore drawn as the transport's smooth ``albedo x irradiance / pi``
(its texels divided by their mean texture) times the fine texture taken from a mip pyramid
at the pixel's footprint (GL's nearest-level rule, the footprint from the neighbouring
pixels' wall coordinates). Measured on a relay wall seen through the default scene's doorway (6-9 m,
obliquely): point sampling changed a 25 cm patch's brightness by 6.1 % RMS between
consecutive 0.5 s steps, filtering by 1.7 % (untextured walls: 1.3 %, mostly the person).

Conventions: cameras are OpenCV optical frames (x right, y down, z forward) with pixel centres
at integer coordinates; pyrender's OpenGL camera (x right, y up, z back, pixel centres at half
integers) is converted in exactly one place, :func:`opengl_from_opencv_pose` and
:func:`pyrender_intrinsics`. Depth is the z-depth in the OpenCV frame (m), 0 where nothing is
hit. Rects are one-sided: their back faces are culled, as the scene model defines them.

Headless rendering needs EGL (``PYOPENGL_PLATFORM=egl``, set here before pyrender is imported
when unset). OSMesa is not an option: it needs PyOpenGL >= 3.1.5, which pyrender 0.1.45's pin
(PyOpenGL 3.1.0) forbids. A missing EGL raises :class:`sim.errors.RenderError` that names the
Debian packages to install. Not thread-safe: one renderer per thread.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Self

import cv2
import numba as nb
import numpy as np
import pydantic
from numpy.typing import NDArray

from perception.camera import PinholeCamera, StereoRig, forward_camera_extrinsics
from perception.config import Options
from sim.errors import RenderError
from sim.scene import Rect, Scene

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: Pixel ID of "the person" in :class:`Visibility.ids` is ``len(scene.rects)``; -1 is "nothing".
NOTHING = -1

#: What to install when EGL is missing (Debian names).
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"

#: Rec. 709 luminance weights: grey-scale (stereo) cameras see the luminance of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


# ----------------------------------------------------------------------------- kernels
# Why hand-written per-pixel kernels: every frame needs, per pixel, a ray-plane intersection
# and a bilinear texel fetch from the texture of whichever rect the pixel sees. In numpy that
# is ~30 full-image temporaries per view plus per-rect masks (measured ~3x slower at 256 x 256
# and worse at 640 x 480); numba does it in one pass per view, reading the transport's
# textures in place. Compiled once, cached on disk.
@nb.njit(cache=True, nogil=True)
def _geometry_kernel(ids, table, plane_table, fx, fy, cx, cy, person_id, gl_depth, has_gl,
                     depth, a, b, plane_ids):  # pragma: no cover - compiled
    h, w = ids.shape
    for r in range(h):
        y = (r - cy) / fy
        for c in range(w):
            k = ids[r, c]
            if k < 0 or k >= person_id:
                depth[r, c] = gl_depth[r, c] if (k == person_id and has_gl) else 0.0
                a[r, c] = 0.0
                b[r, c] = 0.0
                plane_ids[r, c] = -1
                continue
            x = (c - cx) / fx
            t = table[k, 9] / (table[k, 0] * x + table[k, 1] * y + table[k, 2])
            depth[r, c] = t
            a[r, c] = table[k, 10] + t * (table[k, 3] * x + table[k, 4] * y + table[k, 5])
            b[r, c] = table[k, 11] + t * (table[k, 6] * x + table[k, 7] * y + table[k, 8])
            plane_ids[r, c] = plane_table[k]


@nb.njit(cache=True, nogil=True)
def _compose_kernel(ids, a, b, lods, tex, off, const, dtex, doff, dconst, levels, wtex, wbase,
                    n_rects, person, background, grey, lum, out):  # pragma: no cover - compiled
    """One pass over the pixels: rect pixels gather their texel bilinearly, person pixels
    show ``person``, the rest ``background``; ``grey`` writes the luminance ``lum . rgb`` into
    ``out[:, 0]``. Rects with detail (``levels[k] > 0``) gather their transport texels times
    the inverse texel-mean texture ``wtex`` from ``wbase[k]`` (where >= 0: a smooth ``albedo
    x irradiance / pi``), times their detail texture, bilinearly from its pyramid level
    ``lods`` (:func:`_footprint_kernel`). Returns the number of person
    pixels (the caller checks it had a person radiance for them)."""
    seen = 0
    for p in range(ids.size):
        k = ids[p]
        if k < 0:
            v0, v1, v2 = background[0], background[1], background[2]
        elif k >= n_rects:
            seen += 1
            v0, v1, v2 = person[0], person[1], person[2]
        else:
            v0, v1, v2 = _bilinear_at(a[p], b[p], tex, off[k], const, k, wtex, wbase[k])
            if levels[k] > 0:
                j = k * doff.shape[1] + lods[p]
                d0, d1, d2 = _bilinear_at(a[p], b[p], dtex, doff[k, lods[p]], dconst, j, wtex,
                                          -1)
                v0, v1, v2 = v0 * d0, v1 * d1, v2 * d2
        if grey:
            out[p, 0] = np.float32(v0) * lum[0] + np.float32(v1) * lum[1] \
                + np.float32(v2) * lum[2]
        else:
            out[p, 0], out[p, 1], out[p, 2] = v0, v1, v2
    return seen


@nb.njit(cache=True, nogil=True)
def _footprint_kernel(ids, a, b, levels, dconst, depth, out):  # pragma: no cover - compiled
    """Per pixel of a rect with detail, the pyramid level of its footprint (GL's rule: log2 of
    the longer of the two pixel steps, in level-0 texels, rounded), from the wall coordinates of the
    next pixel along the row and the column that sees the same rect (the previous one at an
    edge); 0 where no neighbour sees it or the rect has no detail."""
    h, w = ids.shape
    for r in range(h):
        for c in range(w):
            k = ids[r, c]
            out[r, c] = 0
            if k < 0 or k >= levels.size or levels[k] == 0:
                continue
            ka, kb = dconst[k * depth, 0], dconst[k * depth, 1]
            lx = 0.0
            cc = c + 1 if (c + 1 < w and ids[r, c + 1] == k) else (
                c - 1 if (c > 0 and ids[r, c - 1] == k) else -1)
            if cc >= 0:
                du = (a[r, cc] - a[r, c]) * ka
                dv = (b[r, cc] - b[r, c]) * kb
                lx = du * du + dv * dv
            ly = 0.0
            rr = r + 1 if (r + 1 < h and ids[r + 1, c] == k) else (
                r - 1 if (r > 0 and ids[r - 1, c] == k) else -1)
            if rr >= 0:
                du = (a[rr, c] - a[r, c]) * ka
                dv = (b[rr, c] - b[r, c]) * kb
                ly = du * du + dv * dv
            rho2 = max(lx, ly)
            if rho2 > 1.0:  # the nearest level (GL's LINEAR_MIPMAP_NEAREST)
                out[r, c] = min(int(0.5 * math.log2(rho2) + 0.5), levels[k] - 1)


@nb.njit(cache=True, nogil=True, inline="always")
def _texel_at(a, b, const, k):  # pragma: no cover - compiled
    """Where a bilinear, edge-clamped lookup at wall point (a, b) reads, with rect k's lookup
    constants (texels per metre along a, along b, height, last column, last row, cols): the
    flat index of its top-left texel, the steps to its right and lower neighbours (0 at the
    clamped edge) and the fractions along the row and the column."""
    x = min(max(a * const[k, 0] - 0.5, 0.0), const[k, 3])
    y = min(max((const[k, 2] - b) * const[k, 1] - 0.5, 0.0), const[k, 4])
    x0, y0 = int(x), int(y)
    cols = int(const[k, 5])
    dx = 1 if x0 < const[k, 3] else 0
    dy = cols if y0 < const[k, 4] else 0
    return y0 * cols + x0, dx, dy, x - x0, y - y0


@nb.njit(cache=True, nogil=True, inline="always")
def _bilinear_at(a, b, tex, base, const, k, wt, wbase):  # pragma: no cover - compiled
    """Bilinear, edge-clamped texel of the texture starting at flat texel ``base``, with
    rect k's lookup constants (:func:`_texel_at`); each texel times its weight in ``wt``
    (same layout, from flat texel ``wbase``) unless ``wbase < 0``."""
    i00, dx, dy, fx, fy = _texel_at(a, b, const, k)
    i01, i10 = i00 + dx, i00 + dy
    i11 = i10 + dx
    w00, w01 = (1.0 - fx) * (1.0 - fy), fx * (1.0 - fy)
    w10, w11 = (1.0 - fx) * fy, fx * fy
    if wbase >= 0:  # fold the texel weights into the bilinear weights, per channel
        o0 = (w00 * wt[wbase + i00, 0] * tex[base + i00, 0] + w01 * wt[wbase + i01, 0]
              * tex[base + i01, 0] + w10 * wt[wbase + i10, 0] * tex[base + i10, 0]
              + w11 * wt[wbase + i11, 0] * tex[base + i11, 0])
        o1 = (w00 * wt[wbase + i00, 1] * tex[base + i00, 1] + w01 * wt[wbase + i01, 1]
              * tex[base + i01, 1] + w10 * wt[wbase + i10, 1] * tex[base + i10, 1]
              + w11 * wt[wbase + i11, 1] * tex[base + i11, 1])
        o2 = (w00 * wt[wbase + i00, 2] * tex[base + i00, 2] + w01 * wt[wbase + i01, 2]
              * tex[base + i01, 2] + w10 * wt[wbase + i10, 2] * tex[base + i10, 2]
              + w11 * wt[wbase + i11, 2] * tex[base + i11, 2])
        return o0, o1, o2
    o0 = (w00 * tex[base + i00, 0] + w01 * tex[base + i01, 0] + w10 * tex[base + i10, 0]
          + w11 * tex[base + i11, 0])
    o1 = (w00 * tex[base + i00, 1] + w01 * tex[base + i01, 1] + w10 * tex[base + i10, 1]
          + w11 * tex[base + i11, 1])
    o2 = (w00 * tex[base + i00, 2] + w01 * tex[base + i01, 2] + w10 * tex[base + i10, 2]
          + w11 * tex[base + i11, 2])
    return o0, o1, o2


@nb.njit(cache=True, nogil=True, inline="always")
def _bilinear1_at(a, b, tex, base, const, k):  # pragma: no cover - compiled
    """:func:`_bilinear_at` of a single-channel flat texture ``tex`` (no weights)."""
    i00, dx, dy, fx, fy = _texel_at(a, b, const, k)
    i00 += base
    top = (1.0 - fx) * tex[i00] + fx * tex[i00 + dx]
    bottom = (1.0 - fx) * tex[i00 + dy] + fx * tex[i00 + dy + dx]
    return (1.0 - fy) * top + fy * bottom


@nb.njit(cache=True, nogil=True)
def _bake_luminance_kernel(tex, off, const, dtex, doff, dconst, levels, wtex, wbase, lum,
                           out):  # pragma: no cover - compiled
    """Per texel of every detail level of every rect: the luminance of the smooth transport
    field (its texels times their weights, bilinear at the texel's centre) times the texel."""
    depth = doff.shape[1]
    for k in range(levels.size):
        for lvl in range(levels[k]):
            j = k * depth + lvl
            base = doff[k, lvl]
            cols = int(dconst[j, 5])
            rows = int(dconst[j, 4]) + 1
            for i in range(rows):
                b = dconst[j, 2] - (i + 0.5) / dconst[j, 1]
                for c in range(cols):
                    a = (c + 0.5) / dconst[j, 0]
                    s0, s1, s2 = _bilinear_at(a, b, tex, off[k], const, k, wtex, wbase[k])
                    q = base + i * cols + c
                    out[q] = (s0 * dtex[q, 0] * lum[0] + s1 * dtex[q, 1] * lum[1]
                              + s2 * dtex[q, 2] * lum[2])


@nb.njit(cache=True, nogil=True)
def _compose_luminance_kernel(ids, a, b, lods, gtex, off, const, gdetail, doff, dconst, levels,
                              n_rects, background, out):  # pragma: no cover - compiled
    """:func:`_compose_kernel`'s grey image from baked luminance textures: one bilinear
    single-channel fetch per pixel (the detail level's where the rect has detail). Returns
    the number of pixels that see the person (there is none in a static atlas)."""
    seen = 0
    depth = doff.shape[1]
    for p in range(ids.size):
        k = ids[p]
        if k < 0:
            out[p] = background
        elif k >= n_rects:
            seen += 1
            out[p] = 0.0
        elif levels[k] > 0:
            out[p] = _bilinear1_at(a[p], b[p], gdetail, doff[k, lods[p]], dconst,
                                   k * depth + lods[p])
        else:
            out[p] = _bilinear1_at(a[p], b[p], gtex, off[k], const, k)
    return seen


# ----------------------------------------------------------------------------- options
class ColorCameraOptions(Options):
    """The colour camera (D435i RGB-like: 69 x 42 deg; 256 x 256 for data sets)."""

    width: int = pydantic.Field(256, gt=0, le=8192)
    height: int = pydantic.Field(256, gt=0, le=8192)
    hfov_deg: float = pydantic.Field(69.0, gt=1.0, lt=179.0)
    vfov_deg: float = pydantic.Field(42.0, gt=1.0, lt=179.0)
    #: Position on the body (FLU, m): the D435i's RGB imager sits 15 mm right of the left one.
    offset_m: tuple[float, float, float] = (0.0, 0.010, 0.0)


class StereoCameraOptions(Options):
    """The grey-scale global-shutter stereo pair (D435i-like: 87 x 58 deg, 5 cm baseline)."""

    enabled: bool = True
    width: int = pydantic.Field(640, gt=0, le=8192)
    height: int = pydantic.Field(480, gt=0, le=8192)
    hfov_deg: float = pydantic.Field(87.0, gt=1.0, lt=179.0)
    vfov_deg: float = pydantic.Field(58.0, gt=1.0, lt=179.0)
    baseline_m: float = pydantic.Field(0.05, gt=0.0, le=1.0)
    #: Position of the LEFT camera on the body (FLU, m); the right one is baseline_m to its right.
    left_offset_m: tuple[float, float, float] = (0.0, 0.025, 0.0)


class CameraOptions(Options):
    """The ``camera`` section of a scenario: intrinsics, mounting, clip range and rate."""

    color: ColorCameraOptions = ColorCameraOptions()
    stereo: StereoCameraOptions = StereoCameraOptions()
    #: Camera frame rate (Hz); the paper's drone recorded at 20 Hz.
    rate_hz: float = pydantic.Field(20.0, gt=0.0, le=1000.0)
    znear_m: float = pydantic.Field(0.05, gt=0.0)
    zfar_m: float = pydantic.Field(100.0, gt=0.0)
    #: Render the fine albedo texture over the light transport's coarser radiance texels.
    texture_detail: bool = True

    @pydantic.model_validator(mode="after")
    def _clip_range(self) -> CameraOptions:
        if self.zfar_m <= self.znear_m:
            raise ValueError(f"zfar_m ({self.zfar_m}) must exceed znear_m ({self.znear_m})")
        return self

    def color_camera(self) -> PinholeCamera:
        """The colour camera's intrinsics."""
        c = self.color
        return PinholeCamera.from_fov(c.width, c.height, c.hfov_deg, c.vfov_deg)

    def stereo_camera(self) -> PinholeCamera:
        """The (left = right) stereo camera's intrinsics."""
        s = self.stereo
        return PinholeCamera.from_fov(s.width, s.height, s.hfov_deg, s.vfov_deg)

    def rig(self) -> StereoRig:
        """The whole camera rig on the body frame (stereo pair plus colour camera)."""
        return StereoRig(self.stereo_camera(), self.stereo.baseline_m,
                         forward_camera_extrinsics(self.stereo.left_offset_m),
                         self.color_camera(), forward_camera_extrinsics(self.color.offset_m))


# ----------------------------------------------------------------------------- conventions
#: ``opencv_from_opengl`` camera axes: x stays, y and z flip (its own inverse).
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_from_opencv_pose(world_from_camera_cv: F64) -> F64:
    """The pyrender (OpenGL) camera pose of an OpenCV ``world_from_camera`` pose.

    OpenCV looks down +z with y down; OpenGL looks down -z with y up: the same camera centre,
    axes y and z negated. This is the project's one conversion between the two.
    """
    return np.asarray(world_from_camera_cv, dtype=float) @ CV_FROM_GL


def pyrender_intrinsics(camera: PinholeCamera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) for ``pyrender.IntrinsicsCamera`` of an OpenCV camera.

    pyrender puts pixel centres at half-integer window coordinates, OpenCV at integers, so the
    principal point moves by half a pixel in both axes (verified by a projection test).
    """
    return camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5


def import_pyrender() -> Any:
    """Import pyrender for headless EGL rendering, or raise RenderError saying what to install."""
    platform = os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if platform != "egl":
        raise RenderError(
            f"PYOPENGL_PLATFORM={platform!r}: the simulator renders headless through EGL only "
            "(OSMesa needs PyOpenGL >= 3.1.5, which pyrender's pin forbids); unset it or set "
            "PYOPENGL_PLATFORM=egl")
    try:
        return importlib.import_module("pyrender")
    except Exception as err:  # noqa: BLE001 -- ImportError, or OpenGL failing to load libEGL
        raise RenderError(f"cannot load pyrender with EGL ({err}); install the Debian packages "
                          f"{EGL_PACKAGES} (apt-get install {EGL_PACKAGES})") from None


@contextlib.contextmanager
def _exact_ids(pyrender: Any) -> Iterator[None]:
    """Render single-sampled, so ID colours are never blended at edges.

    pyrender hard-codes ``glEnable(GL_MULTISAMPLE)`` for every pass but segmentation and 4x
    multisampled framebuffers, and its segmentation pass costs one draw call per node
    (measured: ~0.3 ms per rect). A FLAT pass of one merged mesh, with multisampling off and
    single-sample framebuffers (a quarter of the fill and no resolve on the software
    rasteriser), gives the same exact IDs in one draw call. Scoped to our own render calls.
    """
    module = pyrender.renderer
    gl_enable, gl_disable = module.glEnable, module.glDisable
    storage = module.glRenderbufferStorageMultisample
    multisample = module.GL_MULTISAMPLE

    def enable(cap: int) -> None:
        (gl_disable if cap == multisample else gl_enable)(cap)

    def single_sample(target: int, samples: int, fmt: int, width: int, height: int) -> None:
        storage(target, 0, fmt, width, height)

    module.glEnable = enable
    module.glRenderbufferStorageMultisample = single_sample
    try:
        yield
    finally:
        module.glEnable = gl_enable
        module.glRenderbufferStorageMultisample = storage


class _Reader:
    """Our renderers' replacement for pyrender's framebuffer read-back.

    pyrender always reads and linearises depth with boolean indexing (measured ~11 ms at
    640 x 480); we need depth only when the person is drawn (rect depth is computed exactly from
    the planes). Reads the single-sample draw buffer directly: RGBA ids, depth on request.
    """

    def __init__(self, gl_renderer: Any) -> None:
        self.gl_renderer = gl_renderer
        self.want_depth = False

    def __call__(self, scene: Any, flags: int) -> tuple[NDArray[np.int32], F32 | None]:
        from OpenGL import GL

        r = self.gl_renderer
        w, h = r._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, r._main_fb_ms)
        buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
        # RGBA bytes as little-endian words: the 24-bit code is the low three bytes
        rgba = np.frombuffer(buf, dtype="<u4").reshape(h, w)[::-1]
        ids = (rgba & 0xFFFFFF).astype(np.int32) - 1
        depth = None
        if self.want_depth:
            buf = GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT)
            raw = np.frombuffer(buf, dtype=np.float32).reshape(h, w)[::-1]
            cam = scene.main_camera_node.camera
            n, f = cam.znear, cam.zfar
            ndc = 2.0 * raw - 1.0
            with np.errstate(divide="ignore"):
                depth = np.where(raw < 1.0, 2.0 * n * f / (f + n - ndc * (f - n)),
                                 0.0).astype(np.float32)
        return ids, depth


def _encode_ids(ids: NDArray[np.int64]) -> F32:
    """RGBA float colours (k/255, exact in 8 bits) encoding ``ids + 1`` in 24 bits."""
    code = np.asarray(ids, dtype=np.int64) + 1
    rgb = np.stack([code & 255, (code >> 8) & 255, (code >> 16) & 255], -1)
    return np.concatenate([rgb / 255.0, np.ones(rgb.shape[:-1] + (1,))], -1).astype(np.float32)


# ----------------------------------------------------------------------------- visibility
@dataclass(frozen=True)
class PersonGeometry:
    """The person for a visibility pass: bounding boxes and a mesh made only when needed.

    The person normally stands in the hidden space, out of sight; :meth:`SceneRenderer.
    visibility` first renders without them and builds/uploads the mesh only if one of the
    ``boxes`` (P, 2, 3) -- (lo, hi) per body part, world frame -- can show in front of the
    scene (a conservative depth test), which saves most frames the cost. ``mesh()`` returns
    anything with ``vertices`` (n, 3) and ``faces`` (m, 3), world frame, inside the boxes.
    """

    boxes: F64
    mesh: Callable[[], Any]

    def corners(self) -> F64:
        """The 8 corners of every box (P, 8, 3)."""
        b = np.asarray(self.boxes, dtype=float).reshape(-1, 2, 3)
        idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        return np.where(idx[None] == 0, b[:, :1], b[:, 1:])


@dataclass(frozen=True)
class Visibility:
    """What each pixel of one view sees.

    ``ids``: rect index into ``scene.rects``, ``len(scene.rects)`` for the person, -1 nothing;
    ``depth``: z-depth in the OpenCV camera frame (m), 0 for nothing; ``a``/``b``: wall
    coordinates (m) of rect pixels (undefined elsewhere); ``plane_ids``: the rect's plane ID
    (-1 for the person, nothing, and rects without a plane).
    """

    ids: NDArray[np.int32]
    depth: F32
    a: F32
    b: F32
    plane_ids: NDArray[np.int32]


#: Off-screen renderers, one per image size, shared by the whole process and never deleted:
#: pyrender's EGL platform calls eglTerminate on the (shared, default) display when one is
#: deleted, which kills every other live context. Their GL objects go when the process ends.
_OFFSCREEN: dict[tuple[int, int], Any] = {}

#: Any thread may render (the closed loop renders its next frame on a thread of its own while
#: perception runs): one GL call sequence at a time, and each leaves no context current, since
#: an EGL context current in one thread cannot be made current in another.
_GL_LOCK = threading.RLock()


def _release_context(renderer: Any) -> None:
    """Make the renderer's EGL context current in no thread (pyrender's EGL platform leaves
    it current and has no way to undo that); a no-op for other platforms."""
    platform = getattr(renderer, "_platform", None)
    display = getattr(platform, "_egl_display", None)
    if display is None:
        return
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

    eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)


def _offscreen(pyrender: Any, width: int, height: int) -> Any:
    key = (width, height)
    if key not in _OFFSCREEN:
        try:
            renderer = pyrender.OffscreenRenderer(width, height)
            renderer._renderer._read_main_framebuffer = _Reader(renderer._renderer)
            _release_context(renderer)
            _OFFSCREEN[key] = renderer
        except Exception as err:  # noqa: BLE001 -- EGL device/context failures surface here
            raise RenderError(f"cannot create a headless EGL renderer ({err}); install the "
                              f"Debian packages {EGL_PACKAGES}") from None
    return _OFFSCREEN[key]


class _View:
    """One image size: the shared off-screen renderer and this scene's own pyrender scene
    (GL objects belong to one context, so each size gets its own copy of the meshes)."""

    def __init__(self, pyrender: Any, width: int, height: int, mesh: Any,
                 znear: float, zfar: float) -> None:
        self.renderer = _offscreen(pyrender, width, height)
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0, 0, 0])
        self.scene.add(mesh)
        self.camera = self.scene.add(pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear, zfar))
        self.person: Any = None


class SceneRenderer:
    """Visibility and radiance images of a :class:`sim.scene.Scene` for any pinhole camera.

    Keeps one off-screen renderer per image size alive and precomputes per-camera rays.
    """

    def __init__(self, scene: Scene, znear_m: float = 0.05, zfar_m: float = 100.0) -> None:
        self._pr = import_pyrender()
        self.scene = scene
        self.rects: list[Rect] = list(scene.rects)
        self.person_id = len(self.rects)
        self.znear, self.zfar = float(znear_m), float(zfar_m)
        n = len(self.rects)
        # Per-rect frames as arrays, for the vectorised ray-plane intersection.
        self._origin = np.array([r.origin for r in self.rects]).reshape(n, 3)
        self._u = np.array([r.u for r in self.rects]).reshape(n, 3)
        self._v = np.array([r.v for r in self.rects]).reshape(n, 3)
        self._n = np.array([r.normal for r in self.rects]).reshape(n, 3)
        self._plane = np.array([r.plane_id for r in self.rects] + [-1, -1], dtype=np.int32)
        self._mesh = self._rect_mesh()
        self._views: dict[tuple[int, int], _View] = {}
        self._rays: dict[PinholeCamera, F64] = {}

    # -- GL side
    def _rect_mesh(self) -> Any:
        pr = self._pr
        corners = np.concatenate([r.corners for r in self.rects]).astype(np.float32)
        quads = 4 * np.arange(len(self.rects))[:, None]
        faces = np.concatenate([quads + [0, 1, 2], quads + [0, 2, 3]]).astype(np.uint32)
        colors = _encode_ids(np.repeat(np.arange(len(self.rects)), 4))
        material = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0])
        prim = pr.Primitive(positions=corners, indices=faces, color_0=colors,
                            material=material, mode=pr.constants.GLTF.TRIANGLES)
        return pr.Mesh([prim], name="rects")

    def _person_mesh(self, mesh: Any) -> Any:
        pr = self._pr
        vertices = np.asarray(mesh.vertices, dtype=np.float32)
        colors = _encode_ids(np.full(len(vertices), self.person_id))
        material = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0])
        prim = pr.Primitive(positions=vertices, indices=np.asarray(mesh.faces, dtype=np.uint32),
                            color_0=colors, material=material, mode=pr.constants.GLTF.TRIANGLES)
        return pr.Mesh([prim], name="person")

    def _view(self, width: int, height: int) -> _View:
        key = (width, height)
        if key not in self._views:
            self._views[key] = _View(self._pr, width, height, self._mesh, self.znear, self.zfar)
            # The merged mesh is now bound to that view's context; build a fresh one for the next.
            self._mesh = self._rect_mesh()
        return self._views[key]

    def rays(self, camera: PinholeCamera) -> F64:
        """The camera's per-pixel rays (height, width, 3), z = 1 (cached)."""
        if camera not in self._rays:
            self._rays[camera] = camera.rays()
        return self._rays[camera]

    def render_ids(self, camera: PinholeCamera, world_from_camera: F64,
                   person_mesh: Any | None = None, depth: bool = True
                   ) -> tuple[NDArray[np.int32], F32 | None]:
        """Raw GL pass: (ids, GL z-depth or None) for an OpenCV ``world_from_camera`` pose.
        Thread-safe (one GL pass at a time in the process)."""
        with _GL_LOCK:
            return self._render_ids(camera, world_from_camera, person_mesh, depth)

    def _render_ids(self, camera: PinholeCamera, world_from_camera: F64,
                    person_mesh: Any | None, depth: bool
                    ) -> tuple[NDArray[np.int32], F32 | None]:
        view = self._view(camera.width, camera.height)
        pr = self._pr
        cam = view.camera.camera
        cam.fx, cam.fy, cam.cx, cam.cy = pyrender_intrinsics(camera)
        view.scene.set_pose(view.camera, opengl_from_opencv_pose(world_from_camera))
        if view.person is not None:
            view.scene.remove_node(view.person)
            view.person = None
        if person_mesh is not None:
            view.person = view.scene.add(self._person_mesh(person_mesh))
        flags = pr.RenderFlags.FLAT
        try:
            view.renderer._renderer._read_main_framebuffer.want_depth = depth
            with _exact_ids(pr):
                ids, gl_depth = view.renderer.render(view.scene, flags)
        except RenderError:
            raise
        except Exception as err:  # noqa: BLE001 -- any GL/EGL failure becomes a RenderError
            raise RenderError(f"off-screen rendering failed ({err}); check the EGL driver "
                              f"(Debian packages {EGL_PACKAGES})") from None
        finally:
            _release_context(view.renderer)
        return ids, gl_depth

    def visibility(self, camera: PinholeCamera, world_from_camera: F64,
                   person: PersonGeometry | Any | None = None) -> Visibility:
        """Per-pixel rect IDs, exact depth, wall coordinates and plane IDs of one view.

        ``person`` is a :class:`PersonGeometry` (rendered only if it may be seen), a mesh
        (always rendered) or None.
        """
        mesh = None if isinstance(person, PersonGeometry) else person
        ids, gl_depth = self.render_ids(camera, world_from_camera, mesh, depth=mesh is not None)
        vis = self._geometry(camera, world_from_camera, ids, gl_depth)
        if isinstance(person, PersonGeometry) and self._may_see(camera, world_from_camera,
                                                                person, vis.depth):
            ids, gl_depth = self.render_ids(camera, world_from_camera, person.mesh())
            vis = self._geometry(camera, world_from_camera, ids, gl_depth)
        return vis

    def _geometry(self, camera: PinholeCamera, world_from_camera: F64,
                  ids: NDArray[np.int32], gl_depth: F32 | None) -> Visibility:
        """Exact depth and wall coordinates of rect pixels; GL depth for the person's."""
        T = np.asarray(world_from_camera, dtype=float)
        R, c = T[:3, :3], T[:3, 3]
        # Per rect, in the camera frame: pixel ray r = (x, y, 1) meets the rect's plane at
        # t = (n.o - n.c) / (n_cam . r), and t IS the z-depth since r_z = 1; the wall coordinates
        # are a = (c - o).u + t (u_cam . r), likewise b.
        rel = c - self._origin
        table = np.concatenate([self._n @ R, self._u @ R, self._v @ R,
                                np.stack([-np.einsum("ij,ij->i", self._n, rel),
                                          np.einsum("ij,ij->i", self._u, rel),
                                          np.einsum("ij,ij->i", self._v, rel)], -1)], 1)
        shape = ids.shape
        depth = np.empty(shape, np.float32)
        a, b = np.empty(shape, np.float32), np.empty(shape, np.float32)
        plane_ids = np.empty(shape, np.int32)
        has_gl = gl_depth is not None
        _geometry_kernel(ids, np.ascontiguousarray(table), self._plane, camera.fx, camera.fy,
                         camera.cx, camera.cy, self.person_id,
                         gl_depth if has_gl else np.zeros((1, 1), np.float32), has_gl,
                         depth, a, b, plane_ids)
        return Visibility(ids, depth, a, b, plane_ids)

    def _may_see(self, camera: PinholeCamera, world_from_camera: F64, person: PersonGeometry,
                 depth: F32) -> bool:
        """False only if no pixel ray enters a box before it meets the scene.

        Per box: the pixels of its projected rectangle, a slab test of their rays against the
        box, and the entry depth compared with the scene's depth (1 mm margin for the depth
        buffer's precision). Exact for the boxes, so conservative for the body inside them.
        """
        T = np.asarray(world_from_camera, dtype=float)
        R, c = T[:3, :3], T[:3, 3]
        boxes = np.asarray(person.boxes, dtype=float).reshape(-1, 2, 3)
        p = (person.corners() - c) @ R  # (P, 8, 3) in the camera frame
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = camera.fx * p[..., 0] / z + camera.cx
            v = camera.fy * p[..., 1] / z + camera.cy
        rays = self.rays(camera)
        for k in range(len(p)):
            if np.all(z[k] <= self.znear):
                continue  # wholly behind the near plane
            if np.any(z[k] <= self.znear):
                return True  # straddles the camera plane: no safe projection
            c0 = int(max(np.floor(u[k].min()), 0))
            c1 = int(min(np.ceil(u[k].max()), camera.width - 1))
            r0 = int(max(np.floor(v[k].min()), 0))
            r1 = int(min(np.ceil(v[k].max()), camera.height - 1))
            if c0 > c1 or r0 > r1:
                continue
            d = rays[r0:r1 + 1, c0:c1 + 1] @ R.T  # world directions, parameter = z-depth
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (boxes[k, 0] - c) / d, (boxes[k, 1] - c) / d
            enter = np.nanmax(np.minimum(t0, t1), axis=-1)
            leave = np.nanmin(np.maximum(t0, t1), axis=-1)
            scene = depth[r0:r1 + 1, c0:c1 + 1]
            hit = (enter <= leave) & (leave > 0)
            if np.any(hit & ((scene <= 0) | (enter < scene + 1e-3))):
                return True
        return False

    def close(self) -> None:
        """Drop this scene's views (the shared renderers stay alive for the process)."""
        self._views.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- radiance
@dataclass(frozen=True)
class TextureLayout:
    """Where each rect's texels sit in one flat (texels, 3) array and how to look them up:
    ``offset[k]`` the first texel of rect k, ``const[k]`` its lookup constants (texels per
    metre along a, along b, height, last column, last row, columns)."""

    offset: NDArray[np.int64]
    const: F64

    @classmethod
    def of(cls, rects: list[Rect], shapes: list[tuple[int, int]]) -> TextureLayout:
        """The layout of textures of (rows, cols) ``shapes``, concatenated in rect order."""
        sizes = [rows * cols for rows, cols in shapes]
        offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        const = np.array([[cols / r.size[0], rows / r.size[1], r.size[1], cols - 1.0,
                           rows - 1.0, cols] for r, (rows, cols) in zip(rects, shapes,
                                                                        strict=True)])
        return cls(offset, const.reshape(-1, 6))


class DetailTextures(dict):
    """:func:`detail_textures`' result: rect index -> (flat detail texels, lookup constants),
    which also packs itself once into one flat array for :func:`compose_radiance`."""

    _packed: tuple | None = None

    def packed(self, n_rects: int) -> tuple:
        """All rects' detail pyramids and weights packed (see :func:`_pack_detail`)."""
        if self._packed is None or len(self._packed[1]) != n_rects:
            self._packed = _pack_detail(self, n_rects)
        return self._packed


def _pack_detail(detail: Mapping[int, tuple], n_rects: int) -> tuple:
    """All rects' detail pyramids and texel weights in flat arrays: (texels (D, 3), offset
    (R, L) of each level, lookup constants (R * L, 6) of each level, levels (R,) -- 0 for
    no detail --, weights (M, 3), weight offset (R,), weight grid (R, 2) rows and columns,
    (0, 0) for none)."""
    entries = {k: e for k, e in sorted(detail.items()) if len(e[0]) > 1}
    pyramids = {k: detail_pyramid(e[0], e[1]) for k, e in entries.items()}
    depth = max((len(p) for p in pyramids.values()), default=1)
    offset = np.zeros((n_rects, depth), np.int64)
    const = np.zeros((n_rects * depth, 6))
    levels = np.zeros(n_rects, np.int64)
    parts, n = [np.ones((1, 3), np.float32)], 1
    for k, pyramid in pyramids.items():
        levels[k] = len(pyramid)
        for lvl, (tex, c) in enumerate(pyramid):
            offset[k, lvl], const[k * depth + lvl] = n, c
            parts.append(tex)
            n += len(tex)
    woff = np.zeros(n_rects, np.int64)
    wshape = np.zeros((n_rects, 2))
    wparts, m = [np.ones((1, 3), np.float32)], 1
    for k, e in entries.items():
        w = np.asarray(e[2], np.float32)
        woff[k], wshape[k] = m, w.shape[:2]
        wparts.append(w.reshape(-1, 3))
        m += w.shape[0] * w.shape[1]
    return (np.concatenate(parts), offset, const, levels, np.concatenate(wparts), woff,
            wshape)


#: Most levels of a detail pyramid (a 2048-texel side halves to one texel in 11).
MAX_DETAIL_LEVELS = 12


def detail_pyramid(tex: F32, const: F64) -> list[tuple[F32, F64]]:
    """A flat detail texture's mip pyramid: level 0 as given, each next one its 2 x 2 area
    mean (cv2 INTER_AREA, odd sides rounded up), down to one texel or
    ``MAX_DETAIL_LEVELS``; each level as (flat texels, lookup constants).

    Why: a camera pixel integrates the radiance over its footprint on the wall; a point
    sample of a texture finer than the footprint aliases. At 6-9 m a 256-px camera's pixel
    covers ~4 cm of wall, four 1 cm texels of a brick or poster texture: with point samples,
    a 25 cm patch of wall changed by ~5 % from one viewpoint to the next, five times the
    hidden person's signal. Sampling the level whose texels match the footprint (GL's
    mipmapping) keeps the area mean.
    """
    cols = int(const[5])
    rows = len(tex) // cols
    width_m = cols / const[0]  # the rect's size along a
    h = float(const[2])
    img = np.asarray(tex, np.float32).reshape(rows, cols, 3)
    out = [(np.ascontiguousarray(img).reshape(-1, 3), np.asarray(const, float))]
    while (rows > 1 or cols > 1) and len(out) < MAX_DETAIL_LEVELS:
        rows, cols = (rows + 1) // 2, (cols + 1) // 2
        img = cv2.resize(img, (cols, rows), interpolation=cv2.INTER_AREA).reshape(rows, cols, 3)
        c = np.array([cols / width_m, rows / h, h, cols - 1.0, rows - 1.0, cols])
        out.append((np.ascontiguousarray(img, np.float32).reshape(-1, 3), c))
    return out


class RadianceAtlas:
    """The per-rect radiance textures of one instant, looked up bilinearly per pixel.

    Texel (i, j) of a rect of size (w, h) with (rows, cols) texels has its centre at wall
    coordinates a = (j + 0.5) w / cols, b = h - (i + 0.5) h / rows (row 0 at the top); lookups
    clamp to the edge texels. A rect missing from ``textures`` shows its own emission
    (zero for non-emitters). ``flat = (texels, layout)`` gives all rects' textures as one
    flat array (the light transport's own, :class:`TextureLayout`): used in place, no copy.
    Otherwise the textures of the rects in view are packed per view (measured: packing a
    default scene's every texture per frame costs more than the rest of a frame).
    """

    def __init__(self, rects: list[Rect], textures: Mapping[str, NDArray] | None = None,
                 detail: Mapping[int, tuple[F32, F64]] | None = None,
                 flat: tuple[F32, TextureLayout] | None = None) -> None:
        self.rects = rects
        self.textures = textures or {}
        self.detail = detail or {}
        self.n_rects = len(rects)
        self.flat = flat
        self._detail_packed: tuple | None = None
        self._luminance: tuple | None = None

    def packed(self, visible: NDArray[np.int64]
               ) -> tuple[F32, NDArray[np.int64], F64]:
        """(texels (T, 3), offset (R,), constants (R, 6)) holding at least the rects
        ``visible`` (the others' entries are not to be read)."""
        if self.flat is not None:
            tex, layout = self.flat
            return tex, layout.offset, layout.const
        offset = np.zeros(self.n_rects, np.int64)
        const = np.zeros((self.n_rects, 6))
        parts, n = [np.zeros((1, 3), np.float32)], 1
        for k in visible:
            tex, c = self.texture(int(k))
            offset[k], const[k] = n, c
            parts.append(tex)
            n += len(tex)
        return np.concatenate(parts), offset, const

    def texture(self, k: int) -> tuple[F32, F64]:
        """Rect ``k``'s texels as (rows * cols, 3) float32 and its lookup constants."""
        r = self.rects[k]
        tex = self.textures.get(r.name)
        if tex is None:
            tex = np.asarray(r.emission, dtype=np.float32).reshape(1, 1, 3)
        return _flat_texture(r, tex)

    def luminance_baked(self) -> tuple[F32, NDArray[np.int64], F64, F32]:
        """(luminance of every rect's texels (T,), their offsets (R,) and constants (R, 6),
        luminance of every detail texel (D,)) for :func:`compose_luminance`: baked once, so
        only for an atlas that does not change (the empty room's)."""
        if self._luminance is None:
            tex, off, const = self.packed(np.arange(self.n_rects))
            dtex, doff, dconst, levels, wtex, woff, wshape = self.detail_packed()
            gdetail = np.empty(len(dtex), np.float32)
            _bake_luminance_kernel(tex, off, const, dtex, doff, dconst, levels, wtex,
                                   _weight_base(levels, const, woff, wshape), LUMINANCE,
                                   gdetail)
            self._luminance = (np.ascontiguousarray(tex @ LUMINANCE), off, const, gdetail)
        return self._luminance

    def detail_packed(self) -> tuple:
        """The detail textures packed (see :class:`DetailTextures`)."""
        if isinstance(self.detail, DetailTextures):
            return self.detail.packed(self.n_rects)
        if self._detail_packed is None:
            self._detail_packed = _pack_detail(self.detail, self.n_rects)
        return self._detail_packed


def _flat_texture(rect: Rect, tex: NDArray) -> tuple[F32, F64]:
    """A (rows, cols, 3) texture as flat float32 texels and its lookup constants."""
    tex = np.asarray(tex, dtype=np.float32)
    if tex.ndim != 3 or tex.shape[2] != 3:
        raise ValueError(f"radiance texture of {rect.name!r} must be (rows, cols, 3), "
                         f"got {tex.shape}")
    rows, cols = tex.shape[:2]
    w, h = rect.size
    const = np.array([cols / w, rows / h, h, cols - 1.0, rows - 1.0, cols])
    return np.ascontiguousarray(tex).reshape(-1, 3), const


def detail_textures(rects: list[Rect], grids: Mapping[str, Any]) -> DetailTextures:
    """Per rect, its fine albedo texture and the inverse of its mean over each of the light
    transport's texels: ``k -> (texels, lookup constants, inverse means (rows, cols, 3))``.

    The transport's radiance texels carry the mean albedo texture of each (few-cm) texel:
    ``T = albedo x mean texture x H / pi``. The renderer divides that mean out again before
    it interpolates (``T / mean`` is the smooth ``albedo x H / pi``) and multiplies by the
    fine texture ``D`` (mean 1, static), filtered to the pixel's footprint
    (:func:`detail_pyramid`): rendered radiance = ``(T / mean) x D``, exact at texel centres
    for a uniform irradiance. Why not ``T x (D / mean)``: seen obliquely (a relay wall
    through a doorway) one pixel spans several transport texels, and a point sample of ``T``'s
    texture aliases just as a fine texture's would. ``grids[name]`` needs ``rows``/``cols``.
    """
    from sim.radiosity import texture_mean  # the transport's own texel averaging

    out = DetailTextures()
    for k, r in enumerate(rects):
        grid = grids.get(r.name)
        if r.texture is None or grid is None:
            continue
        tex = np.asarray(r.texture, dtype=float)
        tex = np.broadcast_to(tex if tex.ndim == 3 else tex[..., None], tex.shape[:2] + (3,))
        tr, tc = tex.shape[:2]
        if tr <= grid.rows and tc <= grid.cols:
            continue  # nothing finer than the transport's grid
        mean = texture_mean(r, grid.rows, grid.cols)
        flat, const = _flat_texture(r, tex)
        out[k] = (flat, const, (1.0 / np.maximum(mean, 1e-6)).astype(np.float32))
    return out


def compose_radiance(vis: Visibility, atlas: RadianceAtlas, person_radiance: NDArray | None,
                     background: NDArray | None = None, grey: bool = False) -> F32:
    """The linear radiance image (H, W, 3) in W m^-2 sr^-1 of one view ((H, W, 1) luminance
    when ``grey``).

    Rect pixels gather their texel, person pixels show ``person_radiance`` (3,), pixels that hit
    nothing show ``background`` (the scene's ambient sky radiance; zero when None).
    """
    n = atlas.n_rects
    ids = vis.ids.reshape(-1)
    if atlas.flat is not None:
        visible = np.zeros(0, np.int64)
    else:
        counts = np.bincount(ids + 1, minlength=n + 2)
        visible = np.flatnonzero(counts[1:n + 1])
    tex, off, const = atlas.packed(visible)
    dtex, doff, dconst, levels, wtex, woff, wshape = atlas.detail_packed()
    out = np.empty((ids.size, 1 if grey else 3), dtype=np.float32)
    bg = np.zeros(3, np.float32) if background is None else np.asarray(background, np.float32)
    pr = (np.zeros(3, np.float32) if person_radiance is None
          else np.asarray(person_radiance, np.float32))
    wbase = _weight_base(levels, const, woff, wshape)
    lods = np.empty(vis.ids.shape, np.int32)
    _footprint_kernel(vis.ids, vis.a, vis.b, levels, dconst, doff.shape[1], lods)
    seen = _compose_kernel(ids, vis.a.reshape(-1), vis.b.reshape(-1), lods.reshape(-1), tex,
                           off, const, dtex, doff, dconst, levels, wtex, wbase, n, pr, bg,
                           grey, LUMINANCE, out)
    if seen and person_radiance is None:
        raise ValueError("the person is in view but no person radiance was given")
    return out.reshape(vis.ids.shape + out.shape[1:])


def _weight_base(levels: NDArray, const: F64, woff: NDArray, wshape: F64) -> NDArray[np.int64]:
    """Per rect, where its texel weights start: only where they fit the texture it is drawn
    with (a caller's own textures may have another grid than the transport's); -1: none."""
    fits = (levels > 0) & (wshape[:, 0] == const[:, 4] + 1) & (wshape[:, 1] == const[:, 5])
    return np.where(fits, woff, -1)


def compose_luminance(vis: Visibility, atlas: RadianceAtlas,
                      background: NDArray | None = None) -> F32:
    """The linear luminance image (H, W, 1) of one view of a static atlas (the empty room):
    :func:`compose_radiance` with ``grey=True`` from luminance textures baked once
    (:meth:`RadianceAtlas.luminance_baked`), a third of its texel reads.

    Where a rect has detail it reads the baked product (smooth field x detail texel, at the
    texel centres of the footprint's level) bilinearly, where :func:`compose_radiance`
    multiplies the two fields' bilinear values at the pixel: equal at texel centres, and
    within a fraction of the detail's own contrast between them (tests/sim/test_render.py).
    Measured at 320 x 240 (default scene): 2.0-2.3 against 7.0-7.5 ms per view.
    """
    gtex, off, const, gdetail = atlas.luminance_baked()
    _, doff, dconst, levels, _, _, _ = atlas.detail_packed()
    ids = vis.ids.reshape(-1)
    lods = np.empty(vis.ids.shape, np.int32)
    _footprint_kernel(vis.ids, vis.a, vis.b, levels, dconst, doff.shape[1], lods)
    bg = 0.0 if background is None else float(np.asarray(background, np.float32) @ LUMINANCE)
    out = np.empty(ids.size, np.float32)
    seen = _compose_luminance_kernel(ids, vis.a.reshape(-1), vis.b.reshape(-1),
                                     lods.reshape(-1), gtex, off, const, gdetail, doff, dconst,
                                     levels, atlas.n_rects, bg, out)
    if seen:
        raise ValueError("the person is in view of a static (empty-room) atlas")
    return out.reshape(vis.ids.shape + (1,))


def luminance(radiance: NDArray) -> F32:
    """Grey-scale (H, W, 1) linear luminance of an RGB radiance image."""
    return (np.asarray(radiance, dtype=np.float32) @ LUMINANCE)[..., None]

