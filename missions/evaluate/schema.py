"""The evaluation's JSON document (the issue's schema) and the targets read from it.

Layout (``pathfinder eval --json``)::

    {"schema": "pathfinder-eval/1",
     "methods": {NAME: {"rmse_x_mm": {"mean", "std", "n"}, "rmse_v_mm_s": {...} | null,
                        "ate_mm": {"mean", "std", "median", "p90", "n"}, "trials",
                        "per_trial_rmse_x_mm", "label", "group", "velocity", "status"}},
     "crb_x_mm": {"mean", "std", "n"} | null, "bcrb_x_mm": ... | null,
     "crb_v_mm_s": ... | null, "bcrb_v_mm_s": ... | null, "crb": {...},
     "planes": {"1": {...}, ..., "10": {...}}, "motion": {SUBSET: {...}},
     "data": {...}, "checkpoint": {...}, "targets": {...}, "seconds"}

``NAME`` covers at least ``REQUIRED_METHODS``; a method that could not run (no trained weights,
no frames in the data) keeps its entry with null figures and a ``status`` saying why.
``group`` is ``ours``, ``baseline`` or ``reference``; ``velocity`` says where its velocity
comes from (``network``: the DPP-T stream, ``kalman``: the tracker's state, ``finite_difference``
of the positions, ``zero``).
"""

from __future__ import annotations

import math
from typing import Any

SCHEMA = "pathfinder-eval/1"

#: The method names the issue fixes, in the order of the paper's Table 1 (baselines first).
REQUIRED_METHODS: tuple[str, ...] = (
    "pacnet2023", "he2022", "tancik2018", "background_centroid", "ours_no_velocity",
    "ours_no_optimisation", "ours_one_plane", "ours", "ours_paper_fusion")
BASELINES: tuple[str, ...] = ("pacnet2023", "he2022", "tancik2018", "background_centroid")

LABELS: dict[str, str] = {
    "pacnet2023": "PAC-Net (Wang et al. 2023)", "he2022": "He et al. 2022",
    "tancik2018": "Tancik et al. 2018", "background_centroid": "Background-subtraction centroid",
    "ours_no_velocity": "w/o velocity", "ours_no_optimisation": "w/o optimisation",
    "ours_one_plane": "One plane", "ours": "All planes", "ours_paper_fusion": "Paper's fusion",
    "ours_no_tracking": "w/o tracking (extra)", "room_centre": "Room centre",
    "room_prior": "Room prior (centre + other trials' mean offset)",
}


class SchemaError(ValueError):
    """A result document does not follow the schema (names the entry)."""


def _stat(value: Any, where: str) -> None:
    if value is None:
        return
    if not isinstance(value, dict) or not {"mean", "std"} <= set(value):
        raise SchemaError(f"{where}: expected {{'mean', 'std'}} or null, got {value!r}")
    for k in ("mean", "std"):
        if not isinstance(value[k], (int, float)) or not math.isfinite(value[k]):
            raise SchemaError(f"{where}.{k}: expected a finite number, got {value[k]!r}")


def validate(doc: dict[str, Any]) -> dict[str, Any]:
    """Check ``doc`` against the schema; returns it, raises ``SchemaError`` naming the entry."""
    if doc.get("schema") != SCHEMA:
        raise SchemaError(f"schema: expected {SCHEMA!r}, got {doc.get('schema')!r}")
    methods = doc.get("methods")
    if not isinstance(methods, dict):
        raise SchemaError("methods: expected an object")
    missing = [m for m in REQUIRED_METHODS if m not in methods]
    if missing:
        raise SchemaError(f"methods: missing {missing}")
    for name, m in methods.items():
        if not isinstance(m, dict):
            raise SchemaError(f"methods.{name}: expected an object")
        for key in ("rmse_x_mm", "rmse_v_mm_s"):
            if key not in m:
                raise SchemaError(f"methods.{name}: lacks {key!r}")
            _stat(m[key], f"methods.{name}.{key}")
        if m.get("rmse_x_mm") is None and m.get("status", "ok") == "ok":
            raise SchemaError(f"methods.{name}: no figures but status 'ok'")
    for key in ("crb_x_mm", "bcrb_x_mm"):
        if key not in doc:
            raise SchemaError(f"lacks {key!r}")
        _stat(doc[key], key)
    for key in ("crb_v_mm_s", "bcrb_v_mm_s"):  # added later: older documents lack them
        _stat(doc.get(key), key)
    for k, v in (doc.get("planes") or {}).items():
        _stat(v.get("rmse_x_mm"), f"planes.{k}.rmse_x_mm")
    for k, v in (doc.get("motion") or {}).items():
        _stat(v.get("rmse_x_mm"), f"motion.{k}.rmse_x_mm")
    return doc


