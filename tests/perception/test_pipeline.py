"""The perception pipeline on rendered packets: schedule, stage composition, options, errors."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from perception.config import validate
from perception.errors import ConfigError, InputError
from perception.nlos.infer import NlosEstimator
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import InferOptions, preset
from perception.pipeline import PerceptionPipeline, PipelineOptions, echo_options
from sim.rig import SimRig
from sim.scenario import Scenario

SMALL = {
    "name": "small", "seed": 3, "duration": 30.0,
    "world": {
        "camera_space": {"lo": [-1.5, -1.5, 0.0], "hi": [4.5, 3.5, 3.0]},
        "hidden_space": {"lo": [-0.5, 3.65, 0.0], "hi": [3.5, 7.65, 2.8]},
        "opening": {"lo": 1.0, "hi": 2.0, "height": 2.1},
        "keep_clear": [{"lo": [-1.0, -1.0, 0.0], "hi": [4.0, 3.0, 3.0]}],
        "lights": {"camera_grid": [2, 1], "hidden_grid": [1, 1]},
        "partitions": {"count": [0, 0]},
        "furniture": {"camera_count": [0, 0], "hidden_count": [0, 1]},
    },
    "path": {"min_walk_s": 30.0},
    "trajectory": {"pattern": "sweep_x", "origin": [1.5, 0.5, 1.5], "sweep_m": 1.0,
                   "sweep_speed_mps": 0.5},
    "transport": {"patch_size": 1.0, "relay_texel": 0.1, "relay_sample": 0.3,
                  "relay_indirect": 0.5, "other_texel": 0.5, "perturbation_patch_size": 1.5,
                  "map_size": 8},
    "camera": {"color": {"width": 128, "height": 128},
               "stereo": {"width": 320, "height": 240}},
}
FRAMES = 32
ORACLE = {"planes": {"detector": {"kind": "oracle"}}}


@pytest.fixture(scope="module")
def sim():
    rig = SimRig.from_scenario(Scenario.model_validate(SMALL))
    packets = list(rig.run(FRAMES))
    yield rig, packets
    rig.close()


@pytest.fixture(scope="module")
def estimator():
    opts = preset("tiny")
    net = NlosPatchNet(opts.net)
    return NlosEstimator.from_network(net, opts, Normalisation(), InferOptions(precision="fp32"))


def run(rig, packets, estimator, options, truth=False):
    pipe = PerceptionPipeline(rig.rig, estimator, options,
                              initial_pose=packets[0][1].world_from_body)
    return pipe, [pipe.step(p, tr.world_from_body if truth else None) for p, tr in packets]


def test_vio_runs_on_every_packet_and_estimation_at_two_hertz(sim, estimator):
    rig, packets = sim
    _, steps = run(rig, packets, estimator, PipelineOptions.model_validate(ORACLE))
    assert all(s.pose is not None for s in steps)
    est = [k for k, s in enumerate(steps) if s.estimation]
    assert est == [0, 10, 20, 30]  # 20 Hz camera, 2 Hz estimation from t = 0
    assert all("planes" not in s.timings for s in steps if not s.estimation)
    assert all({"vio", "planes", "nlos", "fusion", "total"} <= set(steps[k].timings)
               for k in est[1:])
    # VIO estimates the pose in the world frame it was started in
    err = np.linalg.norm(steps[-1].pose.world_from_body[:3, 3]
                         - packets[-1][1].world_from_body[:3, 3])
    # (measured 0.10 m after 0.88 m of flight, most of it from the first second's
    # initialisation; a VIO that lost track is metres off)
    assert err < 0.2


def test_difference_images_span_consecutive_estimation_steps(sim, estimator):
    rig, packets = sim
    pipe, steps = run(rig, packets, estimator, PipelineOptions.model_validate(
        {**ORACLE, "pose_source": "truth"}), truth=True)
    est = [s for s in steps if s.estimation]
    # the first estimation step has no previous one: walls are found, no patch yet
    assert est[0].planes.planes and not est[0].patches and est[0].person is None
    later = est[1:]
    assert all(s.patches and s.estimates for s in later)
    assert all(len(s.estimates) <= pipe.planes_per_step == 3 for s in later)
    for s in later:
        # the largest planes first, one estimate per chosen patch, in the wall's frame
        areas = [int(np.count_nonzero(p.valid)) for p in s.patches]
        assert areas == sorted(areas, reverse=True)
        assert [e.plane_id for e in s.estimates] == [p.plane_id for p in s.patches]
        assert all(np.allclose(e.world_from_plane, p.world_from_plane)
                   for e, p in zip(s.estimates, s.patches))
        assert s.person is not None and s.person.t == s.t
    assert pipe.last_person is later[-1].person


def test_planes_per_step_option_limits_the_network_input(sim, estimator):
    rig, packets = sim
    _, steps = run(rig, packets[:21], estimator, PipelineOptions.model_validate(
        {**ORACLE, "pose_source": "truth", "nlos": {"planes_per_step": 1}}), truth=True)
    assert all(len(s.estimates) <= 1 for s in steps)
    assert any(len(s.estimates) == 1 for s in steps)


def test_a_late_packet_is_still_an_estimation_step(sim, estimator):
    rig, packets = sim
    o = PipelineOptions.model_validate({**ORACLE, "pose_source": "truth"})
    keep = [p for k, p in enumerate(packets) if k != 10]  # the 0.5 s packet was dropped
    _, steps = run(rig, keep, estimator, o, truth=True)
    times = [round(s.t, 6) for s in steps if s.estimation]
    assert times == [0.0, 0.55, 1.0, 1.5]


def test_the_schedule_predicts_the_next_step_before_the_current_one_ran(sim, estimator):
    """``is_estimation_time(t, after=t_now)`` -- asked before the packet at ``t_now`` is
    stepped (the loop prefetches the next frame then) -- is what ``is_estimation_time(t)``
    says once it has been; with gaps in the packets too."""
    rig, packets = sim
    o = PipelineOptions.model_validate({**ORACLE, "pose_source": "truth"})
    pipe = PerceptionPipeline(rig.rig, estimator, o,
                              initial_pose=packets[0][1].world_from_body)
    keep = [p for k, p in enumerate(packets) if k not in (9, 10, 11, 19)]
    predicted, actual = [], []
    for (p, tr), (q, _) in itertools.pairwise(keep):
        predicted.append(pipe.is_estimation_time(q.t, after=p.t))
        pipe.step(p, tr.world_from_body)
        actual.append(pipe.is_estimation_time(q.t))
    assert predicted == actual
    assert sum(actual) == 3  # 0.6 s (after the gap), 1.0 s, 1.5 s


def test_pipeline_is_deterministic(sim, estimator):
    rig, packets = sim
    o = PipelineOptions.model_validate(ORACLE)
    _, a = run(rig, packets, estimator, o)
    _, b = run(rig, packets, estimator, o)
    for x, y in zip(a, b):
        assert np.array_equal(x.pose.world_from_body, y.pose.world_from_body)
        assert (x.person is None) == (y.person is None)
        if x.person is not None:
            assert np.array_equal(x.person.position, y.person.position)


def test_truth_pose_source_needs_the_true_pose(sim, estimator):
    rig, packets = sim
    pipe = PerceptionPipeline(rig.rig, estimator, PipelineOptions(pose_source="truth"))
    with pytest.raises(InputError, match="true_pose"):
        pipe.step(packets[0][0])
    with pytest.raises(InputError, match="4x4"):
        pipe.step(packets[0][0], np.full((4, 4), np.nan))


def test_an_estimation_step_without_colour_is_flagged(sim, estimator):
    rig, packets = sim
    pipe = PerceptionPipeline(rig.rig, estimator, PipelineOptions(pose_source="truth"))
    p, tr = packets[0]
    step = pipe.step(dataclasses.replace(p, color=None), tr.world_from_body)
    assert step.estimation and step.flags == ("no_color",) and step.person is None


def test_options_are_validated_and_echoed():
    with pytest.raises(ConfigError, match=r"fly.toml: field 'fusion.mode'"):
        validate({"fusion": {"mode": "bogus"}}, PipelineOptions, "fly.toml")
    with pytest.raises(ConfigError, match=r"field 'estimation_rate_hz'"):
        validate({"estimation_rate_hz": 0}, PipelineOptions, "fly.toml")
    lines = echo_options(PipelineOptions()).splitlines()
    assert "estimation_rate_hz = 2.0" in lines
    assert "fusion.mode = 'weighted'" in lines
    assert "planes.detector.kind = 'ransac'" in lines
    assert all(" = " in line for line in lines)
