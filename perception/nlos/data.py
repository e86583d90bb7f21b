"""The NLOS training data set: on-disk format, writer, checksums, and a streaming Dataset.

Layout of a data set directory::

    DIR/manifest.json            what is in it (below); rewritten atomically after each episode
    DIR/episodes/ep-000123.h5    one HDF5 file per episode, written atomically

``manifest.json``: ``format`` ("pathfinder-nlos-dataset"), ``format_version``, ``scenario``,
``seed``, ``code_version`` (``git describe`` of the tree that wrote it, else the package
version), ``config`` (the generator's settings), ``created``/``updated`` (UTC ISO 8601) and
``episodes``: one entry per finished episode with ``index``, ``file`` (relative path),
``sha256``, ``bytes``, ``steps``, ``planes``, ``seed``, ``scenario``.

One episode file (all arrays chunked and gzip-compressed, images one chunk per plane)::

    /                attrs: format="pathfinder-nlos-episode", format_version, episode, seed,
                     scenario, code_version, plane_source ("oracle" | "extracted"),
                     room_size_m (largest horizontal extent of the hidden room, m),
                     room_center (world x, y of the hidden room's centre, m), meta (JSON)
    /steps/t                   (S,)      float64  run clock (s)
    /steps/person_position     (S, 3)    float64  the person's world position X(t) (m)
    /steps/person_velocity     (S, 3)    float64  its world velocity V(t) (m/s)
    /steps/world_from_camera   (S, 4, 4) float64  the colour camera's pose
    /steps/plane_start         (S,)      int64    first row of this step's planes in /planes
    /steps/plane_count         (S,)      int64    number of planes at this step
    /steps/frame               (S, H, W, C) optional: the colour camera's full frame per step
                               (any dtype, as the generator stored it, e.g. downsampled), for
                               the full-frame baselines (perception/baselines); absent if not
                               recorded
    /planes/step               (P,)      int64    step of each plane (planes are step-ordered)
    /planes/plane_id, /planes/t, /planes/world_from_plane (P, 4, 4), /planes/size_m (P, 2),
    /planes/size_px (P, 2)     as in perception.types.PlanePatch
    /planes/shape              (P, 2)    int64    (rows, cols) of each plane's image
    /planes/valid_px           (P,)      int64    number of valid pixels
    /planes/image, /planes/diff (P, H, W, C) float32 (or float16), zero-padded to the episode's
                               largest plane (H, W); the real image is [:rows, :cols]
    /planes/valid              (P, H, W) uint8
    /planes/relative           (P, H, W, C) optional: image / wall background - 1
                               (perception/planes/background.py), as image

Padding to the episode's largest plane costs nothing on disk (zeros compress away) and keeps
one chunk per plane, so a step reads exactly its planes' chunks.

How the generator writes a data set (resumable; ``pending`` skips finished episodes)::

    with DatasetWriter(out, scenario="default", seed=seed, config=generator_settings) as w:
        for i in w.pending(range(n_episodes)):
            w.write(EpisodeRecord(index=i, seed=episode_seed(i), scenario="default",
                                  steps=[StepRecord(t, planes, X, V, world_from_camera), ...],
                                  room_size_m=..., room_center=(cx, cy), plane_source="oracle"))

With Ray (or any worker pool on shared storage), a worker calls
``write_episode_file(w.path_of(i), record)`` and returns the entry; the driver calls
``w.add(entry)``. Only the driver touches the manifest.

Targets: the network predicts, per plane, the person's floor position (u, n) and velocity
in the plane's frame; they are computed from X(t), V(t) and ``world_from_plane`` when read
(z set to the floor), so one episode serves any plane selection.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import logging
import os
import subprocess
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np
import torch
from numpy.typing import NDArray

from perception.errors import InputError, PerceptionError
from perception.files import atomic_write_text
from perception.nlos.normalise import Normalisation
from perception.nlos.options import NetOptions
from perception.nlos.packing import (
    PackedBatch,
    PlaneTokens,
    dpp_image,
    mpp_image,
    pack,
    patchify_patch,
)
from perception.nlos.selection import plane_order
from perception.types import PlanePatch

log = logging.getLogger(__name__)

DATASET_FORMAT = "pathfinder-nlos-dataset"
EPISODE_FORMAT = "pathfinder-nlos-episode"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class DatasetError(PerceptionError, ValueError):
    """A data set is missing, malformed, from another run, or fails its checksum."""


# ----------------------------------------------------------------------------- records
@dataclass
class StepRecord:
    """What one estimation step stores: the planes seen and the ground truth."""

    t: float
    planes: list[PlanePatch]
    person_position: NDArray[np.float64]
    person_velocity: NDArray[np.float64]
    world_from_camera: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    #: Optional full colour frame (rows, cols, channels) of this step, for the full-frame
    #: baselines; an episode's steps carry one each, of one shape, or none.
    frame: NDArray | None = None


@dataclass
class EpisodeRecord:
    """One rendered episode, as the generator hands it to ``DatasetWriter``."""

    index: int
    seed: int
    scenario: str
    steps: list[StepRecord]
    room_size_m: float
    room_center: tuple[float, float] = (0.0, 0.0)
    plane_source: str = "oracle"
    meta: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``git describe`` of this source tree, else the installed package version."""
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=root,
                             capture_output=True, text=True, timeout=10, check=False)
        if out.returncode == 0 and out.stdout.strip():
            return "git:" + out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        return "pkg:" + importlib.metadata.version("pathfinder-nlos")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def episode_file_name(index: int) -> str:
    """Relative path of episode ``index`` in a data set."""
    return f"episodes/ep-{index:06d}.h5"


