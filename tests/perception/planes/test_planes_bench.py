"""The planes benchmark's scoring rules (missions/bench/planes.py) on known answers."""

import numpy as np
from planes_synth import body_pose, hall_scene, make_rig, pose_estimate, render_frame

from missions.bench import planes as bench
from perception.planes.frontend import PlanesFrontend
from perception.planes.options import DetectorOptions, PlanesOptions


def test_best_matches_scores_big_relay_walls_only():
    ids = np.full((10, 10), -1, np.int32)
    ids[:, :6] = 1        # 60 %: relay
    ids[:, 6:9] = 2       # 30 %: not relay
    ids[0, 9] = 3         # 1 %: too small
    half = np.zeros((10, 10), bool)
    half[:, :3] = True
    out = bench.best_matches(ids, [half, ids == 1], 0.05, {1: True, 2: False, 3: True})
    assert out == {1: (1.0, 1)}
    assert bench.best_matches(ids, [half], 0.05, {1: True})[1] == (0.5, 0)
    assert bench.best_matches(ids, [], 0.05, {1: True})[1] == (0.0, -1)


def test_id_consistency_counts_switches_and_misses():
    frames = [{1: 7, 2: 9}, {1: 7, 2: 9}, {1: 8, 2: None}, {1: 8, 2: 9}]
    cons, pairs = bench.id_consistency(frames)
    # pairs after each wall's first frame: wall 1: 7->7 ok, 7->8 switch, 8->8 ok;
    # wall 2: 9->9 ok, miss, back to 9 ok.
    assert pairs == 6 and np.isclose(cons, 4 / 6)


def test_alignment_is_zero_with_exact_poses_and_grows_with_pose_noise():
    scene = hall_scene()
    planes = scene.planes()
    rig = make_rig((160, 120), (160, 120))
    poses = [body_pose(1.0, 2.0, 1.5, 92), body_pose(1.3, 2.3, 1.5, 86, 2)]
    results = {}
    for name, noise in (("exact", None), ("noisy", bench.VioLikeNoise(3, 0.3, 0.01))):
        fe = PlanesFrontend(rig, PlanesOptions(detector=DetectorOptions(kind="oracle")))
        steps = []
        for k, wb in enumerate(poses):
            f = render_frame(scene, rig, wb, t=0.5 * k, planes=planes)
            est = wb if noise is None else noise(wb)
            r = fe.process(f.color, None, pose_estimate(0.5 * k, est))
            steps.append((r, wb @ rig.body_from_color, f.color.plane_ids))
        (r1, T1, ids1), (r0, T0, ids0) = steps[1], steps[0]
        patch = next(p for p in r1.patches if p.plane_id == r0.planes[0].plane_id)
        cur = next(p for p in r1.planes if p.plane_id == patch.plane_id)
        old = next(p for p in r0.planes if p.plane_id == patch.plane_id)
        wall = planes[cur.detection.truth_id]
        results[name] = bench.alignment_errors(old, cur, patch, T0, T1, wall, rig.color,
                                               ids0, ids1)
    assert len(results["exact"]) > 100 and results["exact"].max() < 1e-6
    assert np.sqrt(np.mean(results["noisy"] ** 2)) > 0.1


def test_registration_takes_a_pose_errors_misalignment_back():
    # the bench's truth-based misalignment of the second view, whose pose is 0.5 deg off:
    # registered to the first view, the wall's pixels show the same wall points again
    from perception.geometry import se3, so3_exp
    from perception.planes.options import RectifyOptions, RegistrationOptions

    scene = hall_scene()
    planes = scene.planes()
    rig = make_rig((160, 120), (320, 240))
    poses = [body_pose(1.0, 2.0, 1.5, 92), body_pose(1.4, 2.4, 1.6, 84, 3, 2)]
    err = se3(so3_exp([0, 0, np.radians(0.5)]))
    rms = {}
    for reg in (False, True):
        fe = PlanesFrontend(rig, PlanesOptions(
            detector=DetectorOptions(kind="oracle"), rectify=RectifyOptions(resolution_m=0.03),
            registration=RegistrationOptions(enabled=reg)))
        steps = []
        for k, wb in enumerate(poses):
            f = render_frame(scene, rig, wb, t=0.5 * k, planes=planes, noise=0.0, max_freq=3.0)
            r = fe.process(f.color, None, pose_estimate(0.5 * k, wb if k == 0 else err @ wb))
            steps.append((r, wb @ rig.body_from_color, f.color.plane_ids))
        (r1, T1, ids1), (r0, T0, ids0) = steps[1], steps[0]
        door = next(p for p in r1.planes if p.detection.truth_id == 1)
        patch = next(p for p in r1.patches if p.plane_id == door.plane_id)
        old = next(p for p in r0.planes if p.plane_id == door.plane_id)
        e = bench.alignment_errors(old, door, patch, T0, T1, planes[1], rig.color, ids0, ids1)
        rms[reg] = float(np.sqrt(np.mean(e ** 2)))
    assert rms[False] > 1.0 and rms[True] < 0.25 * rms[False]
