"""Data sets with full frames: what the full-frame baselines train and are evaluated on.

``missions.dataset`` stores the relay-wall planes of each step but not the colour frame they
were cut from, which the baselines (Tancik 2018, He 2022, PAC-Net) read. This module renders
episodes with the generator itself (``missions.dataset.render_episode``, so the planes and the
ground truth are exactly those ``pathfinder dataset generate`` writes for the same options,
seed and index) and keeps each step's colour frame as it is rendered, area-averaged to
``frame_size`` and stored as float16 in [0, 1] (8-bit codes / 255) in the episode's
``/steps/frame`` (``perception.nlos.data``). The frames are captured by wrapping
``SimRig.packet`` for the duration of the call (the generator has no hook for it); the tests
check that the planes are bit-identical to the generator's own episode. So a data set made here
is the same data as the one generated with those options, plus frames:
``--like DIR`` re-renders a data set's episodes (the baselines train on the same data as the
network), with ``--seed``/``--max-planes`` a held-out set is made.

A directory is written and resumed like ``pathfinder dataset generate`` (``DatasetWriter``:
atomic episode files, manifest with checksums); its manifest's config is the generator's plus
``frames: [rows, cols]``. Serial, or ``workers`` spawned processes (one scene group each).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from missions.errors import MissionsError


class FrameDataError(MissionsError):
    """A data set with frames cannot be made as asked."""


@contextlib.contextmanager
def capture_frames(size: tuple[int, int]) -> Iterator[dict[float, np.ndarray]]:
    """Within the block, every ``SimRig.packet`` also stores its colour frame (t -> frame)."""
    from sim.rig import SimRig

    frames: dict[float, np.ndarray] = {}
    original = SimRig.packet

    def packet(self, *args, **kwargs):
        p, truth = original(self, *args, **kwargs)
        if p.color is not None:
            frames[round(float(p.t), 9)] = downsample(p.color.image, size)
        return p, truth

    SimRig.packet = packet
    try:
        yield frames
    finally:
        SimRig.packet = original


def downsample(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An 8-bit frame area-averaged to ``size`` (rows, cols), float16 in [0, 1]."""
    rows, cols = size
    x = np.asarray(image, np.float32) / 255.0
    if x.shape[:2] != (rows, cols):
        x = cv2.resize(x, (cols, rows), interpolation=cv2.INTER_AREA).reshape(rows, cols, -1)
    return x.astype(np.float16)


def render_with_frames(opts: Any, index: int, size: tuple[int, int], base: Any = None) -> Any:
    """``missions.dataset.render_episode`` with each step's frame in ``StepRecord.frame``."""
    from missions.dataset import render_episode

    with capture_frames(size) as frames:
        record = render_episode(opts, index, base)
    for step in record.steps:
        key = round(float(step.t), 9)
        if key not in frames:
            raise FrameDataError(f"episode {index}: no frame was rendered at t = {step.t}")
        step.frame = frames[key]
    record.meta["frame_size"] = list(size)
    return record


def _group(options: dict[str, Any], indices: list[int], size: tuple[int, int]
           ) -> list[tuple[dict, bytes]]:
    """A worker's job: one scene group's episodes as (manifest entry, file bytes)."""
    import tempfile

    from missions.dataset import GenerateOptions, load_base_scenario
    from perception.nlos.data import episode_file_name, write_episode_file

    opts = GenerateOptions.model_validate(options)
    base = load_base_scenario(opts)
    out = []
    for i in indices:
        record = render_with_frames(opts, i, size, base)
        with tempfile.TemporaryDirectory(prefix="pf-frames-") as tmp:
            path = Path(tmp) / "episode.h5"
            entry = write_episode_file(path, record, compression=opts.compression,
                                       image_dtype=opts.image_dtype)
            data = path.read_bytes()
        entry["file"] = episode_file_name(i)
        out.append((entry, data))
    return out


def options_like(root: str | Path, **overrides: Any) -> Any:
    """The generator options a data set was made with, with ``overrides`` (None ignored)."""
    import pydantic

    from missions.dataset import GenerateOptions
    from missions.evaluate.rigs import generate_options
    from perception.config import field_errors
    from perception.nlos.data import read_manifest

    opts = generate_options(read_manifest(root).get("config") or {})
    update = {k: v for k, v in overrides.items() if v is not None}
    try:
        return GenerateOptions.model_validate({**opts.model_dump(), **update})
    except pydantic.ValidationError as err:
        # The --like options validated (above): an error is in an override, named by its flag.
        raise FrameDataError(field_errors(
            err, lambda loc: "--" + ".".join(map(str, loc)).replace("_", "-"))) from None


def generate_with_frames(opts: Any, episodes: int, out: str | Path, size: tuple[int, int] = (64, 64),
                         workers: int = 1, progress: bool = True,
                         on_episode: Callable[[dict[str, Any]], None] | None = None
                         ) -> dict[str, Any]:
    """Write (or resume) episodes ``0 .. episodes-1`` with frames into ``out``."""
    from missions.dataset import groups_of, load_base_scenario, manifest_config
    from perception.files import atomic_write_bytes
    from perception.nlos.data import DatasetError, DatasetWriter, sha256_file

    if episodes < 1:
        raise FrameDataError(f"--episodes must be at least 1, got {episodes}")
    if min(size) < 8:
        raise FrameDataError(f"--frame-size must be at least 8 px, got {list(size)}")
    base = load_base_scenario(opts)
    # the resolved scenario itself: the trials' simulations can be rebuilt (for the CRB)
    # even after the scenario file changes
    config = {**manifest_config(opts, base), "frames": [int(size[0]), int(size[1])],
              "scenario_content": base.model_dump(mode="json")}
    try:
        writer = DatasetWriter(out, scenario=base.name, seed=opts.seed, config=config,
                               compression=opts.compression, image_dtype=opts.image_dtype)
    except DatasetError as err:
        raise FrameDataError(str(err)) from None
    todo = writer.pending(range(episodes))
    groups = groups_of(opts, todo)
    options = opts.model_dump(mode="json")
    if workers > 1 and len(groups) > 1:
        import concurrent.futures
        import multiprocessing

        ex = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"))
        futures = [ex.submit(_group, options, g, size) for g in groups]
        results = (r for f in concurrent.futures.as_completed(futures) for r in f.result())
    else:
        ex = None
        results = (r for g in groups for r in _group(options, g, size))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, initial=episodes - len(todo), unit="ep", desc="frames",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        with writer:
            for entry, data in results:
                path = writer.path_of(int(entry["index"]))
                atomic_write_bytes(path, data)
                if sha256_file(path) != entry["sha256"]:
                    raise FrameDataError(f"{path}: the written file does not match its checksum")
                writer.add(entry)
                if bar is not None:
                    bar.update(1)
                if on_episode is not None:
                    on_episode(entry)
    finally:
        if bar is not None:
            bar.close()
        if ex is not None:
            ex.shutdown(cancel_futures=True)
    return {"out": str(out), "episodes": episodes, "generated": len(todo),
            "skipped": episodes - len(todo), "frame_size": list(size),
            "seconds": time.perf_counter() - t0}