def write_episode_file(path: str | Path, episode: EpisodeRecord, *,
                       compression: int = 4, image_dtype: str = "float32") -> dict[str, Any]:
    """Write one episode atomically to ``path``; returns its manifest entry (minus ``file``).

    A worker process (e.g. a Ray task) may call this on shared storage and hand the entry to
    the driver's ``DatasetWriter.add``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    planes = [p for s in episode.steps for p in s.planes]
    counts = np.array([len(s.planes) for s in episode.steps], np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    channels = planes[0].image.shape[2] if planes else 3
    for p in planes:
        if p.image.ndim != 3 or p.image.shape[2] != channels or p.diff.shape != p.image.shape \
                or p.valid.shape != p.image.shape[:2]:
            raise InputError(f"episode {episode.index}: plane {p.plane_id} at t={p.t}: "
                             f"image {p.image.shape}, diff {p.diff.shape} and valid "
                             f"{p.valid.shape} do not agree")
    shapes = np.array([p.image.shape[:2] for p in planes], np.int64).reshape(-1, 2)
    hmax = int(shapes[:, 0].max()) if planes else 1
    wmax = int(shapes[:, 1].max()) if planes else 1
    dt = np.dtype(image_dtype)
    comp = {"compression": "gzip", "compression_opts": compression, "shuffle": True}

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs.update({
                "format": EPISODE_FORMAT, "format_version": FORMAT_VERSION,
                "episode": int(episode.index), "seed": int(episode.seed),
                "scenario": str(episode.scenario), "code_version": code_version(),
                "plane_source": str(episode.plane_source),
                "room_size_m": float(episode.room_size_m),
                "room_center": np.asarray(episode.room_center, np.float64),
                "meta": json.dumps(episode.meta),
            })
            s = f.create_group("steps")
            s.create_dataset("t", data=np.array([x.t for x in episode.steps], np.float64))
            for name in ("person_position", "person_velocity"):
                s.create_dataset(name, data=np.array(
                    [np.asarray(getattr(x, name), np.float64).reshape(3)
                     for x in episode.steps]).reshape(-1, 3))
            s.create_dataset("world_from_camera", data=np.array(
                [np.asarray(x.world_from_camera, np.float64) for x in episode.steps]
            ).reshape(-1, 4, 4))
            frames = [x.frame for x in episode.steps]
            if any(fr is not None for fr in frames):
                if any(fr is None for fr in frames) or len({np.shape(fr) for fr in frames}) != 1:
                    raise InputError(f"episode {episode.index}: every step needs a frame of "
                                     "one shape, or none may have one")
                stack = np.stack([np.asarray(fr) for fr in frames])
                s.create_dataset("frame", data=stack, chunks=(1, *stack.shape[1:]), **comp)
            s.create_dataset("plane_start", data=starts)
            s.create_dataset("plane_count", data=counts)
            g = f.create_group("planes")
            g.create_dataset("step", data=np.repeat(np.arange(len(counts)), counts).astype(
                np.int64))
            g.create_dataset("plane_id", data=np.array([p.plane_id for p in planes], np.int64))
            g.create_dataset("t", data=np.array([p.t for p in planes], np.float64))
            g.create_dataset("world_from_plane", data=np.array(
                [np.asarray(p.world_from_plane, np.float64) for p in planes]).reshape(-1, 4, 4))
            g.create_dataset("size_m", data=np.array([p.size_m for p in planes],
                                                     np.float64).reshape(-1, 2))
            g.create_dataset("size_px", data=np.array([p.size_px for p in planes],
                                                      np.int64).reshape(-1, 2))
            g.create_dataset("shape", data=shapes)
            g.create_dataset("valid_px", data=np.array(
                [int(np.count_nonzero(p.valid)) for p in planes], np.int64))
            n = len(planes)
            img = g.create_dataset("image", (n, hmax, wmax, channels), dtype=dt,
                                   chunks=(1, hmax, wmax, channels), **comp)
            dif = g.create_dataset("diff", (n, hmax, wmax, channels), dtype=dt,
                                   chunks=(1, hmax, wmax, channels), **comp)
            val = g.create_dataset("valid", (n, hmax, wmax), dtype=np.uint8,
                                   chunks=(1, hmax, wmax), **comp)
            # The relative change against each wall's background (optional: planes from a
            # front-end without one store none).
            has_rel = n > 0 and all(p.relative is not None for p in planes)
            rel = (g.create_dataset("relative", (n, hmax, wmax, channels), dtype=dt,
                                    chunks=(1, hmax, wmax, channels), **comp)
                   if has_rel else None)
            for i, p in enumerate(planes):
                r, c = p.image.shape[:2]
                buf = np.zeros((hmax, wmax, channels), dt)
                buf[:r, :c] = p.image
                img[i] = buf
                buf[:r, :c] = p.diff
                dif[i] = buf
                if rel is not None:
                    buf[:r, :c] = p.relative
                    rel[i] = buf
                vb = np.zeros((hmax, wmax), np.uint8)
                vb[:r, :c] = p.valid
                val[i] = vb
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return {"index": int(episode.index), "seed": int(episode.seed),
            "scenario": str(episode.scenario), "steps": len(counts), "planes": n,
            "sha256": sha256_file(path), "bytes": path.stat().st_size}


# ----------------------------------------------------------------------------- manifest
def read_manifest(root: str | Path) -> dict[str, Any]:
    """Read and check ``root/manifest.json``."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{Path(root)}: not an NLOS data set (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: unreadable manifest (not a UTF-8 text file)") from None
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable manifest ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{path}: not a PathFinder NLOS data set manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {manifest.get('format_version')!r} is not "
                           f"supported (expected {FORMAT_VERSION})")
    if not isinstance(manifest.get("episodes"), list):
        raise DatasetError(f"{path}: field 'episodes' must be a list")
    for i, e in enumerate(manifest["episodes"]):
        missing = {"index", "file", "sha256"} - set(e) if isinstance(e, dict) else {"index"}
        if missing:
            raise DatasetError(f"{path}: episodes[{i}] lacks {sorted(missing)}")
    return manifest


