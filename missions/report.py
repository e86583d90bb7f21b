"""Flight reports: ``report.json``, PNG plots and a self-contained HTML page.

A report is made from a :class:`ReportData`: the loop's summary (the keys the closed loop
defines: ``rmse_x_mm``, ``series``, ...), the run's configuration, the drone's paths (VIO,
truth, telemetry), the walls the estimates used and, when known, the floor plan. It is
filled either live -- :class:`ReportRecorder` is a ``Recorder`` that keeps what it needs
during the flight and writes the report when the loop closes it -- or afterwards from a
recording (:func:`report_data_from_recording`); :func:`write_report` writes the files:

- ``report.json``: the summary, plus ``outputs`` (the files of the report) -- the loop's keys
  are kept as they are;
- ``trajectory.png``: the hidden person's estimated and true floor positions (x-y, and x and
  y over time, with each plane's own estimate);
- ``error.png``: the position error over time against the error of always answering the
  hidden space's centre, and the velocity error;
- ``floor_plan.png``: the drone's path over the floor plan, the walls it used (line width by
  the estimation steps that used them) and the hidden space;
- ``vio.png`` (when a true pose exists): the VIO position error over time;
- ``report.html``: one page with the figures table (headline numbers), every plot inlined as
  base64 PNG, the events and the configuration -- nothing outside the file.

Every file is written to a temporary name and renamed, so an interrupted report leaves either
a file or none. Floor-plan walls are the vertical rectangles of the scene (simulation) or, for
a live or replayed flight without a scene, the walls the front-end tracked (their rectified
extents) -- documented in the plot's title.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.recording import PALETTE, jsonable
from missions.recording_api import RunInfo
from missions.sources.base import SourceStep, SourceTruth
from perception.config import Options
from perception.files import atomic_write_bytes
from perception.pipeline import PipelineStep
from perception.types import PoseEstimate

F64 = NDArray[np.float64]

#: The files of a report.
REPORT_JSON, REPORT_HTML = "report.json", "report.html"
PLOTS = ("trajectory", "error", "floor_plan", "vio")


class ReportOptions(Options):
    """What a report holds."""

    plots: bool = True
    html: bool = True
    dpi: int = pydantic.Field(100, ge=30, le=600)
    #: Keep every N-th camera step's poses for the path plots.
    pose_every: int = pydantic.Field(1, ge=1)


# ============================================================================ floor plans
@dataclass(frozen=True)
class FloorWall:
    """A vertical wall on the floor plan: its floor segment ``a`` -> ``b`` (world x, y)."""

    plane_id: int
    a: F64
    b: F64
    relay: bool = False
    name: str = ""


@dataclass(frozen=True)
class FloorPlan:
    """The floor plan of a building: walls and named boxes (x, y extents)."""

    walls: tuple[FloorWall, ...] = ()
    boxes: tuple[tuple[str, F64, F64], ...] = ()

    @classmethod
    def from_scene(cls, scene: Any) -> FloorPlan:
        """The vertical rectangles of a ``sim.scene.Scene`` and its spaces."""
        walls = []
        for r in scene.rects:
            if abs(float(r.normal[2])) > 0.1 or r.kind in ("floor", "ceiling", "light"):
                continue
            xy = np.asarray(r.corners, float)[:, :2]
            d = xy - xy[0]
            k = int(np.argmax(np.linalg.norm(d, axis=1)))
            walls.append(FloorWall(int(r.plane_id), xy[0].copy(), xy[k].copy(), bool(r.relay),
                                   str(r.name)))
        boxes = [("camera_space", scene.camera_space.lo[:2], scene.camera_space.hi[:2]),
                 ("hidden_space", scene.hidden_space.lo[:2], scene.hidden_space.hi[:2])]
        boxes += [(f"opening_{i}", b.lo[:2], b.hi[:2]) for i, b in enumerate(scene.openings)]
        boxes += [(f"obstacle_{i}", b.lo[:2], b.hi[:2]) for i, b in enumerate(scene.obstacles)]
        return cls(tuple(walls), tuple((n, np.asarray(lo, float), np.asarray(hi, float))
                                       for n, lo, hi in boxes))

    def as_dict(self) -> dict[str, Any]:
        """JSON form (recorded as metadata)."""
        return {"walls": [{"plane_id": w.plane_id, "a": w.a.tolist(), "b": w.b.tolist(),
                           "relay": w.relay, "name": w.name} for w in self.walls],
                "boxes": [{"name": n, "lo": lo.tolist(), "hi": hi.tolist()}
                          for n, lo, hi in self.boxes]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FloorPlan:
        """The inverse of :meth:`as_dict`."""
        return cls(tuple(FloorWall(int(w["plane_id"]), np.array(w["a"], float),
                                   np.array(w["b"], float), bool(w.get("relay", False)),
                                   str(w.get("name", ""))) for w in d.get("walls", ())),
                   tuple((str(b["name"]), np.array(b["lo"], float), np.array(b["hi"], float))
                         for b in d.get("boxes", ())))


def wall_segment(world_from_plane: Any, extent_m: Any) -> F64:
    """Floor segment (2, 2) of a tracked wall: its u extent along the wall frame's u axis."""
    T = np.asarray(world_from_plane, float)
    u0, u1 = float(extent_m[0]), float(extent_m[1])
    return np.array([T[:2, 3] + u0 * T[:2, 0], T[:2, 3] + u1 * T[:2, 0]])


