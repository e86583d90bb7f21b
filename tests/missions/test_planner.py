"""The relay-wall planner: its information proxy against the forward-model Fisher information,
its constraints, its decisions, and the active pilot flown against the built-in SITL."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_loop import MISSION, Log
from test_sources_sim import SMALL

from flight.links import api_url
from flight.mission import load_mission
from flight.sitl import SitlOptions, SitlVehicle
from flight.vehicle import connect_vehicle
from missions.errors import MissionsError
from missions.loop import ClosedLoop, LoopOptions
from missions.planner import (
    ActivePilot,
    Candidate,
    PlannerOptions,
    RelayWallPlanner,
    mission_flight_time,
)
from missions.sources.sim import SimSource, SimSourceOptions
from perception.geometry import yaw_pitch_roll_to_rot
from perception.nlos.infer import NlosEstimator
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import InferOptions, preset
from perception.pipeline import PerceptionPipeline, PipelineOptions
from perception.types import PersonEstimate
from sim import crb
from sim.scenario import Scenario
from tests.flight.conftest import free_instance


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    plan = tmp_path_factory.mktemp("mission") / "short.toml"
    plan.write_text(MISSION)
    mission = load_mission(plan)
    from sim.rig import SimRig

    rig = SimRig.from_scenario(Scenario.model_validate(SMALL))
    planner = RelayWallPlanner(rig, mission, PlannerOptions(kind="active", grid_m=1.0,
                                                            yaws=6))
    yield SimpleNamespace(rig=rig, mission=mission, planner=planner)
    rig.close()


def _pose(c: Candidate) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = yaw_pitch_roll_to_rot(c.yaw)
    T[:3, 3] = c.position
    return T


def test_the_proxy_agrees_with_the_forward_model_fisher_information(setup):
    pl, rig = setup.planner, setup.rig
    xy = rig.scene.hidden_space.centre[:2]
    F = pl.fisher(xy)
    jac = pl.jacobian(xy)
    gains = pl.gains(None)
    picks = [int(np.argmax(gains)), int(np.argmin(gains)), len(pl.candidates) // 2]
    for k in picks:
        exact = crb.view_fisher(rig.scene, rig.transport, rig.renderer, rig.color_sensor,
                                _pose(pl.candidates[k]) @ rig.rig.body_from_color, jac,
                                exposure_s=pl.exposure_s, detail=rig.detail)
        if np.trace(exact.fim) == 0:
            assert np.trace(F[k]) == 0
            continue
        assert np.trace(F[k]) / np.trace(exact.fim) == pytest.approx(1.0, abs=0.2)
        assert crb.crb_of(F[k]) / exact.crb_m == pytest.approx(1.0, abs=0.2)


def test_candidates_keep_clear_inside_the_camera_space_and_the_fence(setup):
    pl, rig = setup.planner, setup.rig
    p = np.array([c.position for c in pl.candidates])
    cs, hs = rig.scene.camera_space, rig.scene.hidden_space
    assert np.all(cs.contains(p, margin=pl.options.margin_m - 1e-9))
    assert not np.any(hs.contains(p))
    assert np.all(setup.mission.geofence.contains(p))
    assert np.allclose(p[:, 2], 1.2)  # the mission's altitude
    # no surface within the margin in any horizontal direction
    for a in np.linspace(0, 2 * math.pi, 16, endpoint=False):
        d = np.array([math.cos(a), math.sin(a), 0.0]) * (pl.options.margin_m - 0.01)
        assert not np.any(rig.transport.rectset.occluded(p, p + d))
    assert len({round(c.yaw, 6) for c in pl.candidates}) == 6


def test_legs_through_walls_are_not_reachable(setup):
    pl = setup.planner
    start = np.array([1.5, 1.0, 1.2])
    clear = np.array([[0.0, 0.0, 1.2], [3.0, 2.0, 1.2]])
    behind_the_door_wall = np.array([[0.0, 5.0, 1.2]])  # the hidden room
    assert pl.reachable(start, clear).all()
    assert not pl.reachable(start, behind_the_door_wall).any()


def test_information_gain_grows_with_frames_and_shrinks_with_knowledge(setup):
    pl = setup.planner
    g = pl.gains(None)
    assert np.all(g >= 0) and g.max() > 0
    longer = RelayWallPlanner.__new__(RelayWallPlanner)
    longer.__dict__.update(pl.__dict__)
    longer.options = pl.options.model_copy(update={"horizon_s": 4 * pl.options.horizon_s})
    assert np.all(longer.gains(None) >= g - 1e-9) and longer.gains(None).max() > g.max()
    # a confident belief leaves less to learn than a vague one at the same place
    mu = setup.rig.scene.hidden_space.centre[:2]
    vague = PersonEstimate(0.0, mu, np.zeros(2), np.diag([1.0, 1.0, 0.1, 0.1]))
    sure = PersonEstimate(0.0, mu, np.zeros(2), np.diag([0.01, 0.01, 0.1, 0.1]))
    assert np.all(pl.gains(sure) <= pl.gains(vague) + 1e-9)


def test_belief_samples(setup):
    pl, hs = setup.planner, setup.rig.scene.hidden_space
    s, P = pl.belief(None)
    assert len(s) == 9 and np.all(hs.contains(s))
    assert np.allclose(np.diag(P), (hs.size[:2] ** 2) / 12 + pl.options.belief_floor_m ** 2)
    mu = np.array([1.0, 5.0])
    est = PersonEstimate(0.0, mu, np.zeros(2), np.diag([0.04, 0.09, 1.0, 1.0]))
    s, P = pl.belief(est)
    assert len(s) == 5 and np.allclose(s[0], mu)
    assert np.allclose(sorted(np.linalg.norm(s[1:] - mu, axis=1)),
                       sorted(np.sqrt([0.05, 0.05, 0.1, 0.1])), atol=1e-9)


def test_plans_pick_the_best_score_fall_back_and_keep(setup):
    pl = setup.planner
    here, yaw = np.array([1.5, 1.0, 1.2]), math.pi / 2
    plan = pl.plan(here, yaw, None)
    assert plan.candidate is not None and plan.reason == "best"
    gain, travel = pl.gains(None), pl.travel_time(here, yaw)
    p = np.array([c.position for c in pl.candidates])
    ok = (pl.texture_fraction >= pl.options.min_texture_fraction) & pl.reachable(here, p)
    def index(candidate):
        return next(i for i, c in enumerate(pl.candidates) if c is candidate)

    picked = index(plan.candidate)
    assert ok[picked]  # reachable, and enough texture in view for VIO

    def with_cost(nats_per_s):
        other = RelayWallPlanner.__new__(RelayWallPlanner)
        other.__dict__.update(pl.__dict__)
        other.options = pl.options.model_copy(update={"time_cost_nats_per_s": nats_per_s,
                                                      "min_gain_nats": 0.0})
        return index(other.plan(here, yaw, None).candidate)

    # the two ends of the trade-off: free travel -> the most informative feasible viewpoint;
    # dear travel -> the quickest to reach
    assert gain[with_cost(0.0)] == pytest.approx(gain[ok].max())
    assert travel[with_cost(1e9)] == pytest.approx(travel[ok].min())
    assert gain[picked] >= gain[with_cost(1e9)] and travel[picked] <= travel[with_cost(0.0)]
    score = np.where(ok, gain - pl.options.time_cost_nats_per_s * travel, -np.inf)
    # nothing informative enough: fall back to the mission
    strict = RelayWallPlanner.__new__(RelayWallPlanner)
    strict.__dict__.update(pl.__dict__)
    strict.options = pl.options.model_copy(update={"min_gain_nats": 1e6})
    assert strict.plan(here, yaw, None).candidate is None
    # hysteresis: a nearly as good current viewpoint is kept
    runner_up = pl.candidates[int(np.argsort(score)[-2])]
    sticky = RelayWallPlanner.__new__(RelayWallPlanner)
    sticky.__dict__.update(pl.__dict__)
    sticky.options = pl.options.model_copy(update={"hysteresis_nats": 1e6})
    assert sticky.plan(here, yaw, None, current=runner_up).candidate is runner_up


def test_flight_time_of_the_default_mission():
    from pathlib import Path

    m = load_mission(Path(__file__).resolve().parents[2] / "missions/plans/default.plan")
    # up 1.5 m at 1 m/s, legs (0,0)-(0,2)-(4,2)-(4,4)-(0,4)-(0,0) at 1 m/s, down at 0.7 m/s
    assert mission_flight_time(m, np.zeros(3), 1.0, 1.0, 0.7) == pytest.approx(
        1.5 + 16.0 + 1.5 / 0.7, abs=0.01)


def test_the_active_pilot_plans_off_the_loops_thread(setup):
    """A re-plan runs on the planner's thread: the loop's update returns at once, steers
    toward the current target meanwhile, and takes the plan at the first update after it is
    ready (a planner error is raised there)."""
    import threading

    class SlowPlanner:
        def __init__(self, planner, release: threading.Event) -> None:
            self.inner, self.release = planner, release
            self.options, self.altitude = planner.options, planner.altitude
            self.threads: list[str] = []

        def plan(self, *args):
            self.threads.append(threading.current_thread().name)
            assert self.release.wait(5.0)
            return self.inner.plan(*args)

    class Vehicle:
        vehicle_time = 0.0

        def set_position_setpoint(self, *args) -> None:
            self.setpoint = args

    release = threading.Event()
    slow = SlowPlanner(setup.planner, release)
    pilot = ActivePilot(Vehicle(), setup.mission, slow, setup.planner.options.model_copy(
        update={"budget_s": 100.0}))
    pilot.phase, pilot._t_takeoff, pilot.setpoint = "active", 0.0, np.array([1.0, 1.0, 1.5])
    state = SimpleNamespace(position=np.array([1.0, 1.0, 1.5]), yaw=0.0, in_air=True)
    pilot.update(1.0, None, state)  # returns while the plan is held back: not blocked
    assert pilot.target is None and not pilot.plans
    pilot.update(1.05, None, state)  # not ready: nothing changes, no second plan started
    assert pilot.target is None and len(slow.threads) == 1
    assert slow.threads[0].startswith("planner")
    release.set()
    pilot._planning[1].result(timeout=30.0)
    pilot.update(1.1, None, state)
    assert pilot.target is not None and len(pilot.plans) == 1 and pilot.plans[0]["t"] == 1.0

    go = threading.Event()

    def broken(*args):
        assert go.wait(5.0)
        raise MissionsError("no belief")

    slow.plan = broken
    pilot.update(1.0 + pilot.options.replan_period_s, None, state)  # started, not failed yet
    go.set()
    pilot._planning[1].exception(timeout=5.0)
    with pytest.raises(MissionsError, match="no belief"):
        pilot.update(3.2, None, state)
    pilot._stop_planning()


def test_the_active_pilot_arms_before_its_exposure_weights_are_built(setup):
    """The start's information weights (0.1-0.8 s) are built on the planner's thread while the
    vehicle arms and climbs; the first plan runs after them, and their error is its error."""
    import threading

    built, release = [], threading.Event()

    class Planner:
        def __init__(self, planner) -> None:
            self.inner, self.options, self.altitude = planner, planner.options, planner.altitude
            self.rig = SimpleNamespace(color_sensor=SimpleNamespace(exposure_s=0.004))

        def set_exposure(self, exposure_s: float) -> None:
            assert release.wait(5.0)
            if exposure_s < 0:
                raise MissionsError("bad exposure")
            built.append((exposure_s, threading.current_thread().name))

        def plan(self, *args):
            assert built, "planned before the exposure weights were built"
            return self.inner.plan(*args)

    class Vehicle:
        vehicle_time = 0.0
        armed = False

        def latest(self):
            return None

        def arm(self) -> None:
            self.armed = True

        def takeoff(self, altitude: float, wait: bool = True) -> None:
            assert not wait

        def set_position_setpoint(self, *args) -> None:
            pass

    planner = Planner(setup.planner)
    vehicle = Vehicle()
    options = setup.planner.options.model_copy(update={"budget_s": 100.0})
    pilot = ActivePilot(vehicle, setup.mission, planner, options)
    pilot.start()  # returns while the planner is still being built: not blocked by it
    assert vehicle.armed and pilot.phase == "takeoff"
    assert not built  # still building
    pilot.phase, pilot.setpoint = "active", np.array([1.0, 1.0, 1.5])
    state = SimpleNamespace(position=np.array([1.0, 1.0, 1.5]), yaw=0.0, in_air=True)
    pilot.update(1.0, None, state)  # queued behind the weights
    release.set()
    pilot._planning[1].result(timeout=30.0)
    pilot.update(1.1, None, state)
    assert built == [(0.004, built[0][1])] and built[0][1].startswith("planner")
    assert pilot.target is not None and len(pilot.plans) == 1
    pilot._stop_planning()

    planner.rig.color_sensor.exposure_s = -1.0  # a start whose weights fail
    pilot = ActivePilot(vehicle, setup.mission, planner, options)
    pilot.start()
    pilot.phase, pilot.setpoint = "active", np.array([1.0, 1.0, 1.5])
    pilot.update(1.0, None, state)
    pilot._planning[1].exception(timeout=5.0)
    with pytest.raises(MissionsError, match="bad exposure"):
        pilot.update(1.1, None, state)
    pilot._stop_planning()


def test_the_active_pilot_flies_the_planners_viewpoints_and_lands(setup):
    instance = free_instance()
    sitl = SitlVehicle(SitlOptions(speed=2.0, instance=instance)).start()
    vehicle = connect_vehicle(api_url(instance), "pymavlink", timeout=15.0)
    try:
        vehicle.wait_ready(timeout=30.0)
        source = SimSource(Scenario.model_validate(SMALL), vehicle,
                           SimSourceOptions(stereo_size=(160, 120), warm_up=False),
                           rig=setup.rig)
        opts = preset("tiny")
        est = NlosEstimator.from_network(NlosPatchNet(opts.net), opts, Normalisation(),
                                         InferOptions(precision="fp32"))
        pipeline = PerceptionPipeline(source.rig, est, PipelineOptions.model_validate(
            {"planes": {"detector": {"kind": "oracle"}}, "pose_source": "truth"}))
        pilot = ActivePilot(vehicle, setup.mission, setup.planner,
                            setup.planner.options.model_copy(update={"budget_s": 12.0,
                                                                     "replan_period_s": 1.0}))
        log = Log()
        s = ClosedLoop(vehicle, source, pipeline, pilot, log, LoopOptions(ground_s=0.5)).run()
    finally:
        vehicle.close()
        sitl.stop()
    assert s["planner"] == "active" and not s["interrupted"] and pilot.done
    events = [e["kind"] for e in s["events"]]
    assert events.index("offboard") < events.index("return") < events.index("landed")
    plans = s["pilot"]["plans"]
    assert plans and all("target" in p for p in plans)
    # the vehicle went where the planner sent it, and stayed in the hall
    first = np.array(plans[0]["target"][:3])
    track = np.array(s["series"]["vehicle"], dtype=float)[:, :3]
    flying = track[track[:, 2] > 1.0]
    d = np.linalg.norm(flying - first, axis=1)
    assert d.min() < 0.5 * d[0] + 0.3  # it flew toward the first viewpoint
    cs = setup.rig.scene.camera_space
    assert np.all(cs.contains(track[:, :2], margin=0.2))
    # it flew its budget (take-off to touch-down: 12 s) and turned back in time to keep it
    # (the pilot decides on vehicle time at each processed frame, so up to a frame late)
    at = {e["kind"]: e["t"] for e in s["events"]}
    assert s["duration_s"] > 8.0, s["events"]
    assert at["return"] - at["takeoff"] < 12.0 - 1.2 / 0.7 + 2.0, s["events"]