def verify_dataset(root: str | Path, entries: Iterable[dict[str, Any]] | None = None) -> None:
    """Check every (or the given) episode file against the manifest's sha256."""
    root = Path(root)
    if entries is None:
        entries = read_manifest(root)["episodes"]
    for e in entries:
        path = root / e["file"]
        if not path.is_file():
            raise DatasetError(f"{path}: listed in the manifest but missing")
        got = sha256_file(path)
        if got != e["sha256"]:
            raise DatasetError(f"{path}: checksum mismatch (manifest {e['sha256'][:12]}..., "
                               f"file {got[:12]}...): the file is corrupted or was modified; "
                               f"regenerate episode {e['index']}")


class DatasetWriter:
    """Writes episodes into a data set directory; resumes one that was interrupted.

    Each episode file appears atomically (temporary file, then rename), so a file under its
    final name is complete. The manifest is rewritten atomically at most every
    ``flush_seconds`` and on ``flush``/``close`` (rewriting it after every one of thousands of
    episodes would cost quadratic time). Re-opening a directory with the same scenario and
    seed continues it: finished episodes (in the manifest with the right checksum, or complete
    files the manifest had not caught up with) are skipped by ``pending``; damaged ones are
    redone; stale temporary files from a crash are removed.
    """

    def __init__(self, root: str | Path, *, scenario: str, seed: int,
                 config: dict[str, Any] | None = None, compression: int = 4,
                 image_dtype: str = "float32", flush_seconds: float = 5.0):
        self.root = Path(root)
        self.compression, self.image_dtype = compression, image_dtype
        self.flush_seconds = flush_seconds
        self.root.mkdir(parents=True, exist_ok=True)
        for stale in self.root.glob("episodes/.*.tmp"):
            stale.unlink()
        self._entries: dict[int, dict[str, Any]] = {}
        if (self.root / MANIFEST).exists():
            m = read_manifest(self.root)
            if m.get("scenario") != scenario or m.get("seed") != seed:
                raise DatasetError(
                    f"{self.root}: holds a data set of scenario {m.get('scenario')!r} seed "
                    f"{m.get('seed')!r}, not {scenario!r} seed {seed}; use another directory")
            if config is not None and m.get("config") not in (None, config):
                raise DatasetError(f"{self.root}: was written with another generator config; "
                                   "use another directory")
            self.manifest = m
            for e in m["episodes"]:
                path = self.root / e["file"]
                if path.is_file() and sha256_file(path) == e["sha256"]:
                    self._entries[int(e["index"])] = e
                else:
                    log.warning("episode %s (%s) is missing or damaged: will redo it",
                                e["index"], path)
            listed = {self.root / e["file"] for e in m["episodes"]}  # damaged ones too
            for path in sorted(self.root.glob("episodes/ep-*.h5")):
                if path not in listed and (e := self._adopt(path, scenario, seed)):
                    self._entries[int(e["index"])] = e
        else:
            self.manifest = {
                "format": DATASET_FORMAT, "format_version": FORMAT_VERSION,
                "scenario": scenario, "seed": int(seed), "code_version": code_version(),
                "config": config or {}, "created": _now(), "updated": _now(), "episodes": [],
            }
        self.flush()

    def _adopt(self, path: Path, scenario: str, seed: int) -> dict[str, Any] | None:
        """A manifest entry for a complete episode file the manifest does not list yet."""
        try:
            with h5py.File(path, "r") as f:
                a = f.attrs
                ok = a.get("format") == EPISODE_FORMAT and a.get("scenario") == scenario
                index = int(a["episode"])
                entry = {"index": index, "seed": int(a["seed"]), "scenario": scenario,
                         "steps": int(f["steps/t"].shape[0]),
                         "planes": int(f["planes/step"].shape[0])}
        except (OSError, KeyError, ValueError):
            ok = False
        if not ok or path.name != Path(episode_file_name(index)).name:
            log.warning("%s is not an episode of this data set: will redo it", path)
            return None
        return {**entry, "file": episode_file_name(index), "sha256": sha256_file(path),
                "bytes": path.stat().st_size}

    @property
    def done(self) -> set[int]:
        """Indices of the finished episodes."""
        return set(self._entries)

    def is_done(self, index: int) -> bool:
        """Whether episode ``index`` is already written."""
        return index in self._entries

    def pending(self, indices: Iterable[int]) -> list[int]:
        """The indices still to generate, in order."""
        return [i for i in indices if i not in self._entries]

    def path_of(self, index: int) -> Path:
        """Where episode ``index`` lives."""
        return self.root / episode_file_name(index)

    def write(self, episode: EpisodeRecord) -> dict[str, Any]:
        """Write one episode (atomically) and record it in the manifest."""
        entry = write_episode_file(self.path_of(episode.index), episode,
                                   compression=self.compression, image_dtype=self.image_dtype)
        return self.add({**entry, "file": episode_file_name(episode.index)})

    def add(self, entry: dict[str, Any]) -> dict[str, Any]:
        """Record an episode file written elsewhere (see ``write_episode_file``)."""
        entry = dict(entry)
        entry.setdefault("file", episode_file_name(int(entry["index"])))
        self._entries[int(entry["index"])] = entry
        self._dirty = True
        if time.monotonic() - self._saved >= self.flush_seconds:
            self.flush()
        return entry

    def flush(self) -> None:
        """Rewrite the manifest now (atomically)."""
        self.manifest["episodes"] = [self._entries[i] for i in sorted(self._entries)]
        self.manifest["updated"] = _now()
        atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")
        self._saved = time.monotonic()
        self._dirty = False

    def close(self) -> None:
        """Write the final manifest."""
        self.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a writer dropped without close() still leaves its manifest
        try:
            if getattr(self, "_dirty", False):
                self.flush()
        except Exception as err:  # noqa: BLE001 - never raise from a finaliser
            log.debug("manifest flush at finalisation failed: %s", err)


