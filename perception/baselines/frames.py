"""Full frames and ground truth of a data set's episodes, as the full-frame baselines read them.

An episode file (``perception.nlos.data``) may carry ``/steps/frame``: the colour camera's frame
per step. Frames are read as float32 in [0, 1] (8-bit codes / 255; floats as stored) and
area-averaged to the model's input size (which averages the sensor noise too). Targets are the
person's floor position in normalised room units, ``(X - room_centre) / room_size`` (the paper
normalises positions by the room size; the room is the hidden space of the episode's scene).
This is the NLOS network's ``center_offset`` parametrisation in world axes: both predict the
person's offset from the hidden room's centre (which each episode records and a floor plan
gives at run time), so a zero output is the room-centre reference for both, and training starts
there (``BaselineTrainOptions.zero_init_output``). The network's offset is expressed in each
plane's frame because it reads one plane at a time; a full frame has no plane, so the world
axes are the baselines' frame (a rotation, the same information).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
from numpy.typing import NDArray

from perception.nlos.data import EPISODE_FORMAT, DatasetError, read_manifest, verify_dataset

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass
class FrameEpisode:
    """One episode's frames (or None) and ground truth, in world units."""

    index: int
    path: Path
    t: F64
    position: F64  # (S, 2) world floor position (m)
    velocity: F64  # (S, 2) world velocity (m/s)
    room_center: F64  # (2,)
    room_size: float
    frames: F32 | None = None  # (S, H, W, C) in [0, 1] at the requested size
    meta: dict[str, Any] = field(default_factory=dict)

    def normalised_position(self) -> F32:
        """``(X - room_centre) / room_size``: (S, 2)."""
        return ((self.position - self.room_center) / self.room_size).astype(np.float32)

    def decode(self, normalised: NDArray) -> F64:
        """Normalised positions (S, 2) -> world metres."""
        return np.asarray(normalised, np.float64) * self.room_size + self.room_center


def to_unit(frames: NDArray) -> F32:
    """Frames of any dtype as float32 in [0, 1] (integers divided by their dtype's maximum)."""
    a = np.asarray(frames)
    if np.issubdtype(a.dtype, np.integer):
        return (a.astype(np.float32) / float(np.iinfo(a.dtype).max)).astype(np.float32)
    return a.astype(np.float32)


def resize_frames(frames: NDArray, size: tuple[int, int]) -> F32:
    """(S, H, W, C) -> (S, rows, cols, C) by area averaging (OpenCV INTER_AREA)."""
    a = to_unit(frames)
    rows, cols = size
    if a.shape[1:3] == (rows, cols):
        return a
    out = np.empty((a.shape[0], rows, cols, a.shape[3]), np.float32)
    for i, f in enumerate(a):
        r = cv2.resize(f, (cols, rows), interpolation=cv2.INTER_AREA)
        out[i] = r.reshape(rows, cols, -1)
    return out


def has_frames(path: str | Path) -> bool:
    """Whether an episode file carries full frames."""
    with h5py.File(path, "r") as f:
        return "steps/frame" in f


def read_frame_episode(path: str | Path, index: int = -1, size: tuple[int, int] | None = None,
                       frames: bool = True) -> FrameEpisode:
    """Read one episode's truth and (``frames``) its full frames, resized to ``size``.

    Raises ``DatasetError`` naming the file if frames are asked for and the file has none.
    """
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != EPISODE_FORMAT:
                raise DatasetError(f"{path}: not an NLOS episode file")
            t = f["steps/t"][:].astype(np.float64)
            X = f["steps/person_position"][:, :2].astype(np.float64)
            V = f["steps/person_velocity"][:, :2].astype(np.float64)
            centre = np.asarray(f.attrs["room_center"], np.float64).reshape(2)
            room = float(f.attrs["room_size_m"])
            meta = json.loads(f.attrs.get("meta", "{}"))
            fr = None
            if frames:
                if "steps/frame" not in f:
                    raise DatasetError(
                        f"{path}: has no full frames (/steps/frame), which the full-frame "
                        "baselines need; render a data set with frames "
                        "(pathfinder train-baseline frames --like DIR --out DIR2)")
                raw = f["steps/frame"][:]
                if raw.ndim == 3:
                    raw = raw[..., None]
                fr = resize_frames(raw, size) if size is not None else to_unit(raw)
    except (OSError, KeyError) as err:
        raise DatasetError(f"{path}: unreadable episode file ({err})") from None
    if not room > 0:
        raise DatasetError(f"{path}: room_size_m must be positive, got {room}")
    return FrameEpisode(int(index), path, t, X, V, centre, room, fr, meta)


def dataset_episodes(root: str | Path, indices: Sequence[int] | None = None,
                     verify: bool = True) -> list[dict[str, Any]]:
    """Manifest entries of a data set (optionally only ``indices``), checksums verified."""
    root = Path(root)
    entries = read_manifest(root)["episodes"]
    if indices is not None:
        want = {int(i) for i in indices}
        entries = [e for e in entries if int(e["index"]) in want]
    if verify:
        verify_dataset(root, entries)
    return entries


def load_frame_episodes(root: str | Path, size: tuple[int, int],
                        indices: Sequence[int] | None = None, verify: bool = True
                        ) -> list[FrameEpisode]:
    """Every (or the given) episode of a data set with frames at ``size``."""
    root = Path(root)
    return [read_frame_episode(root / e["file"], int(e["index"]), size)
            for e in dataset_episodes(root, indices, verify)]


def frame_statistics(episodes: Sequence[FrameEpisode]) -> dict[str, F32]:
    """Per-channel mean and std of the frames, and std of consecutive differences."""
    frames = [e.frames for e in episodes if e.frames is not None]
    if not frames:
        raise DatasetError("no frames to compute input statistics from")
    c = frames[0].shape[-1]
    flat = np.concatenate([f.reshape(-1, c) for f in frames]).astype(np.float64)
    diffs = [np.diff(f, axis=0).reshape(-1, c) for f in frames if len(f) > 1]
    dstd = (np.concatenate(diffs).astype(np.float64).std(0) if diffs else np.ones(c))
    return {"mean": flat.mean(0).astype(np.float32),
            "std": np.maximum(flat.std(0), 1e-6).astype(np.float32),
            "diff_std": np.maximum(dstd, 1e-6).astype(np.float32)}
