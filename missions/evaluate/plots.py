"""PNG figures of an evaluation (matplotlib, Agg backend: headless).

- ``trajectories.png``: ground truth (dashed) and our estimate coloured by its error, for up to
  four trials (the paper's trajectory figure);
- ``comparison.png``: one trial's truth with ours and the baselines (the paper's combined
  figure, top);
- ``ate_over_time.png``: that trial's absolute trajectory error over time per method, and the
  mean over trials against time;
- ``ate_boxplot.png``: per-step ATE pooled over trials, one box per method;
- ``planes.png``: RMSE_x against the number of planes fused (the paper's planes figure).
Every file is written to a temporary name and renamed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

#: Methods drawn in the comparison figures, in order, when they ran.
COMPARED = ("ours", "pacnet2023", "he2022", "tancik2018", "background_centroid", "room_centre")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _label(doc: dict[str, Any], name: str) -> str:
    return doc["methods"].get(name, {}).get("label", name)


def trajectories(doc: dict[str, Any], tr: Any, path: Path, trials: int = 4) -> Path:
    """Truth and our estimate coloured by the error (m)."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    ids = sorted(tr.truth)[:trials]
    fig, axes = plt.subplots(1, len(ids), figsize=(4.2 * len(ids), 4.0), squeeze=False)
    est = tr.estimates.get("ours", {})
    vmax = max((float(np.max(np.linalg.norm(est[i] - tr.truth[i], axis=1))) for i in ids
                if i in est), default=1.0)
    lc = None
    for ax, i in zip(axes[0], ids):
        truth = tr.truth[i]
        ax.plot(truth[:, 0], truth[:, 1], "k--", lw=1.2, label="ground truth")
        if i in est:
            e = est[i]
            err = np.linalg.norm(e - truth, axis=1)
            seg = np.stack([e[:-1], e[1:]], 1)
            lc = LineCollection(seg, cmap="viridis", norm=plt.Normalize(0, vmax), lw=2.0)
            lc.set_array(0.5 * (err[:-1] + err[1:]))
            ax.add_collection(lc)
            rmse = float(np.sqrt(np.mean(err ** 2)))
            ax.set_title(f"trial {i}: RMSE_x {1000 * rmse:.0f} mm")
        centre, size = tr.room[i]
        # the episode records the hidden room's centre and largest side, not its outline
        ax.add_patch(plt.Rectangle(centre - size / 2, size, size, fill=False, ec="0.7", lw=0.8,
                                   ls=":", label="hidden room (centre, largest side)"))
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.autoscale()
    axes[0][0].legend(fontsize=7, loc="best")
    if lc is not None:
        fig.colorbar(lc, ax=axes[0].tolist(), label="error (m)")
    return _save(fig, path)


def comparison(doc: dict[str, Any], tr: Any, path: Path) -> Path:
    """One trial: truth, ours and the baselines."""
    plt = _pyplot()
    i = min(tr.truth)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(tr.truth[i][:, 0], tr.truth[i][:, 1], "k--", lw=1.5, label="ground truth")
    for name in COMPARED:
        e = tr.estimates.get(name, {}).get(i)
        if e is not None:
            ax.plot(e[:, 0], e[:, 1], lw=1.2, label=_label(doc, name))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"trial {i}")
    ax.legend(fontsize=7)
    return _save(fig, path)


def ate_over_time(doc: dict[str, Any], tr: Any, path: Path) -> Path:
    """ATE against time: one trial, and the mean over trials."""
    plt = _pyplot()
    i = min(tr.truth)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for name in COMPARED:
        trials = {t.episode: t for t in tr.errors.get(name, [])}
        if i in trials:
            a.plot(tr.t[i], trials[i].ate_m, lw=1.2, label=_label(doc, name))
        if trials:
            n = min(len(t.ate_m) for t in trials.values())
            mean = np.mean([t.ate_m[:n] for t in trials.values()], axis=0)
            b.plot(tr.t[i][:n] if len(tr.t[i]) >= n else np.arange(n), mean, lw=1.2,
                   label=_label(doc, name))
    a.set_title(f"trial {i}")
    b.set_title(f"mean over {len(tr.truth)} trials")
    for ax in (a, b):
        ax.set_xlabel("time (s)")
        ax.set_ylabel("ATE (m)")
        ax.grid(alpha=0.3)
    a.legend(fontsize=7)
    return _save(fig, path)


def ate_boxplot(doc: dict[str, Any], tr: Any, path: Path) -> Path:
    """Per-step ATE pooled over trials, one box per method."""
    plt = _pyplot()
    names = [n for n in (*COMPARED[:1], "ours_one_plane", "ours_no_velocity",
                         "ours_no_optimisation", "ours_paper_fusion", *COMPARED[1:])
             if tr.errors.get(n)]
    data = [np.concatenate([t.ate_m for t in tr.errors[n]]) for n in names]
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2, 4))
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), [_label(doc, n) for n in names], rotation=30,
                  ha="right", fontsize=8)
    ax.set_ylabel("ATE (m)")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def planes(doc: dict[str, Any], path: Path) -> Path:
    """RMSE_x against the number of planes fused."""
    plt = _pyplot()
    rows = sorted(((int(k), v) for k, v in doc.get("planes", {}).items() if v["rmse_x_mm"]),
                  key=lambda kv: kv[0])
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if rows:
        k = [r[0] for r in rows]
        m = np.array([r[1]["rmse_x_mm"]["mean"] for r in rows])
        s = np.array([r[1]["rmse_x_mm"]["std"] for r in rows])
        ax.errorbar(k, m, yerr=s, marker="s", capsize=3)
    ax.set_xlabel("number of planes")
    ax.set_ylabel("RMSE_x (mm)")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def write_all(doc: dict[str, Any], tr: Any, out: str | Path) -> list[Path]:
    """Every figure into ``out`` (created); returns the files."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not tr.truth:
        return []
    plt = _pyplot()
    files = [trajectories(doc, tr, out / "trajectories.png"),
             comparison(doc, tr, out / "comparison.png"),
             ate_over_time(doc, tr, out / "ate_over_time.png"),
             ate_boxplot(doc, tr, out / "ate_boxplot.png"),
             planes(doc, out / "planes.png")]
    plt.close("all")
    return files