# ----------------------------------------------------------------------------- reading
def split_episodes(indices: Sequence[int], val_fraction: float, seed: int = 0
                   ) -> tuple[list[int], list[int]]:
    """Deterministic episode-level train/validation split (at least one of each if >= 2)."""
    indices = sorted(int(i) for i in indices)
    if not indices:
        raise DatasetError("the data set holds no episodes")
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(indices))
    n_val = round(val_fraction * len(indices))
    if val_fraction > 0 and len(indices) >= 2:
        n_val = min(max(n_val, 1), len(indices) - 1)
    val = sorted(indices[i] for i in order[:n_val])
    train = sorted(indices[i] for i in order[n_val:])
    return train, val


def plane_targets(world_from_plane: NDArray, position: NDArray, velocity: NDArray
                  ) -> tuple[NDArray, NDArray]:
    """Person's floor position and velocity in each plane's frame: ``(k 2, k 2)`` (u, n)."""
    T = np.asarray(world_from_plane, np.float64).reshape(-1, 4, 4)
    p = np.broadcast_to(np.asarray(position, np.float64).reshape(-1, 3), (len(T), 3)).copy()
    v = np.broadcast_to(np.asarray(velocity, np.float64).reshape(-1, 3), (len(T), 3)).copy()
    p[:, 2] = 0.0  # the floor point under the person
    v[:, 2] = 0.0
    R, o = T[:, :3, :3], T[:, :3, 3]
    pp = np.einsum("kji,kj->ki", R, p - o)
    vp = np.einsum("kji,kj->ki", R, v)
    return pp[:, [0, 2]], vp[:, [0, 2]]