# ============================================================================ report data
@dataclass
class ReportData:
    """Everything a report shows."""

    summary: dict[str, Any]
    run: dict[str, Any] = field(default_factory=dict)
    #: Paths of the drone: "vio", "truth", "vehicle" -> (N, 4) rows (t, x, y, z).
    paths: dict[str, F64] = field(default_factory=dict)
    #: Walls tracked: plane ID -> floor segment (2, 2).
    walls: dict[int, F64] = field(default_factory=dict)
    #: Per-plane estimates in the world: rows (t, plane_id, x, y).
    plane_estimates: F64 = field(default_factory=lambda: np.zeros((0, 4)))
    floor_plan: FloorPlan | None = None
    hidden_xy: tuple[F64, F64] | None = None

    def series(self) -> dict[str, F64]:
        """The summary's per-estimation-step series as arrays (NaN where missing)."""
        s = self.summary.get("series") or {}
        t = np.array(s.get("t") or [], float)
        est = np.array(s.get("estimate") or [], float).reshape(-1, 4)
        tru = np.array(s.get("truth") or [], float).reshape(-1, 4)
        veh = np.array(s.get("vehicle") or [], float).reshape(-1, 4)
        return {"t": t, "estimate": est, "truth": tru, "vehicle": veh}


class ReportRecorder:
    """Keeps what the report shows during a flight and writes it at close (a ``Recorder``);
    adds ``outputs`` to the summary."""

    def __init__(self, out_dir: str | Path, options: ReportOptions | None = None,
                 floor_plan: FloorPlan | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.options = options or ReportOptions()
        self.floor_plan = floor_plan
        self._run: dict[str, Any] = {}
        self._hidden: tuple[F64, F64] | None = None
        self._paths: dict[str, list[list[float]]] = {"vio": [], "truth": [], "vehicle": []}
        self._walls: dict[int, F64] = {}
        self._plane_est: list[list[float]] = []
        self._offset = 0.0
        self._n = 0
        self.files: dict[str, str] = {}

    def start(self, run: RunInfo) -> None:
        """Keep the configuration."""
        self._run = run_dict(run)
        self._offset = float(run.clock_offset_s) if math.isfinite(run.clock_offset_s) else 0.0
        hs = run.source.hidden_space_xy
        if hs is not None:
            self._hidden = (np.asarray(hs[0], float), np.asarray(hs[1], float))

    def camera_step(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any) -> None:
        """Keep the poses of every ``pose_every``-th step."""
        self._n += 1
        if (self._n - 1) % self.options.pose_every:
            return
        t = float(step.packet.t)
        if pose is not None:
            self._paths["vio"].append([t, *map(float, pose.world_from_body[:3, 3])])
        tr = step.truth
        if tr is not None and tr.world_from_body is not None:
            self._paths["truth"].append([t, *map(float, np.asarray(tr.world_from_body)[:3, 3])])
        if vehicle is not None:
            self._paths["vehicle"].append([float(vehicle.t) - self._offset,
                                           *map(float, vehicle.position)])

    def estimation_step(self, t: float, result: PipelineStep, truth: SourceTruth | None
                        ) -> None:
        """Keep the walls and the per-plane estimates."""
        from perception.errors import InputError
        from perception.fusion.world import to_world

        if result.planes is not None:
            for tp in result.planes.planes:
                if tp.world_from_plane is not None and tp.grid is not None:
                    g = tp.grid  # the frame's origin is the grid's bottom-left corner
                    self._walls[int(tp.plane_id)] = wall_segment(tp.world_from_plane,
                                                                 (0.0, (g.c1 - g.c0) * g.res))
        for e in result.estimates:
            try:
                w = to_world(e)
            except InputError:
                continue
            self._plane_est.append([float(t), float(e.plane_id), *map(float, w.position)])

    def event(self, t: float, kind: str, message: str = "") -> None:
        """Events come with the summary."""

    def close(self, summary: dict[str, Any]) -> None:
        """Write the report."""
        data = ReportData(summary, self._run,
                          {k: np.array(v, float).reshape(-1, 4) for k, v in self._paths.items()},
                          dict(self._walls), np.array(self._plane_est, float).reshape(-1, 4),
                          self.floor_plan, self._hidden)
        self.files = write_report(self.out_dir, data, self.options)


def flight_recorders(out_dir: str | Path, recording: Any = None,
                     report: ReportOptions | None = None, floor_plan: FloorPlan | None = None
                     ) -> list[Any]:
    """The recorders of a flight, in the order they must close: the MCAP recording (it adds
    ``recording`` to the summary), then the report (``outputs``, report.json, plots, HTML).
    ``recording`` is a ``missions.recording.RecordingOptions`` (None: the defaults)."""
    from missions.recording import McapRecorder

    fp = None if floor_plan is None else floor_plan.as_dict()
    return [McapRecorder(out_dir, recording, fp), ReportRecorder(out_dir, report, floor_plan)]


def run_dict(run: RunInfo) -> dict[str, Any]:
    """The configuration part of a run, as JSON data."""
    from missions.recording import rig_to_dict

    return jsonable({"planner": run.planner, "source": run.source, "options": run.options,
                     "mission": run.mission, "rig": rig_to_dict(run.rig),
                     "clock_offset_s": run.clock_offset_s})


def report_data_from_recording(path: str | Path, summary: dict[str, Any] | None = None
                               ) -> ReportData:
    """The report of a recording (its summary metadata unless ``summary`` is given)."""
    from missions.errors import MissionsError
    from missions.recording import RecordingReader, RecordingTopics

    rec = RecordingReader(path)
    summary = summary if summary is not None else rec.summary
    if summary is None:
        raise MissionsError(f"{path}: the recording has no summary (a truncated or foreign "
                            "file: replay it with `pathfinder replay` to make a report)")
    run = rec.run
    topics = RecordingTopics.model_validate((run.get("recording") or {}).get("topics") or {})
    paths: dict[str, list[list[float]]] = {"vio": [], "truth": [], "vehicle": []}
    names = {topics.vio_pose: "vio", topics.true_pose: "truth", topics.vehicle_pose: "vehicle"}
    walls: dict[int, F64] = {}
    plane_est: list[list[float]] = []
    for m in rec.messages([*names, topics.estimates]):
        if m.topic == topics.estimates:
            d = m.json()
            for w in d["walls"]:
                if "world_from_plane" in w and "extent_m" in w:
                    walls[int(w["plane_id"])] = wall_segment(w["world_from_plane"],
                                                             w["extent_m"][:2])
            for e in d["estimates"]:
                if "world_position" in e:
                    plane_est.append([float(d["t"]), float(e["plane_id"]),
                                      *e["world_position"]])
        else:
            p = m.message.pose.position
            paths[names[m.topic]].append([m.t, p.x, p.y, p.z])
    fp = run.get("floor_plan")
    src = run.get("source") or {}
    hs = src.get("hidden_space_xy")
    return ReportData(summary, {k: run.get(k) for k in ("planner", "source", "options",
                                                        "mission", "rig", "clock_offset_s")},
                      {k: np.array(v, float).reshape(-1, 4) for k, v in paths.items()},
                      walls, np.array(plane_est, float).reshape(-1, 4),
                      None if not fp else FloorPlan.from_dict(fp),
                      None if hs is None else (np.array(hs[0], float), np.array(hs[1], float)))


# ============================================================================ writing
def write_report(out_dir: str | Path, data: ReportData, options: ReportOptions | None = None
                 ) -> dict[str, str]:
    """Write report.json, the plots and the HTML page; returns {what: file name} (also
    stored as ``outputs`` in the summary and in report.json)."""
    o = options or ReportOptions()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {"json": REPORT_JSON}
    pngs: dict[str, bytes] = {}
    if o.plots:
        pngs = render_plots(data, o.dpi)
        for name, png in pngs.items():
            atomic_write_bytes(out / f"{name}.png", png, 0o644)
            files[name] = f"{name}.png"
    if o.html:
        files["html"] = REPORT_HTML
    data.summary["outputs"] = dict(files)
    if o.html:
        atomic_write_bytes(out / REPORT_HTML, render_html(data, pngs).encode("utf-8"), 0o644)
    write_report_json(out, data.summary)
    return files


def write_report_json(out_dir: Path, summary: dict) -> None:
    """``report.json``: the run's summary, atomically."""
    atomic_write_bytes(out_dir / REPORT_JSON, json.dumps(jsonable(summary), indent=1)
                       .encode("utf-8"), 0o644)


# ============================================================================ plots
def render_plots(data: ReportData, dpi: int = 100) -> dict[str, bytes]:
    """The report's PNG plots (name -> PNG bytes); plots without data are left out."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI

    out: dict[str, bytes] = {}
    for name, fn in (("trajectory", _plot_trajectory), ("error", _plot_error),
                     ("floor_plan", _plot_floor_plan), ("vio", _plot_vio)):
        # constrained layout, not bbox_inches="tight": the same fit at half the cost
        fig = Figure(figsize=(10, 4.8) if name != "floor_plan" else (9, 7), dpi=dpi,
                     layout="constrained")
        if fn(fig, data):
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=dpi)
            out[name] = buf.getvalue()
    return out


def _colour(plane_id: int) -> tuple[float, float, float]:
    return PALETTE[int(plane_id) % len(PALETTE)]


def _box(ax: Any, lo: F64, hi: F64, **kw: Any) -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle(tuple(lo), *(np.asarray(hi) - np.asarray(lo)), **kw))


def _plot_trajectory(fig: Any, d: ReportData) -> bool:
    s = d.series()
    if not len(s["t"]):
        return False
    t, est, tru = s["t"], s["estimate"], s["truth"]
    ax = fig.add_subplot(1, 2, 1)
    if d.hidden_xy is not None:
        _box(ax, *d.hidden_xy, fill=True, alpha=0.08, color="tab:red", label="hidden space")
    ax.plot(tru[:, 0], tru[:, 1], "k-", lw=2, label="true")
    ax.plot(est[:, 0], est[:, 1], ".-", color="tab:blue", label="estimated (fused)")
    pe = d.plane_estimates
    for pid in sorted({int(x) for x in pe[:, 1]}):
        sel = pe[:, 1] == pid
        ax.plot(pe[sel, 2], pe[sel, 3], "x", ms=4, alpha=0.6, color=_colour(pid),
                label=f"plane {pid}")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Hidden person: floor position")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    for i, (k, lab) in enumerate(((0, "x"), (1, "y"))):
        a = fig.add_subplot(2, 2, 2 * (i + 1))
        a.plot(t, tru[:, k], "k-", lw=2, label="true")
        a.plot(t, est[:, k], ".-", color="tab:blue", label="estimated")
        a.set_ylabel(f"{lab} (m)")
        a.grid(alpha=0.3)
        if i == 0:
            a.legend(fontsize=7)
            a.set_title("over time")
        else:
            a.set_xlabel("run time (s)")
    return True


def _plot_error(fig: Any, d: ReportData) -> bool:
    s = d.series()
    t, est, tru = s["t"], s["estimate"], s["truth"]
    if not len(t) or not np.any(np.isfinite(tru[:, 0])):
        return False
    ax = fig.add_subplot(2, 1, 1)
    e = np.linalg.norm(est[:, :2] - tru[:, :2], axis=1)
    ax.plot(t, e, ".-", color="tab:blue", label="estimate")
    if d.hidden_xy is not None:
        c = (d.hidden_xy[0] + d.hidden_xy[1]) / 2
        ax.plot(t, np.linalg.norm(tru[:, :2] - c, axis=1), "--", color="tab:gray",
                label="hidden space's centre")
    sm = d.summary
    ax.set_title(f"Position error: RMSE {_num(sm.get('rmse_x_mm'))} mm (centre "
                 f"{_num(sm.get('centre_rmse_x_mm'))} mm)")
    ax.set_ylabel("error (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(2, 1, 2)
    ax.plot(t, np.linalg.norm(est[:, 2:] - tru[:, 2:], axis=1), ".-", color="tab:orange")
    ax.set_title(f"Velocity error: RMSE {_num(sm.get('rmse_v_mm_s'))} mm/s")
    ax.set_ylabel("error (m/s)")
    ax.set_xlabel("run time (s)")
    ax.grid(alpha=0.3)
    return True


def _plot_floor_plan(fig: Any, d: ReportData) -> bool:
    paths = {k: v for k, v in d.paths.items() if len(v)}
    veh = d.series()["vehicle"]
    if not paths and len(veh):
        paths["vehicle"] = np.column_stack([d.series()["t"], veh[:, :3]])
    if not paths and d.floor_plan is None:
        return False
    ax = fig.add_subplot(1, 1, 1)
    fp = d.floor_plan
    hidden_drawn = False
    if fp is not None:
        for name, lo, hi in fp.boxes:
            if name == "hidden_space":
                _box(ax, lo, hi, fill=True, alpha=0.1, color="tab:red", label="hidden space")
                hidden_drawn = True
            elif name == "camera_space":
                _box(ax, lo, hi, fill=False, ls=":", color="0.5", label="camera space")
            elif name.startswith("opening"):
                _box(ax, lo, hi, fill=True, alpha=0.3, color="tab:green")
            else:
                _box(ax, lo, hi, fill=True, alpha=0.2, color="0.4")
        for w in fp.walls:
            ax.plot([w.a[0], w.b[0]], [w.a[1], w.b[1]], "-", color="0.3" if w.relay else "0.7",
                    lw=1.5)
    if not hidden_drawn and d.hidden_xy is not None:
        _box(ax, *d.hidden_xy, fill=True, alpha=0.1, color="tab:red", label="hidden space")
    used = {int(k): int(v) for k, v in (d.summary.get("wall_steps") or {}).items()}
    most = max(used.values(), default=1)
    segs = dict(d.walls)
    if fp is not None:
        for w in fp.walls:
            segs.setdefault(w.plane_id, np.array([w.a, w.b]))
    for pid, n in sorted(used.items()):
        seg = segs.get(pid)
        if seg is None:
            continue
        ax.plot(seg[:, 0], seg[:, 1], "-", color=_colour(pid), lw=2 + 6 * n / most,
                alpha=0.8, solid_capstyle="butt", label=f"wall {pid}: {n} steps")
        mid = seg.mean(axis=0)
        ax.annotate(str(pid), mid, fontsize=8, ha="center", va="center",
                    bbox={"boxstyle": "round", "fc": "white", "alpha": 0.7})
    style = {"truth": ("-", "k", "drone (true)"),
             "vehicle": ("-", "tab:purple", "drone (telemetry)"),
             "vio": ("--", "tab:cyan", "drone (VIO)")}
    for k in ("truth", "vehicle", "vio"):
        if k in paths:
            ls, colour, lab = style[k]
            p = paths[k]
            ax.plot(p[:, 1], p[:, 2], ls=ls, color=colour, lw=1.2, label=lab)
    tru = d.series()["truth"]
    if len(tru) and np.any(np.isfinite(tru[:, 0])):
        ax.plot(tru[:, 0], tru[:, 1], ":", color="tab:red", lw=1, label="person (true)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    src = "scene" if fp is not None else "tracked walls"
    ax.set_title(f"Drone path over the floor plan ({src}); walls used by the estimates")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    return True


def _plot_vio(fig: Any, d: ReportData) -> bool:
    vio, tru = d.paths.get("vio"), d.paths.get("truth")
    if vio is None or tru is None or not len(vio) or len(tru) < 2:
        return False
    ref = np.column_stack([np.interp(vio[:, 0], tru[:, 0], tru[:, k]) for k in (1, 2, 3)])
    ok = (vio[:, 0] >= tru[0, 0]) & (vio[:, 0] <= tru[-1, 0])
    err = np.linalg.norm(vio[:, 1:] - ref, axis=1)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(vio[ok, 0], err[ok], "-", color="tab:cyan")
    rmse = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else math.nan
    ax.set_title(f"VIO position error (RMSE {rmse:.3f} m)")
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("error (m)")
    ax.grid(alpha=0.3)
    return True


# ============================================================================ HTML
def _num(x: Any, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, (int, float)):
        return "-" if not math.isfinite(x) else f"{x:,.{digits}f}"
    return html.escape(str(x))


#: Headline figures of the HTML table: key, label, unit, digits.
FIGURES = (("rmse_x_mm", "position RMSE", "mm", 0),
           ("centre_rmse_x_mm", "room-centre RMSE (the floor to beat)", "mm", 0),
           ("rmse_v_mm_s", "velocity RMSE", "mm/s", 0),
           ("still_rmse_v_mm_s", "standing-still velocity RMSE (its floor)", "mm/s", 0),
           ("duration_s", "flight duration", "s", 1),
           ("realtime_factor", "real-time factor", "x", 2),
           ("perception_load", "perception load", "wall s / camera s", 2),
           ("planner", "planner", "", 0), ("walls_used", "walls used", "", 0),
           ("estimation_steps", "estimation steps", "", 0),
           ("scored_steps", "scored steps", "", 0), ("estimates", "estimates", "", 0),
           ("frames", "camera steps processed", "", 0),
           ("frames_skipped", "camera steps skipped", "", 0),
           ("interrupted", "interrupted", "", 0), ("error", "error", "", 0))


def render_html(data: ReportData, pngs: Mapping[str, bytes]) -> str:
    """The self-contained HTML page."""
    s = data.summary
    rows = []
    for key, label, unit, digits in FIGURES:
        if key not in s:
            continue
        v = s[key]
        text = ", ".join(map(str, v)) if isinstance(v, list) else _num(v, digits) \
            if isinstance(v, (int, float)) and not isinstance(v, bool) else html.escape(str(v))
        rows.append(f"<tr><td>{html.escape(label)}</td><td class=n>{text}</td>"
                    f"<td>{html.escape(unit)}</td></tr>")
    vio = s.get("vio") or {}
    if vio:
        rows.append(f"<tr><td>VIO position RMSE</td><td class=n>"
                    f"{_num(vio.get('position_rmse_m'), 3)}</td><td>m</td></tr>")
        rows.append(f"<tr><td>VIO healthy fraction</td><td class=n>"
                    f"{_num(vio.get('healthy_fraction'), 2)}</td><td></td></tr>")
    captions = {"trajectory": "Estimated against true floor position of the hidden person",
                "error": "Error over time (and the hidden space's centre as a baseline)",
                "floor_plan": "The drone's path over the floor plan, with the walls it used",
                "vio": "VIO position error against the true pose"}
    figs = []
    for name, png in pngs.items():
        b64 = base64.b64encode(png).decode("ascii")
        figs.append(f"<figure><img alt='{name}' src='data:image/png;base64,{b64}'>"
                    f"<figcaption>{html.escape(captions.get(name, name))}</figcaption></figure>")
    events = "".join(
        f"<tr><td class=n>{_num(e.get('t'), 2)}</td><td>{html.escape(str(e.get('kind')))}</td>"
        f"<td>{html.escape(str(e.get('message', '')))}</td></tr>"
        for e in s.get("events") or [])
    config = {k: v for k, v in data.run.items() if v is not None}
    extra = {k: s[k] for k in ("scenario", "seed", "mission", "checkpoint", "recording",
                               "replay") if k in s}
    cfg_text = html.escape(json.dumps(jsonable({**extra, **config}), indent=1), quote=False)
    title = f"PathFinder flight report: {html.escape(str(s.get('planner', '')))}"
    if "scenario" in s:
        title += f" flight, scenario {html.escape(str(s['scenario']))}"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 70em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border: 1px solid #ccc; padding: 0.25em 0.6em; }}
td.n {{ text-align: right; font-variant-numeric: tabular-nums; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }}
pre {{ background: #f6f6f6; padding: 1em; overflow-x: auto; font-size: 0.8em; }}
</style></head><body>
<h1>{title}</h1>
<h2>Figures</h2>
<table><tr><th>figure</th><th>value</th><th>unit</th></tr>
{''.join(rows)}
</table>
<h2>Plots</h2>
{''.join(figs) or '<p>No plot: the run produced no estimation step.</p>'}
<h2>Events</h2>
<table><tr><th>t (s)</th><th>event</th><th>message</th></tr>{events}</table>
<h2>Configuration</h2>
<pre>{cfg_text}</pre>
</body></html>
"""
