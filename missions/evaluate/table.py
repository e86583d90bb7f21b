"""Markdown tables of a result document, laid out like the paper's.

- Table 1: baselines, then ours with its ablations, RMSE_x (mm) and RMSE_v (mm/s) as
  mean +- std over trials, with the trials' Cramer-Rao bound beside RMSE_x (the same trials for
  every row) and the ratio RMSE_x / CRB_x; the references close it: the room centre, and the
  room prior (the centre plus the mean offset of the people in the other trials: what can be
  learned about the room without reading the person).
- The planes figure as a table (RMSE_x against the number of planes fused).
- The camera-motion subsets (the paper's figure 7 table).
Velocities marked with a dagger are finite differences of the positions (the method has no
velocity output of its own, which the paper shows as "-").
"""

from __future__ import annotations

from typing import Any


def _pm(stat: dict[str, float] | None, digits: int = 2) -> str:
    if not stat:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _ratio(stat: dict[str, float] | None, crb: dict[str, float] | None) -> str:
    if not stat or not crb or crb["mean"] <= 0:
        return "-"
    return f"{stat['mean'] / crb['mean']:.2f}"


TABLE1_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Baselines", ("pacnet2023", "he2022", "tancik2018", "background_centroid")),
    ("Ours - PathFinder (Synthetic Data)", ("ours_no_velocity", "ours_no_optimisation",
                                            "ours_one_plane", "ours", "ours_paper_fusion",
                                            "ours_no_tracking")),
    ("Reference", ("room_centre", "room_prior")),
)


def table1(doc: dict[str, Any]) -> str:
    """The paper's Table 1 layout with the CRB column."""
    crb = doc.get("crb_x_mm")
    n = doc.get("data", {}).get("episodes", "?")
    lines = [f"Tracking on {n} held-out simulated trials (mean ± std over trials).", "",
             "| | | RMSE_x (mm) | RMSE_v (mm/s) | CRB_x (mm) | RMSE_x / CRB_x |",
             "|---|---|---|---|---|---|"]
    crb_cell = _pm(crb, 1)
    for group, names in TABLE1_GROUPS:
        first = True
        for name in names:
            m = doc["methods"].get(name)
            if m is None:
                continue
            v = _pm(m.get("rmse_v_mm_s"))
            if v != "-" and m.get("velocity") == "finite_difference":
                v += " †"
            label = m.get("label", name)
            if m.get("status", "ok") != "ok":
                label += " (not run)"
            lines.append(f"| {group if first else ''} | {label} | {_pm(m.get('rmse_x_mm'))} | "
                         f"{v} | {crb_cell} | {_ratio(m.get('rmse_x_mm'), crb)} |")
            first = False
    lines.append(f"| Physical limit | Bayesian bound (room prior) | "
                 f"{_pm(doc.get('bcrb_x_mm'), 1)} | {_pm(doc.get('bcrb_v_mm_s'), 1)} ‡ | "
                 f"{crb_cell} | - |")
    lines += ["", "† finite difference of the estimated positions (no velocity output).",
              ("‡ from each bound frame and the step before it (what a difference image "
               "measures), with the room's priors of positions and velocities.")]
    notes = [f"- {name}: {m['status']}" for name, m in doc["methods"].items()
             if m.get("status", "ok") != "ok"]
    if notes:
        lines += ["", "Not run:", *notes]
    return "\n".join(lines)


def planes_table(doc: dict[str, Any]) -> str:
    """RMSE against the number of planes fused (the paper's planes figure)."""
    lines = ["| planes | RMSE_x (mm) | RMSE_v (mm/s) | planes used per step |",
             "|---|---|---|---|"]
    for k, row in sorted(doc.get("planes", {}).items(), key=lambda kv: int(kv[0])):
        lines.append(f"| {k} | {_pm(row.get('rmse_x_mm'))} | {_pm(row.get('rmse_v_mm_s'))} | "
                     f"{row.get('mean_planes_used', 0):.2f} |")
    return "\n".join(lines)


def motion_table(doc: dict[str, Any]) -> str:
    """Ours on each camera-motion subset (the paper's motion table)."""
    lines = ["| camera motion | trials | RMSE_x (mm) | RMSE_v (mm/s) | CRB_x (mm) |",
             "|---|---|---|---|---|"]
    for row in doc.get("motion", {}).values():
        lines.append(f"| {row['label']} | {row['trials']} | {_pm(row.get('rmse_x_mm'))} | "
                     f"{_pm(row.get('rmse_v_mm_s'))} | {_pm(row.get('crb_x_mm'), 1)} |")
    return "\n".join(lines)


def targets_lines(doc: dict[str, Any]) -> str:
    """The issue's targets as measured."""
    t = doc.get("targets", {})
    out = []
    if "best_baseline" in t:
        out.append(f"- ours vs best baseline ({t['best_baseline']}): "
                   f"{t['best_baseline_over_ours']:.2f}x better (target >= 3x: "
                   f"{'met' if t['beats_best_baseline_3x'] else 'MISSED'})")
    p = (t.get("paired") or {}).get("ours_better_than_best_baseline")
    if p:
        out.append(f"  (paired RMSE_x difference ours - {t['best_baseline']}: "
                   f"{p['mean_mm']:+.1f} ± {p['se_mm']:.1f} mm over {p['n']} trials, "
                   f"{'resolved' if p['resolved'] else 'within noise'})")
    if "best_baseline_over_bcrb" in t:
        out.append(f"  (a tracker at the Bayesian bound would be "
                   f"{t['best_baseline_over_bcrb']:.2f}x better than the best baseline)")
    if "ours_over_crb" in t:
        out.append(f"- ours / CRB: {t['ours_over_crb']:.2f} (target <= 2: "
                   f"{'met' if t['within_2x_crb'] else 'MISSED'})")
    if t.get("crb_above_room_centre"):
        out.append("  (the frame-wise CRB exceeds the room-centre RMSE: the frames carry less "
                   "information than the room prior, so this target is met by any answer near "
                   "the centre; the Bayesian bound is the meaningful limit)")
    if "ours_over_bcrb" in t:
        out.append(f"- ours / Bayesian bound: {t['ours_over_bcrb']:.2f}")
    paired = t.get("paired") or {}
    for k, v in (t.get("ablations") or {}).items():
        line = f"- {k.replace('_', ' ')}: {'yes' if v else 'no' if v is not None else '-'}"
        p = paired.get(k)
        if p:
            line += (f" (paired difference {p['mean_mm']:+.1f} ± {p['se_mm']:.1f} mm over "
                     f"{p['n']} trials: {'resolved' if p['resolved'] else 'within noise'})")
        out.append(line)
        r = t.get("velocity_bcrb_over_standing_still")
        if k == "with_velocity_better_than_without" and r is not None:
            out.append(f"  (velocity's Bayesian bound from a frame pair: {r:.3f} of standing "
                       f"still's RMSE_v: no estimator reading two frames can be more than "
                       f"{100 * (1 - r):.1f} % better than answering zero here)")
    return "\n".join(out)


def markdown(doc: dict[str, Any]) -> str:
    """All tables of a result document."""
    return "\n\n".join([
        "## Table 1", table1(doc), "## Number of planes", planes_table(doc),
        "## Camera motion", motion_table(doc), "## Targets", targets_lines(doc)])