@dataclass
class StepSample:
    """One step as the network reads it: its selected planes and their targets (SI units).

    position, velocity: ``k 2`` (m, m/s) in each plane's frame.
    """

    planes: list[PlaneTokens]
    position: NDArray[np.float32]
    velocity: NDArray[np.float32]
    episode: int
    step: int
    #: The hidden room's centre in each plane's frame (m): the "room centre" baseline.
    center: NDArray[np.float32] | None = None


@dataclass
class TrainBatch:
    """A packed batch with targets: ``m`` planes from ``num_steps`` steps.

    position, velocity, center: ``m 2`` normalised targets (center: the room-centre
    baseline); step_index: ``m`` (sample of each plane).
    """

    packed: PackedBatch
    position: torch.Tensor
    velocity: torch.Tensor
    center: torch.Tensor
    step_index: torch.Tensor
    num_steps: int

    def to(self, device: torch.device | str) -> TrainBatch:
        """The same batch on ``device``."""
        return TrainBatch(self.packed.to(device), self.position.to(device),
                          self.velocity.to(device), self.center.to(device),
                          self.step_index.to(device), self.num_steps)


def read_plane(planes: h5py.Group, tables: dict[str, NDArray], r: int) -> PlanePatch:
    """Stored plane ``r`` of an episode file's ``planes`` group; ``tables`` holds its small
    per-plane arrays (``plane_id``, ``t``, ``world_from_plane``, ``size_m``, ``size_px``,
    ``shape``), read once per episode."""
    h, w = (int(x) for x in tables["shape"][r])
    relative = planes.get("relative")
    return PlanePatch(
        plane_id=int(tables["plane_id"][r]), t=float(tables["t"][r]),
        image=planes["image"][r, :h, :w].astype(np.float32),
        diff=planes["diff"][r, :h, :w].astype(np.float32),
        valid=planes["valid"][r, :h, :w].astype(bool),
        world_from_plane=np.asarray(tables["world_from_plane"][r], np.float64),
        size_m=(float(tables["size_m"][r][0]), float(tables["size_m"][r][1])),
        size_px=(int(tables["size_px"][r][0]), int(tables["size_px"][r][1])),
        relative=(relative[r, :h, :w].astype(np.float32) if relative is not None else None))