def _mean(doc: dict[str, Any], name: str, key: str = "rmse_x_mm") -> float | None:
    m = doc["methods"].get(name) or {}
    v = m.get(key)
    return None if v is None else float(v["mean"])


def targets(doc: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets, measured: ratios and whether each holds."""
    ours = _mean(doc, "ours")
    base = {b: _mean(doc, b) for b in BASELINES if _mean(doc, b) is not None}
    out: dict[str, Any] = {}
    if ours is not None and base:
        best = min(base, key=base.get)
        ratio = base[best] / ours if ours > 0 else math.inf
        out.update(best_baseline=best, best_baseline_rmse_x_mm=base[best],
                   best_baseline_over_ours=ratio, beats_best_baseline_3x=bool(ratio >= 3.0))
    crb = doc.get("crb_x_mm")
    if ours is not None and crb:
        r = ours / crb["mean"] if crb["mean"] > 0 else math.inf
        out.update(ours_over_crb=r, within_2x_crb=bool(r <= 2.0))
        centre = _mean(doc, "room_centre")
        if centre is not None:
            # A frame-wise bound above the room-centre error says the frames alone carry less
            # information than knowing the room: any answer near the centre is then "within"
            # it, and only the Bayesian bound (room prior) measures how close a tracker gets.
            out["crb_above_room_centre"] = bool(crb["mean"] > centre)
    bcrb = doc.get("bcrb_x_mm")
    if ours is not None and bcrb:
        out.update(ours_over_bcrb=ours / bcrb["mean"] if bcrb["mean"] > 0 else math.inf)
    if bcrb and bcrb["mean"] > 0 and "best_baseline" in out:
        # how far any tracker could beat the best baseline here: one at the Bayesian bound
        out["best_baseline_over_bcrb"] = out["best_baseline_rmse_x_mm"] / bcrb["mean"]
    still = _mean(doc, "room_centre", "rmse_v_mm_s")  # its velocity is zero: standing still
    bcrb_v = doc.get("bcrb_v_mm_s")
    if bcrb_v and still:
        # How much better than "standing still" any estimator reading a frame pair could be:
        # near 1, the velocity ablation has nothing to show on these data.
        out["velocity_bcrb_over_standing_still"] = bcrb_v["mean"] / still

    def better(a: str, b: str) -> bool | None:
        x, y = _mean(doc, a), _mean(doc, b)
        return None if x is None or y is None else bool(x < y)

    pairs = {
        "all_planes_better_than_one": ("ours", "ours_one_plane"),
        "with_velocity_better_than_without": ("ours", "ours_no_velocity"),
        "fusion_better_than_averaging": ("ours", "ours_no_optimisation"),
        "weighted_fusion_better_than_averaging_untracked": ("ours_no_tracking",
                                                            "ours_no_optimisation"),
        "ours_better_than_paper_fusion": ("ours", "ours_paper_fusion"),
        "ours_better_than_room_centre": ("ours", "room_centre"),
        "ours_better_than_room_prior": ("ours", "room_prior"),
        "ours_better_than_best_baseline": ("ours", out.get("best_baseline", "")),
    }
    out["paired"] = {k: paired_difference(doc, a, b) for k, (a, b) in pairs.items()}
    out["ablations"] = {
        "all_planes_better_than_one": better("ours", "ours_one_plane"),
        "with_velocity_better_than_without": better("ours", "ours_no_velocity"),
        "fusion_better_than_averaging": better("ours", "ours_no_optimisation"),
        "weighted_fusion_better_than_averaging_untracked": better("ours_no_tracking",
                                                                  "ours_no_optimisation"),
        "ours_better_than_paper_fusion": better("ours", "ours_paper_fusion"),
        "ours_better_than_room_centre": better("ours", "room_centre"),
        "ours_better_than_room_prior": better("ours", "room_prior"),
    }
    return out


def paired_difference(doc: dict[str, Any], a: str, b: str) -> dict[str, Any] | None:
    """Per-trial RMSE_x of ``a`` minus ``b`` (mm) over the trials both ran: mean, its standard
    error and whether it is resolved (|mean| > 2 standard errors). The methods run on the same
    trials, so the paired difference is far less noisy than comparing the two means."""
    ma, mb = doc["methods"].get(a) or {}, doc["methods"].get(b) or {}
    xa, xb = ma.get("per_trial_rmse_x_mm"), mb.get("per_trial_rmse_x_mm")
    if not xa or not xb or len(xa) != len(xb):
        return None
    import numpy as np

    d = np.asarray(xa, float) - np.asarray(xb, float)
    if len(d) < 2:
        return None  # one trial has no spread to judge a difference by
    se = float(d.std(ddof=1) / math.sqrt(len(d)))
    return {"mean_mm": float(d.mean()), "se_mm": se, "n": len(d),
            "resolved": bool(abs(float(d.mean())) > 2 * se)}
