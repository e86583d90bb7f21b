"""The recorder interface of the closed loop: what a flight recording or report plugs into.

The loop (``missions/loop.py``) calls a :class:`Recorder` at fixed points of a flight, on
its own thread, in this order::

    start(run)                         once, before the first camera step
    camera_step(step, pose, vehicle)   every camera step processed (images, poses, IMU)
    estimation_step(t, result, truth)  every estimation step (planes, per-plane and fused
                                       estimates, ground truth where the source has it)
    event(t, kind, message)            flight events (armed, replanned, landing, ...)
    close(summary)                     once, at the end -- also after Ctrl-C or an error --
                                       with the flight's figures (what report.json holds)

Times are the run clock (s since the run's start; the vehicle clock is
``t + run.clock_offset_s``). A recorder must not block for long (the loop is real-time) and
must write atomically (temporary file, then rename), so an interrupted flight leaves either
a complete file or none. Recorders never change the flight: they only observe.

:class:`RecorderSet` fans calls out to several recorders; :class:`NullRecorder` records
nothing. MCAP, PNG plots and the HTML report are further implementations of this Protocol.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from missions.errors import MissionsError
from missions.sources.base import SourceInfo, SourceStep, SourceTruth
from perception.camera import StereoRig
from perception.pipeline import PipelineStep
from perception.types import PoseEstimate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunInfo:
    """What does not change during a run."""

    rig: StereoRig
    source: SourceInfo
    clock_offset_s: float
    options: dict[str, Any] = field(default_factory=dict)
    mission: Any = None
    planner: str = "fixed"
    #: world_from_body the pipeline's VIO started at (4x4; None: the origin). A replay starts
    #: its VIO there too, so it reproduces the live run's poses.
    initial_pose: Any = None


@runtime_checkable
class Recorder(Protocol):
    """Observes one closed-loop run (see the module docstring for the call order)."""

    def start(self, run: RunInfo) -> None:
        """The run begins."""
        ...

    def camera_step(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any) -> None:
        """A camera step: the source's packet (images, IMU) and truth, the VIO pose and the
        latest ``flight.vehicle.VehicleState`` (or None)."""
        ...

    def estimation_step(self, t: float, result: PipelineStep, truth: SourceTruth | None
                        ) -> None:
        """An estimation step: walls, per-plane estimates, the fused person, the truth."""
        ...

    def event(self, t: float, kind: str, message: str = "") -> None:
        """A flight event."""
        ...

    def close(self, summary: dict[str, Any]) -> None:
        """The run ended (normally, by Ctrl-C or by an error); ``summary`` is the report."""
        ...


class NullRecorder:
    """Records nothing."""

    def start(self, run: RunInfo) -> None:
        """Nothing to do."""

    def camera_step(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any) -> None:
        """Nothing to do."""

    def estimation_step(self, t: float, result: PipelineStep, truth: SourceTruth | None
                        ) -> None:
        """Nothing to do."""

    def event(self, t: float, kind: str, message: str = "") -> None:
        """Nothing to do."""

    def close(self, summary: dict[str, Any]) -> None:
        """Nothing to do."""


class RecorderSet:
    """Several recorders as one. A recorder that raises during the run is logged and dropped
    (``failed`` lists it), so a broken plot or a full disk never stops a flight in the air;
    ``close`` reaches every recorder still working. One that cannot ``start`` (an output
    directory that cannot be written) stops the run before it begins instead: found out only
    after the flight, the whole flight would be lost."""

    def __init__(self, recorders: Iterable[Recorder] = ()) -> None:
        self.recorders: list[Recorder] = list(recorders)
        self.failed: list[tuple[Recorder, BaseException]] = []

    def failures(self) -> list[str]:
        """``NAME: error`` per recorder dropped during the run (its outputs are incomplete)."""
        return [f"{type(r).__name__}: {err}" for r, err in self.failed]

    def _call(self, name: str, *args: Any) -> None:
        for r in list(self.recorders):
            try:
                getattr(r, name)(*args)
            except Exception as err:  # logged, the recorder dropped
                log.exception("recorder %s failed in %s; it records no more", type(r).__name__,
                              name)
                self.failed.append((r, err))
                self.recorders.remove(r)

    def start(self, run: RunInfo) -> None:
        """Fan out; a recorder that fails closes the ones started before it (they end their
        files and threads) and raises: a ``MissionsError`` naming it for an ``OSError`` (the
        output), the error itself otherwise."""
        for i, r in enumerate(self.recorders):
            try:
                r.start(run)
            except Exception as err:
                started, self.recorders = self.recorders[:i], []
                for s in started:
                    try:
                        s.close({"aborted": f"{type(r).__name__} could not start: {err}"})
                    except Exception:  # the error that stops the run is the one to report
                        log.exception("recorder %s failed in close", type(s).__name__)
                if isinstance(err, OSError):
                    raise MissionsError(f"the recorder {type(r).__name__} cannot start, so the "
                                        f"run does not begin: {err}") from err
                raise

    def camera_step(self, step: SourceStep, pose: PoseEstimate | None, vehicle: Any) -> None:
        """Fan out."""
        self._call("camera_step", step, pose, vehicle)

    def estimation_step(self, t: float, result: PipelineStep, truth: SourceTruth | None
                        ) -> None:
        """Fan out."""
        self._call("estimation_step", t, result, truth)

    def event(self, t: float, kind: str, message: str = "") -> None:
        """Fan out."""
        self._call("event", t, kind, message)

    def close(self, summary: dict[str, Any]) -> None:
        """Fan out to every recorder still working."""
        self._call("close", summary)