class NlosStepDataset(torch.utils.data.Dataset):
    """Streams steps from a data set's episode files (opened lazily, per worker process).

    Item ``i`` is a ``StepSample`` with the first ``planes_per_step`` usable planes of a step
    in ``plane_order`` (perception.nlos.selection; a plane must hold at least one patch). Only the small per-plane
    tables are read up front; images are read from disk item by item.
    """

    def __init__(self, root: str | Path, net: NetOptions, *, episodes: Sequence[int] | None = None,
                 planes_per_step: int = 3, verify: bool = True,
                 plane_order: str = "hidden_first"):
        self.root, self.net, self.k = Path(root), net, planes_per_step
        self.order = plane_order
        manifest = read_manifest(self.root)
        entries = manifest["episodes"]
        if episodes is not None:
            want = {int(i) for i in episodes}
            entries = [e for e in entries if int(e["index"]) in want]
            unknown = want - {int(e["index"]) for e in entries}
            if unknown:
                raise DatasetError(f"{self.root}: no episodes {sorted(unknown)[:5]} in manifest")
        if verify:
            verify_dataset(self.root, entries)
        self.entries = entries
        self._files: dict[int, h5py.File] = {}
        self._pid = os.getpid()
        self._build_index()

    def _build_index(self) -> None:
        items, pos, vel, center, room = [], [], [], [], []
        self.room_size = {}
        self.room_center = {}
        #: Per episode, the small per-plane tables, so an item reads only its images.
        self._tables: dict[int, dict[str, NDArray]] = {}
        for e in self.entries:
            path = self.root / e["file"]
            try:
                with h5py.File(path, "r") as f:
                    if f.attrs.get("format") != EPISODE_FORMAT:
                        raise DatasetError(f"{path}: not an NLOS episode file")
                    self.room_size[e["index"]] = float(f.attrs["room_size_m"])
                    self.room_center[e["index"]] = np.asarray(f.attrs["room_center"], float)
                    start = f["steps/plane_start"][:]
                    count = f["steps/plane_count"][:]
                    X = f["steps/person_position"][:]
                    V = f["steps/person_velocity"][:]
                    shape = f["planes/shape"][:]
                    valid_px = f["planes/valid_px"][:]
                    T = f["planes/world_from_plane"][:]
                    size_m = f["planes/size_m"][:]
                    self._tables[int(e["index"])] = {
                        k: f[f"planes/{k}"][:] for k in ("plane_id", "t", "size_m", "size_px")
                    } | {"shape": shape, "world_from_plane": T}
            except (OSError, KeyError) as err:
                raise DatasetError(f"{path}: unreadable episode file ({err})") from None
            # Necessary for one patch: big enough, and enough valid pixels for one patch.
            p = self.net.patch
            usable = (shape[:, 0] >= p) & (shape[:, 1] >= p) & (
                valid_px >= self.net.min_valid_fraction * p * p)
            for s in range(len(start)):
                rows = np.arange(start[s], start[s] + count[s])
                rows = rows[usable[rows]]
                if rows.size == 0:
                    continue
                hc = self.room_center[e["index"]] if self.order == "hidden_first" else None
                rows = rows[plane_order(T[rows], size_m[rows], valid_px[rows], hc)][: self.k]
                tp, tv = plane_targets(T[rows], X[s], V[s])
                c = self.room_center[e["index"]]
                tc, _ = plane_targets(T[rows], [c[0], c[1], 0.0], np.zeros(3))
                items.append((int(e["index"]), s, rows))
                pos.append(tp)
                vel.append(tv)
                center.append(tc)
                room.append(np.full(len(rows), self.room_size[e["index"]]))
        self.items = items
        self._pos = pos
        self._vel = vel
        self._center = center
        self.room_sizes = np.concatenate(room) if room else np.zeros(0)

    def __len__(self) -> int:
        return len(self.items)

    def targets(self) -> tuple[NDArray, NDArray]:
        """All selected planes' targets ``(P 2, P 2)`` in SI units (for normalisation)."""
        if not self.items:
            return np.zeros((0, 2)), np.zeros((0, 2))
        return np.concatenate(self._pos), np.concatenate(self._vel)

    def _file(self, episode: int) -> h5py.File:
        if os.getpid() != self._pid:  # forked into a DataLoader worker: own handles
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(episode)
        if f is None:
            entry = next(e for e in self.entries if int(e["index"]) == episode)
            f = self._files[episode] = h5py.File(self.root / entry["file"], "r")
        return f

    def read_planes(self, i: int) -> list[PlanePatch]:
        """The selected planes of item ``i`` as ``PlanePatch`` objects."""
        episode, _, rows = self.items[i]
        g = self._file(episode)["planes"]
        return [read_plane(g, self._tables[episode], int(r)) for r in rows]

    def __getitem__(self, i: int) -> StepSample:
        episode, step, _ = self.items[i]
        planes, keep = [], []
        for j, p in enumerate(self.read_planes(i)):
            try:
                planes.append(patchify_patch(p, self.net))
            except InputError:
                continue  # e.g. valid pixels too scattered for any patch: skip the plane
            keep.append(j)
        return StepSample(planes, self._pos[i][keep].astype(np.float32),
                          self._vel[i][keep].astype(np.float32), episode, step,
                          self._center[i][keep].astype(np.float32))

    def close(self) -> None:
        """Close open episode files."""
        for f in self._files.values():
            f.close()
        self._files = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_files"] = {}
        return state


