"""The error budget of the relay walls' relative change: what the person changes, and what
else does, on the cells of the walls MPP-T reads.

At a simulated step the front-end rectifies the noisy colour frame and compares each wall
with its causal running background (``PlanePatch.relative``, perception/planes/background.py).
The simulator can also render the same step without noise, with and without the person, and
the front-end rectifies those onto the same walls (``PlanesFrontend.rectify_onto``). On square
wall cells of ``cell_m`` (in the wall's own frame, so a cell is the same piece of wall in
every view) this gives, as RMS over the cells seen:

- ``signal``: the person's true relative change, ``E_with / E_without - 1`` (noise-free);
- ``sensor``: the error of the measured change against the true empty room at the same pose,
  ``image / E_without - 1 - signal``: shot and read noise and 8-bit quantisation -- all an
  observer who knew the empty room (the Cramer-Rao bound's observer, sim/crb.py) would face;
- ``background``: the error of the pipeline's change, ``relative - signal``: what MPP-T
  actually reads, beyond the person's effect;
- ``nuisance``: the causal relative change of the noise-free empty room itself (a second
  running background fed with ``E_without``): what the camera's motion alone makes of static
  walls (their texture resampled from another viewpoint), with no person and no noise.

With ``probe`` on, the budget also keeps, per step, the ``signal``, the ``clean`` change (the
noise-free view with the person against its own causal running background: what the
pipeline would read with a perfect camera and exact poses) and the pipeline's ``relative``
change on cells fixed in the *world* (``cell_m`` squares on each wall plane, so
the same piece of the building in every episode of a scenario) for :func:`ridge_probe`: how
well a regressor trained on those cells reads the person's position from the change the
bound's observer sees and from the change the network sees (``pathfinder bench signal
--probe``).

A cell counts where it is covered to ``min_cover`` by pixels valid in all of them, with a
background in both running backgrounds (the pipeline's marks none by a ``relative`` of 0). ``E`` is the sensor's noise-free
linear signal (``SensorModel.signal``) flat-fielded as the front-end flat-fields the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
TERMS: tuple[str, ...] = ("signal", "sensor", "background", "nuisance")
#: The probe's feature sets (see the module's doc).
PROBED: tuple[str, ...] = ("signal", "clean", "pipeline")


def cell_means(image: NDArray, valid: NDArray[np.bool_], grid: Any, cell_px: int,
               min_cover: float) -> tuple[F64, NDArray[np.int64], NDArray[np.int64]]:
    """Means over ``cell_px`` square cells of a rectified image (channels averaged) where the
    valid pixels cover at least ``min_cover`` of the cell: (means, v-cell, u-cell), the cell
    indices counted on the wall's anchor (``WallGrid``), so the same in every view."""
    a = np.asarray(image, np.float64)
    if a.ndim == 3:
        a = a.mean(-1)
    rows, cols = a.shape
    # the anchor's cell boundaries: u index c0 + j, v index r1 - 1 - i (row 0 is the top)
    u = grid.c0 + np.arange(cols)
    v = grid.r1 - 1 - np.arange(rows)
    cu, cv = np.floor_divide(u, cell_px), np.floor_divide(v, cell_px)
    key_u, inv_u = np.unique(cu, return_inverse=True)
    key_v, inv_v = np.unique(cv, return_inverse=True)
    idx = (inv_v[:, None] * len(key_u) + inv_u[None, :]).ravel()
    w = np.asarray(valid, bool).ravel().astype(np.float64)
    n = len(key_u) * len(key_v)
    count = np.bincount(idx, w, n)
    total = np.bincount(idx, a.ravel() * w, n)
    keep = count >= min_cover * cell_px * cell_px
    k = np.nonzero(keep)[0]
    return total[k] / count[k], key_v[k // len(key_u)], key_u[k % len(key_u)]


def world_cells(image: NDArray, valid: NDArray[np.bool_], world_from_plane: F64, res: float,
                cell_m: float, min_cover: float) -> dict[tuple[int, ...], float]:
    """Means of a rectified image (channels averaged) over world-fixed cells of its wall:
    key (normal axis, wall offset in dm, cell along the wall's horizontal world axis, cell in
    z), kept where the valid pixels cover ``min_cover`` of a cell. The wall frame is
    ``world_from_plane`` (origin at the grid's bottom-left corner, u along, v up)."""
    a = np.asarray(image, np.float64)
    if a.ndim == 3:
        a = a.mean(-1)
    r, c = np.nonzero(valid)
    if len(r) == 0:
        return {}
    T = np.asarray(world_from_plane, float)
    rows = a.shape[0]
    pts = (T[:3, 3][None] + np.outer((c + 0.5) * res, T[:3, 0])
           + np.outer((rows - r - 0.5) * res, T[:3, 1]))
    normal = int(np.argmax(np.abs(T[:3, 2])))
    along = int(np.argmax(np.abs(T[:3, 0])))
    offset = round(float(pts[0, normal]) * 10)  # dm: a detected wall's offset jitters
    iu = np.floor(pts[:, along] / cell_m).astype(np.int64)
    iz = np.floor(pts[:, 2] / cell_m).astype(np.int64)
    keys, inv = np.unique(np.stack([iu, iz], 1), axis=0, return_inverse=True)
    inv = inv.ravel()
    count = np.bincount(inv, minlength=len(keys))
    total = np.bincount(inv, a[r, c], minlength=len(keys))
    keep = count >= min_cover * (cell_m / res) ** 2
    return {(normal, offset, int(k[0]), int(k[1])): float(total[i] / count[i])
            for i, k in enumerate(keys) if keep[i]}


def ridge_probe(X: F64, Y: F64, groups: NDArray, lambdas: tuple[float, ...] = (
        1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0), folds: int = 5, seed: int = 0
                ) -> dict[str, Any]:
    """Ridge regression from feature rows ``X`` to targets ``Y`` (n, d), cross-validated with
    whole groups (episodes) held out: the RMS of the target's error (Euclidean over its d
    components) per ``lambda``, the best of them, and the error of predicting the training
    folds' mean. The best lambda is chosen on the same folds (slightly optimistic, equally so
    for every feature set compared)."""
    X, Y, groups = np.asarray(X, float), np.asarray(Y, float), np.asarray(groups)
    ug = np.unique(groups)
    if len(ug) < folds:
        raise ValueError(f"the probe needs at least {folds} episodes, got {len(ug)}")
    order = np.random.default_rng(seed).permutation(ug)
    parts = np.array_split(order, folds)
    err = {lam: [] for lam in lambdas}
    base = []
    for part in parts:
        te = np.isin(groups, part)
        tr = ~te
        A = np.c_[X[tr], np.ones(tr.sum())]
        B = np.c_[X[te], np.ones(te.sum())]
        # The same ridge solution in its primal (d x d) or dual (n x n) form, the smaller.
        dual = A.shape[0] < A.shape[1]
        G = A @ A.T if dual else A.T @ A
        rhs = Y[tr] if dual else A.T @ Y[tr]
        for lam in lambdas:
            sol = np.linalg.solve(G + lam * np.eye(G.shape[0]), rhs)
            W = A.T @ sol if dual else sol
            err[lam].append(np.sum((B @ W - Y[te]) ** 2, 1))
        base.append(np.sum((Y[te] - Y[tr].mean(0)) ** 2, 1))
    rmse = {lam: math.sqrt(float(np.mean(np.concatenate(e)))) for lam, e in err.items()}
    best = min(rmse, key=rmse.get)
    return {"rmse": rmse[best], "lambda": best, "by_lambda": rmse,
            "mean_rmse": math.sqrt(float(np.mean(np.concatenate(base))))}


@dataclass
class CellBudget:
    """Accumulates the budget over simulated steps (see the module's doc)."""

    cell_m: float = 0.25
    min_cover: float = 0.8
    #: Per term, the cell values of the committed episodes.
    values: dict[str, list[float]] = field(default_factory=lambda: {t: [] for t in TERMS})
    episodes: int = 0
    #: Keep the world-cell rows for ``ridge_probe`` (see the module's doc).
    probe: bool = False
    #: Per committed episode (in commit order): step time -> {"signal", "clean",
    #: "pipeline"}: world cell key -> mean relative change.
    rows: list[dict[float, dict[str, dict[tuple[int, ...], float]]]] = field(
        default_factory=list)
    _pending: dict[str, list[float]] = field(default_factory=dict, repr=False)
    _pending_rows: dict[float, Any] = field(default_factory=dict, repr=False)
    _empty: Any = field(default=None, repr=False)
    _clean: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and 0 < self.min_cover <= 1):
            raise ValueError(f"need cell_m > 0 and 0 < min_cover <= 1, got {self.cell_m}, "
                             f"{self.min_cover}")

    def begin(self, frontend: Any) -> None:
        """Start an episode (or a redraw of one): drop what was pending, new empty background."""
        from perception.planes.background import WallBackgrounds

        self._pending = {t: [] for t in TERMS}
        self._pending_rows = {}
        self._empty = WallBackgrounds(frontend.options.background)
        self._clean = WallBackgrounds(frontend.options.background)

    def commit(self) -> None:
        """The episode was kept: its cells count."""
        for t in TERMS:
            self.values[t] += self._pending.get(t, [])
        self._pending = {t: [] for t in TERMS}
        if self.probe:
            self.rows.append(self._pending_rows)
        self._pending_rows = {}
        self.episodes += 1

    def add(self, sensor: Any, frontend: Any, result: Any, pose: Any, with_person: Any,
            without: Any) -> None:
        """The cells of one step: ``result`` is what ``frontend`` returned for a simulated
        colour frame at ``pose``, ``with_person`` and ``without`` the noise-free views of that
        step (``SimRig.view``), ``sensor`` the colour camera's (call before the next step's
        ``process``)."""
        if self._empty is None:
            raise RuntimeError("CellBudget.add before begin")
        t = float(result.t)
        expected = {}
        for person, view in ((True, with_person), (False, without)):
            e = frontend.flat_field(np.array(sensor.signal(view.radiance), np.float32))
            expected[person] = frontend.rectify_onto(result, e, pose)
        planes = {p.plane_id: p for p in result.planes}
        for patch in result.patches:
            if patch.relative is None or patch.plane_id not in expected[False]:
                continue
            grid = planes[patch.plane_id].grid
            with_p, v_w = expected[True][patch.plane_id]
            empty, v_e = expected[False][patch.plane_id]
            has_bg = self._empty.covered(patch.plane_id, grid)
            nuisance = self._empty.relative(patch.plane_id, t, empty, v_e, grid)
            # the noise-free view with the person against its own causal background: the
            # pipeline with a perfect camera and exact poses
            clean = self._clean.relative(patch.plane_id, t, with_p, v_w, grid)
            # the pipeline marks "no background yet" by a relative change of exactly 0
            ok = (patch.valid & v_w & v_e & has_bg & (empty.min(-1) > 0)
                  & np.all(patch.relative != 0, -1))
            if not ok.any():
                continue
            safe = np.where(empty > 0, empty, 1.0)
            signal = with_p / safe - 1.0
            terms = {"signal": signal, "sensor": patch.image / safe - 1.0 - signal,
                     "background": patch.relative - signal, "nuisance": nuisance}
            px = max(1, round(self.cell_m / grid.res))
            for name, img in terms.items():
                m, _, _ = cell_means(img, ok, grid, px, self.min_cover)
                self._pending[name] += m.tolist()
            if self.probe:
                row = self._pending_rows.setdefault(t, {n: {} for n in PROBED})
                for name, img in (("signal", signal), ("clean", clean),
                                  ("pipeline", patch.relative)):
                    row[name].update(world_cells(img, ok, patch.world_from_plane, grid.res,
                                                 self.cell_m, self.min_cover))

    def summary(self) -> dict[str, Any]:
        """RMS of each term over the cells (None without cells), the two signal-to-error
        ratios and the cell count."""
        n = len(self.values["signal"])
        rms = {t: (math.sqrt(float(np.mean(np.square(self.values[t])))) if n else None)
               for t in TERMS}

        def ratio(a: str, b: str) -> float | None:
            return rms[a] / rms[b] if n and rms[b] else None

        return {"cell_m": self.cell_m, "cells": n, "episodes": self.episodes,
                **{f"{t}_rms": rms[t] for t in TERMS},
                "snr_known_room": ratio("signal", "sensor"),
                "snr_pipeline": ratio("signal", "background"),
                "nuisance_over_sensor": ratio("nuisance", "sensor")}
