"""The closed loop flown end to end: built-in SITL over MAVLink, the simulator rendering from
the reported pose, the perception pipeline, external vision back to the autopilot."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from test_sources_sim import SMALL

from flight.links import api_url
from flight.mission import load_mission
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import connect_vehicle
from missions.errors import MissionsError
from missions.loop import BuiltinSitl, ClosedLoop, LoopOptions, rmse, step_cost
from missions.planner import MissionPilot
from missions.sources.sim import SimSource, SimSourceOptions
from perception.nlos.infer import NlosEstimator
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import InferOptions, preset
from perception.pipeline import PerceptionPipeline, PipelineOptions
from sim.scenario import Scenario
from tests.flight.conftest import free_instance

MISSION = """
name = "short"
cruise_speed = 1.0
[geofence]
max_altitude = 2.5
polygons = [{points = [[-1.5, -1.5], [4.5, -1.5], [4.5, 3.5], [-1.5, 3.5]]}]
[[items]]
type = "takeoff"
altitude = 1.2
[[items]]
type = "waypoint"
position = [1.5, 1.0, 1.2]
yaw_deg = 90
[[items]]
type = "land"
"""
SUMMARY_KEYS = {"rmse_x_mm", "rmse_v_mm_s", "centre_rmse_x_mm", "still_rmse_v_mm_s",
                "duration_s", "realtime_factor", "planner", "walls_used"}


class Log:
    """A recorder that keeps what it was told."""

    def __init__(self, interrupt_in_air: bool = False) -> None:
        self.calls: list[str] = []
        self.estimations: list = []
        self.summary = None
        self.interrupt_in_air = interrupt_in_air

    def start(self, run):
        self.calls.append("start")
        self.run = run

    def camera_step(self, step, pose, vehicle):
        self.calls.append("camera")
        if self.interrupt_in_air and vehicle is not None and vehicle.position[2] > 0.6:
            raise KeyboardInterrupt  # Ctrl-C arriving while the vehicle flies

    def estimation_step(self, t, result, truth):
        self.estimations.append((t, result, truth))

    def event(self, t, kind, message=""):
        self.calls.append(f"event:{kind}")

    def close(self, summary):
        self.calls.append("close")
        self.summary = summary


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=2.0, instance=instance)).start()
    vehicle = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
    vehicle.wait_ready(timeout=30.0)
    plan = tmp_path_factory.mktemp("mission") / "short.toml"
    plan.write_text(MISSION)
    first = SimSource(Scenario.model_validate(SMALL), vehicle,
                      SimSourceOptions(stereo_size=(160, 120)))
    opts = preset("tiny")
    estimator = NlosEstimator.from_network(NlosPatchNet(opts.net), opts, Normalisation(),
                                           InferOptions(precision="fp32"))
    yield SimpleNamespace(sitl=sitl, vehicle=vehicle, mission=load_mission(plan),
                          rig=first.sim_rig, estimator=estimator)
    first.close()
    vehicle.close()
    sitl.stop()


def fly(world, recorder, options=None):
    source = SimSource(Scenario.model_validate(SMALL), world.vehicle,
                       SimSourceOptions(stereo_size=(160, 120), warm_up=False), rig=world.rig)
    pipeline = PerceptionPipeline(source.rig, world.estimator, PipelineOptions.model_validate(
        {"planes": {"detector": {"kind": "oracle"}}}),
        initial_pose=world.vehicle.latest().world_from_body)
    pilot = MissionPilot(world.vehicle, world.mission)
    loop = ClosedLoop(world.vehicle, source, pipeline, pilot, recorder,
                      options or LoopOptions(ground_s=1.0))
    return loop, loop.run()


def test_a_mission_flown_end_to_end(world):
    log = Log()
    _loop, s = fly(world, log)
    assert SUMMARY_KEYS <= set(s) and s["planner"] == "fixed" and not s["interrupted"]
    # flown and landed
    assert s["pilot"]["mission_finished"] and not world.vehicle.latest().in_air
    assert s["duration_s"] > 3.0
    # the recorder saw the whole run, in order
    assert log.calls[0] == "start" and log.calls[-1] == "close" and log.summary is s
    assert log.calls.count("camera") == s["frames"] and len(log.estimations) == \
        s["estimation_steps"]
    # estimation at the 2 Hz schedule (on the run clock), never dropped
    t = np.array(s["series"]["t"])
    assert np.allclose(t, np.round(t * 2) / 2, atol=1e-6) and np.all(np.diff(t) > 0)
    assert np.all(np.isclose(np.diff(t), 0.5))
    # frames processed plus frames skipped cover the whole run: none lost
    last = round(t[-1] * 20)
    assert s["frames"] + s["frames_skipped"] >= last
    # the figures follow from the series: the room-centre answer against the truth
    truth = np.array(s["series"]["truth"], dtype=float)  # None (JSON null) -> NaN
    est = np.array(s["series"]["estimate"], dtype=float)
    ok = np.isfinite(est).all(1)
    assert s["scored_steps"] == ok.sum() > 3
    centre = np.array([1.5, 5.65])
    assert s["centre_rmse_x_mm"] == pytest.approx(
        1000 * rmse(np.broadcast_to(centre, (ok.sum(), 2)), truth[ok, :2]))
    assert s["rmse_x_mm"] == pytest.approx(1000 * rmse(est[ok, :2], truth[ok, :2]))
    assert s["still_rmse_v_mm_s"] == pytest.approx(
        1000 * np.sqrt(np.mean(np.sum(truth[ok, 2:] ** 2, axis=1))))
    assert set(s["walls_used"]) <= {int(k) for k in s["wall_steps"]}
    # VIO went back to the autopilot as external vision, where the vehicle was
    assert s["vio"]["odometry_sent"] > 0
    vision = world.sitl.vision()
    assert vision is not None
    # VIO tracked (a diverged filter is metres off). The loop drops the VIO frames it cannot
    # afford, so the error grows with the host's load: 0.63 m measured with the whole suite
    # on 2 cores (-n 2), well under 0.5 m alone.
    assert s["vio"]["position_rmse_m"] < 1.0


def test_ctrl_c_lands_and_still_reports(world):
    log = Log(interrupt_in_air=True)
    _, s = fly(world, log)
    assert s["interrupted"] and log.summary is s and log.calls[-1] == "close"
    assert "event:interrupted" in log.calls and "event:landed" in log.calls
    assert not world.vehicle.latest().in_air  # landed before the loop returned
    assert s["estimation_steps"] == len(log.estimations) > 0


class _FakeSource:
    def __init__(self, latest):
        self.latest, self.info = latest, SimpleNamespace(rate_hz=20.0)

    def latest_index(self):
        return self.latest


def test_falling_behind_drops_vio_frames_but_no_estimation_step():
    pipe = SimpleNamespace(next_estimation_t=1.0)  # the next estimation step is frame 20
    loop = ClosedLoop(None, _FakeSource(latest=30), pipe, None, options=LoopOptions(
        max_lag_frames=2))
    assert loop._next_index(12) == 20   # behind: jump, but stop at the estimation frame
    pipe.next_estimation_t = 2.0        # the next estimation step is in the future
    assert loop._next_index(20) == 30   # jump to the newest complete frame
    loop.source.latest = 22
    assert loop._next_index(20) == 21   # within the lag allowance: every frame


def test_decimation_fits_the_load_and_keeps_estimation_frames():
    pipe = SimpleNamespace(next_estimation_t=None,
                           options=SimpleNamespace(estimation_rate_hz=2.0))
    vehicle = SimpleNamespace(vehicle_time=10.0)
    loop = ClosedLoop(vehicle, _FakeSource(latest=5), pipe, None,
                      options=LoopOptions(decimate=True))
    assert loop._strides_allowed() == [1, 2, 5, 10]
    # 2 Hz x 100 ms + 18 Hz x 40 ms = 0.92 s per second: too much; every 2nd frame: 0.52
    loop._ema = {True: 0.1, False: 0.04}
    loop._update_stride(time.monotonic() - 10.0, 0.0)  # the vehicle at 1x
    assert loop.stride == 2
    assert loop._next_index(3) == 4 and loop._next_index(4) == 6
    vehicle.vehicle_time = 40.0  # at 4x only the estimation frames fit (0.2 x 4 = 0.8 s)
    loop._update_stride(time.monotonic() - 10.0, 0.0)
    assert loop.stride == 10 and loop._next_index(0) == 10
    # off (the default): every frame, the lag rule alone drops what the loop cannot keep up with
    loop.options = LoopOptions()
    loop.stride = 1
    loop._update_stride(time.monotonic() - 10.0, 0.0)
    assert loop.stride == 1


def test_a_step_costs_the_slower_of_overlapped_work_or_the_sum_of_serial_work():
    # 80 ms in all, 30 of them in the read, 10 of those waiting for the telemetry
    camera = SimpleNamespace(last_wait_s=0.01)  # renders nothing (a device, a recording)
    assert step_cost(0.08, 0.03, camera) == pytest.approx(0.07)
    # rendered inside the read (20 ms): render + perception, one after the other
    serial = SimpleNamespace(last_wait_s=0.01, last_render_s=0.02, last_prefetched=False)
    assert step_cost(0.08, 0.03, serial) == pytest.approx(0.07)
    # rendered on the render thread while the loop worked on the step before: the pace is
    # the slower of the two, perception's 50 ms here, or a render of 60 ms
    overlapped = SimpleNamespace(last_wait_s=0.01, last_render_s=0.02, last_prefetched=True)
    assert step_cost(0.08, 0.03, overlapped) == pytest.approx(0.05)
    overlapped.last_render_s = 0.06
    assert step_cost(0.08, 0.03, overlapped) == pytest.approx(0.06)


def test_the_pilot_starts_beside_the_loop_and_its_error_reaches_the_loop():
    class SlowPilot:
        def __init__(self, error: Exception | None = None) -> None:
            self.error, self.release = error, threading.Event()

        def start(self) -> None:
            self.release.wait(5.0)  # uploading, arming: round trips to the vehicle
            if self.error is not None:
                raise self.error

    pilot = SlowPilot()
    loop = ClosedLoop(None, _FakeSource(latest=0), None, pilot)
    assert not loop._pilot_started()
    loop._start_pilot()  # returns while the pilot is held back: the camera steps go on
    assert not loop._pilot_started()
    pilot.release.set()
    assert loop._pilot_started(wait_s=2.0)
    failing = SlowPilot(MissionsError("arming refused"))
    loop = ClosedLoop(None, _FakeSource(latest=0), None, failing)
    loop._start_pilot()
    failing.release.set()
    with pytest.raises(MissionsError, match="arming refused"):
        loop._pilot_started(wait_s=2.0)


def test_builtin_sitl_refuses_bad_options():
    with pytest.raises(MissionsError, match="built-in SITL"):
        BuiltinSitl(speed=-1.0).start()


def test_rmse_of_a_constant_offset():
    a = np.zeros((4, 2))
    b = np.tile([0.3, 0.4], (4, 1))
    assert rmse(a, b) == pytest.approx(0.5)
    assert math.isnan(rmse(np.zeros((0, 2)), np.zeros((0, 2))))


def test_the_hidden_space_centre_becomes_the_nlos_prior_unless_set():
    from missions.loop import with_hidden_centre
    from perception.pipeline import NlosStageOptions

    assert "hidden_center" in NlosStageOptions.model_fields
    o = with_hidden_centre(PipelineOptions(), np.array([1.5, 5.65]))
    assert o.nlos.hidden_center == (1.5, 5.65)
    mine = PipelineOptions.model_validate({"nlos": {"hidden_center": [0.0, 4.0]}})
    assert with_hidden_centre(mine, np.array([1.5, 5.65])).nlos.hidden_center == (0.0, 4.0)
    assert with_hidden_centre(PipelineOptions(), None).nlos.hidden_center is None