def collate(samples: Sequence[StepSample], norm: Normalisation, max_tokens: int | None
            ) -> TrainBatch:
    """Pack the planes of several steps into sequences, with normalised targets."""
    samples = [s for s in samples if s.planes]
    if not samples:
        raise InputError("nothing to pack: no step in the batch has a usable plane")
    planes = [p for s in samples for p in s.planes]
    pos = np.concatenate([s.position for s in samples])
    vel = np.concatenate([s.velocity for s in samples])
    cen = np.concatenate([s.center if s.center is not None else
                          np.full_like(s.position, np.nan) for s in samples])
    step = np.repeat(np.arange(len(samples)), [len(s.planes) for s in samples])
    packed = pack(planes, max_tokens)
    if np.isfinite(cen).all():
        packed = packed.with_prior(norm.prior_features(cen))
    elif norm.relative_to_center:
        raise DatasetError("centre-relative targets need every episode's room_center")
    return TrainBatch(packed,
                      torch.as_tensor(norm.encode_position(pos, cen), dtype=torch.float32),
                      torch.as_tensor(norm.encode_velocity(vel), dtype=torch.float32),
                      torch.as_tensor(norm.encode_position(cen, cen), dtype=torch.float32),
                      torch.as_tensor(step), len(samples))


def normalisation_from(ds: NlosStepDataset, relative_to_center: bool = False) -> Normalisation:
    """Target normalisation from a (training) data set; see ``perception.nlos.normalise``."""
    pos, vel = ds.targets()
    if len(pos) == 0:
        raise DatasetError(f"{ds.root}: no usable planes to train on")
    room = float(max(ds.room_size.values())) if ds.room_size else 0.0
    if not room > 0:
        room = float(np.ptp(pos, axis=0).max()) or 1.0
    rms_v = float(np.sqrt(np.mean(vel ** 2)))
    return Normalisation(tuple(float(x) for x in pos.mean(0)), room, max(rms_v, 0.05),
                         relative_to_center)


def input_statistics(ds: NlosStepDataset, max_items: int = 64, seed: int = 0
                     ) -> dict[str, NDArray[np.float32]]:
    """Per-channel mean and std of MPP-T's input (``raw``: the image or its relative change,
    per ``net.mpp_input``) and of DPP-T's (per ``net.dpp_input``), over valid pixels."""
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(ds), size=min(max_items, len(ds)), replace=False)
    acc = {k: [] for k in ("raw", "diff")}
    for i in picks:
        for p in ds.read_planes(int(i)):
            acc["raw"].append(mpp_image(p, ds.net)[p.valid])
            acc["diff"].append(dpp_image(p, ds.net)[p.valid])
    out = {}
    for k, v in acc.items():
        x = np.concatenate(v) if v else np.zeros((1, ds.net.channels), np.float32)
        out[f"{k}_mean"] = x.mean(0).astype(np.float32)
        out[f"{k}_std"] = np.maximum(x.std(0), 1e-6).astype(np.float32)
    return out
