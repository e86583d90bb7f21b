"""The sim source's render process: the same frames as the in-process rig for the same
telemetry, its failures named, and no child left behind.

The telemetry comes from a scripted vehicle (both sources subscribe to the same one, so they
see the very same samples on the same run clock): no SITL, so the comparison is exact."""

from __future__ import annotations

import copy
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from missions.errors import MissionsError
from missions.sources.render_worker import RenderWorker, rig_fingerprint
from missions.sources.sim import SimSource, SimSourceOptions
from perception.geometry import se3, yaw_pitch_roll_to_rot
from sim.scenario import Scenario
from sim.trajectory import facing_yaw
from tests.missions.test_sources_sim import SMALL

STEREO = (160, 120)
VEHICLE_T0 = 100.0  # the vehicle's clock at the sources' start (s)
ROOT = Path(__file__).resolve().parents[2]


class _Subscription:
    def __init__(self, subs: list, callback) -> None:
        self.subs, self.callback = subs, callback
        subs.append(callback)

    def cancel(self) -> None:
        if self.callback in self.subs:
            self.subs.remove(self.callback)


class ScriptedVehicle:
    """A vehicle whose telemetry the test sends: poses at 30 Hz, IMU at 200 Hz."""

    def __init__(self) -> None:
        self.vehicle_time = VEHICLE_T0
        self.states: list = []
        self.imus: list = []
        self.sent_t = 0.0

    def subscribe(self, callback):
        return _Subscription(self.states, callback)

    def subscribe_imu(self, callback):
        return _Subscription(self.imus, callback)

    def fly_until(self, t_end: float, yaw0: float) -> None:
        """Send the telemetry of a slow sideways flight with a swaying yaw up to ``t_end``."""
        for t in np.arange(self.sent_t, t_end + 1e-9, 1 / 30):
            T = se3(yaw_pitch_roll_to_rot(yaw0 + 0.3 * math.sin(2.0 * t), 0.05), [
                0.5 + 0.4 * t, 0.8, 1.2 + 0.1 * t])
            state = SimpleNamespace(t=VEHICLE_T0 + t, world_from_body=T,
                                    velocity=np.array([0.4, 0.0, 0.1]))
            for cb in list(self.states):
                cb(state)
        for t in np.arange(self.sent_t, t_end + 1e-9, 1 / 200):
            imu = SimpleNamespace(t=VEHICLE_T0 + t, accel=np.array([0.0, 0.0, 9.81]),
                                  gyro=np.array([0.0, 0.0, 0.6 * math.cos(2.0 * t)]))
            for cb in list(self.imus):
                cb(imu)
        self.sent_t = t_end + 1e-3


def _scenario() -> Scenario:
    return Scenario.model_validate(SMALL)


@pytest.fixture(scope="module")
def pair():
    """An in-process source and a render-process source on the same scripted vehicle."""
    vehicle = ScriptedVehicle()
    ref = proc = None
    try:
        proc = SimSource(_scenario(), vehicle, SimSourceOptions(stereo_size=STEREO,
                                                                render_process=True))
        ref = SimSource(_scenario(), vehicle, SimSourceOptions(stereo_size=STEREO,
                                                               render_process=False))
        ref.start()
        proc.start()
        vehicle.fly_until(3.0, facing_yaw(ref.sim_rig.scene))
        yield ref, proc
    finally:
        for source in (ref, proc):
            if source is not None:
                source.close()


def _same_step(a, b) -> None:
    assert a.index == b.index and a.skipped == b.skipped
    pa, pb = a.packet, b.packet
    assert pa.t == pb.t
    assert np.array_equal(pa.stereo.left, pb.stereo.left)
    assert np.array_equal(pa.stereo.right, pb.stereo.right)
    assert (pa.color is None) == (pb.color is None)
    if pa.color is not None:
        assert np.array_equal(pa.color.image, pb.color.image)
        assert np.array_equal(pa.color.depth, pb.color.depth)
        assert np.array_equal(pa.color.plane_ids, pb.color.plane_ids)
        assert sorted(pa.color.planes) == sorted(pb.color.planes)
    assert [s.t for s in pa.imu] == [s.t for s in pb.imu] and pa.imu
    for name in ("world_from_body", "person_position", "person_velocity"):
        assert np.array_equal(getattr(a.truth, name), getattr(b.truth, name))


def test_render_process_frames_equal_the_in_process_frames(pair):
    ref, proc = pair
    so = proc.sim_rig.sensor_options
    # nothing metered before the first frame: the exposures below are the child's doing
    assert proc.sim_rig.color_sensor.exposure_s == so.color.exposure_s
    assert proc.sim_rig.stereo_sensor.exposure_s == so.stereo.exposure_s
    # VIO-only and full steps, read directly and prefetched, with skipped steps between
    plan = [(0, False, False), (1, False, True), (2, True, False), (4, False, True),
            (5, True, True), (9, True, False), (10, False, True), (14, True, True)]
    for k, full, prefetch in plan:
        steps = []
        for source in (ref, proc):
            if prefetch:
                source.prefetch(k, full)
            steps.append(source.read(k, full))
            assert source.last_prefetched == prefetch
            assert 0.0 < source.last_render_s < 5.0
        _same_step(*steps)
        assert (steps[1].packet.color is not None) == full
        if k == 0:  # the stereo exposure is metered on the episode's first frame, the
            assert proc.sim_rig.stereo_sensor.exposure_s != so.stereo.exposure_s  # colour
            assert proc.sim_rig.color_sensor.exposure_s == so.color.exposure_s  # on its first full
        # the parent's sensors carry the child's exposures, as the in-process rig's own
        for name in ("color_sensor", "stereo_sensor"):
            assert getattr(proc.sim_rig, name).exposure_s == \
                getattr(ref.sim_rig, name).exposure_s
    assert proc.sim_rig.color_sensor.exposure_s != so.color.exposure_s


