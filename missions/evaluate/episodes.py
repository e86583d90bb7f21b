"""A held-out data set as the evaluation reads it: per episode the truth, every stored plane of
every step (``PlanePatch``), the camera-motion subset and, if recorded, the full frames.

The motion subset comes from the generator's ``meta.motion`` (``random``, ``fast_yaw``,
``sweep_x``, ``sweep_y``; see missions/dataset.py); episodes written without it count as
``random``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from perception.nlos.data import (
    EPISODE_FORMAT,
    DatasetError,
    read_manifest,
    read_plane,
    verify_dataset,
)
from perception.types import PlanePatch

F64 = NDArray[np.float64]

#: The paper's camera-motion subsets, by the generator's names, with the paper's labels.
MOTION_SUBSETS: dict[str, str] = {
    "fast_yaw": "Rotation (vertical axis)",
    "sweep_x": "Translation (x)",
    "sweep_y": "Translation (y)",
}


@dataclass
class EvalEpisode:
    """One held-out trial."""

    index: int
    path: Path
    t: F64
    position: F64  # (S, 2) world floor position of the person (m)
    velocity: F64  # (S, 2) its world velocity (m/s)
    world_from_camera: F64  # (S, 4, 4)
    room_center: F64
    room_size: float
    planes: list[list[PlanePatch]]  # per step, every stored plane, largest first
    meta: dict[str, Any] = field(default_factory=dict)
    has_frames: bool = False

    @property
    def motion(self) -> str:
        """The camera-motion subset this trial belongs to."""
        return str(self.meta.get("motion", "random"))

    @property
    def steps(self) -> int:
        """Number of estimation steps."""
        return len(self.t)


def read_planes(f: h5py.File) -> list[list[PlanePatch]]:
    """Every stored plane of every step of an open episode file, largest (valid px) first."""
    g = f["planes"]
    start, count = f["steps/plane_start"][:], f["steps/plane_count"][:]
    tab = {k: g[k][:] for k in ("plane_id", "t", "world_from_plane", "size_m", "size_px",
                                "shape", "valid_px")}
    out: list[list[PlanePatch]] = []
    for s in range(len(start)):
        rows = np.arange(start[s], start[s] + count[s])
        rows = rows[np.argsort(-tab["valid_px"][rows], kind="stable")]
        out.append([read_plane(g, tab, int(r)) for r in rows])
    return out


def read_eval_episode(path: str | Path, index: int) -> EvalEpisode:
    """Read one episode file for the evaluation (``DatasetError`` naming the file if bad)."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != EPISODE_FORMAT:
                raise DatasetError(f"{path}: not an NLOS episode file")
            ep = EvalEpisode(
                index=int(index), path=path, t=f["steps/t"][:].astype(np.float64),
                position=f["steps/person_position"][:, :2].astype(np.float64),
                velocity=f["steps/person_velocity"][:, :2].astype(np.float64),
                world_from_camera=f["steps/world_from_camera"][:].astype(np.float64),
                room_center=np.asarray(f.attrs["room_center"], np.float64).reshape(2),
                room_size=float(f.attrs["room_size_m"]), planes=read_planes(f),
                meta=json.loads(f.attrs.get("meta", "{}")), has_frames="steps/frame" in f)
    except (OSError, KeyError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable episode file ({err})") from None
    if ep.steps == 0:
        raise DatasetError(f"{path}: the episode has no steps")
    return ep


def eval_entries(root: str | Path, max_episodes: int | None = None, verify: bool = True
                 ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The manifest and its episode entries (first ``max_episodes`` by index), verified."""
    root = Path(root)
    manifest = read_manifest(root)
    entries = sorted(manifest["episodes"], key=lambda e: int(e["index"]))
    if not entries:
        raise DatasetError(f"{root}: the data set holds no episodes")
    if max_episodes is not None:
        entries = entries[:max_episodes]
    if verify:
        verify_dataset(root, entries)
    return manifest, entries


def iter_episodes(root: str | Path, entries: Sequence[dict[str, Any]]) -> Iterator[EvalEpisode]:
    """The episodes one by one (one in memory at a time)."""
    root = Path(root)
    for e in entries:
        yield read_eval_episode(root / e["file"], int(e["index"]))