def test_the_parent_rig_renders_as_the_child_after_mirroring(pair):
    # the parent's rig, with the mirrored metering state, renders the child's frame: what the
    # planner and the tests that render with source.sim_rig rely on
    _, proc = pair
    k = proc.latest_index()
    step = proc.read(k, full=True)
    packet, truth = proc.sim_rig.packet(k, stereo=True, with_person=True)
    assert np.array_equal(step.packet.color.image, packet.color.image)
    assert np.array_equal(step.packet.stereo.left, packet.stereo.left)
    assert truth.exposure_s["color"] == proc.sim_rig.color_sensor.exposure_s


def test_the_rig_fingerprint_tells_rigs_that_render_differently_apart(pair):
    # the source refuses a child whose rig's fingerprint differs from its own (checked when
    # the pair was built: the same scenario gives the same digest in both processes)
    ref, proc = pair
    assert rig_fingerprint(ref.sim_rig) == rig_fingerprint(proc.sim_rig)
    for change in ({"seed": ref.sim_rig.seed + 1},
                   {"stereo_camera": ref.sim_rig.stereo_camera.scaled(320, 240)}):
        other = copy.copy(ref.sim_rig)
        other.__dict__.update(change)
        assert rig_fingerprint(other) != rig_fingerprint(ref.sim_rig), change


def test_a_fixed_flights_parent_rig_never_loads_the_light_transport(pair, monkeypatch):
    # with the render process the parent's rig renders no frames: only the relay-wall planner
    # uses its transport (pathfinder fly preloads it for that planner alone)
    import sim.transport

    ref, proc = pair
    assert proc.sim_rig.transport_loaded  # preload_transport's default: built at start-up
    built = []

    class Counted(sim.transport.LightTransport):
        def __init__(self, *args, **kwargs) -> None:
            built.append(args[0].name)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(sim.transport, "LightTransport", Counted)  # this process's only
    vehicle = ScriptedVehicle()
    source = SimSource(_scenario(), vehicle, SimSourceOptions(
        stereo_size=STEREO, render_process=True, warm_up=False), preload_transport=False)
    try:  # the child's rig agreed with the parent's (rig_fingerprint), without its transport
        source.start()
        vehicle.fly_until(1.0, facing_yaw(source.sim_rig.scene))
        source.read(0, full=False)
        source.prefetch(1, full=True)
        step = source.read(1, full=True)
        assert step.packet.color is not None and source.sim_rig.color_sensor.metered
        assert built == [] and not source.sim_rig.transport_loaded
        # the active planner's first use builds it: the light of an eagerly built transport
        person = source.sim_rig.person.pose(0.5)
        np.testing.assert_array_equal(source.sim_rig.transport.radiance_flat(person),
                                      ref.sim_rig.transport.radiance_flat(person))
        assert built == [source.sim_rig.scene.name] and source.sim_rig.transport_loaded
    finally:
        source.close()


def test_an_error_in_the_child_comes_back_with_its_text():
    worker = RenderWorker(None, 16)  # no scenario: the child's SimRig.from_scenario fails
    try:
        began = time.monotonic()
        with pytest.raises(MissionsError, match=r"render process failed while building its "
                                                r"rig: AttributeError: .*NoneType"):
            worker.wait_ready(timeout_s=60.0)
        assert time.monotonic() - began < 60.0
        with pytest.raises(MissionsError, match="render process .* failed to start"):
            worker.reset()
    finally:
        worker.close()
    assert not worker._process.is_alive()


def test_a_dead_render_process_is_a_named_error_on_the_next_read():
    vehicle = ScriptedVehicle()
    source = SimSource(_scenario(), vehicle, SimSourceOptions(stereo_size=STEREO,
                                                              render_process=True,
                                                              warm_up=False))
    try:
        source.start()
        vehicle.fly_until(1.0, facing_yaw(source.sim_rig.scene))
        assert source.read(0, full=False).packet.stereo is not None
        pid = source._worker.pid
        os.kill(pid, signal.SIGKILL)
        source.prefetch(1, full=True)
        began = time.monotonic()
        with pytest.raises(MissionsError, match=rf"render process \(pid {pid}\) died while "
                                                r"rendering step 1: it was killed by signal 9"):
            source.read(1, full=True)
        assert time.monotonic() - began < 5.0
        with pytest.raises(MissionsError, match="render process .* cannot serve .* died"):
            source.read(2, full=False)  # and stays an error, at once
    finally:
        began = time.monotonic()
        source.close()
        source.close()  # idempotent
        assert time.monotonic() - began < 5.0


def test_the_child_does_not_outlive_its_parent(tmp_path):
    # a parent killed outright (no atexit, no close): its child sees EOF on the pipe and exits
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from missions.sources.render_worker import RenderWorker, rig_fingerprint
        from missions.sources.sim import SimSourceOptions, with_cameras
        from sim.scenario import Scenario
        from tests.missions.test_sources_sim import SMALL
        scenario = with_cameras(Scenario.model_validate(SMALL),
                                SimSourceOptions(stereo_size={STEREO!r}))
        worker = RenderWorker(scenario, 16, warm_up=False)
        worker.wait_ready()
        print(worker.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    out = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True,
                         text=True, timeout=120, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == -signal.SIGKILL, out.stderr
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10.0
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(pid)


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie nobody reaped counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
