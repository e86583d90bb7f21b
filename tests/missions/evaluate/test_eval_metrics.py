"""Trial metrics, the result document's schema, the targets and the tables."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from missions.evaluate import schema, table
from missions.evaluate.crb import (
    bayesian_bound,
    pick_times,
    prior_information,
    velocity_bounds,
)
from missions.evaluate.metrics import mean_std, method_summary, trial_errors


def test_trial_errors_are_the_papers_rmse():
    truth = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    est = truth + np.array([[0.3, 0.4], [0.0, 0.0], [0.0, -0.5]])
    v = np.ones((3, 2))
    e = trial_errors(3, est, truth, v + 0.1, v)
    assert e.ate_m == pytest.approx([0.5, 0.0, 0.5])
    assert e.rmse_x_m == pytest.approx(math.sqrt((0.25 + 0.25) / 3))
    assert e.rmse_v_mps == pytest.approx(math.sqrt(0.02))
    assert trial_errors(3, est, truth, None, v).rmse_v_mps is None
    with pytest.raises(ValueError, match="differ"):
        trial_errors(0, est[:2], truth, None, v)


def test_mean_std_over_trials():
    s = mean_std([1.0, 2.0, 3.0, None, float("nan")], 1000.0)
    assert s == {"mean": 2000.0, "std": pytest.approx(1000.0), "n": 3}
    assert mean_std([0.004])["std"] == 0.0
    assert mean_std([None]) is None
    trials = [trial_errors(i, np.full((4, 2), i * 0.1), np.zeros((4, 2)), None, np.zeros((4, 2)))
              for i in range(1, 4)]
    m = method_summary(trials)
    assert m["rmse_x_mm"]["mean"] == pytest.approx(200 * math.sqrt(2))
    assert m["rmse_v_mm_s"] is None and m["trials"] == 3
    assert m["ate_mm"]["n"] == 12
    assert m["ate_over_time_mm"] == pytest.approx([200 * math.sqrt(2)] * 4, abs=1e-3)


def _doc() -> dict:
    stat = {"mean": 100.0, "std": 10.0, "n": 4}
    methods = {n: {"rmse_x_mm": dict(stat), "rmse_v_mm_s": dict(stat), "status": "ok",
                   "label": n, "velocity": "network"} for n in schema.REQUIRED_METHODS}
    methods["room_centre"] = {"rmse_x_mm": {"mean": 2000.0, "std": 1.0}, "rmse_v_mm_s": None}
    methods["ours"]["rmse_x_mm"]["mean"] = 20.0
    methods["pacnet2023"]["rmse_x_mm"]["mean"] = 50.0
    methods["ours_one_plane"]["rmse_x_mm"]["mean"] = 25.0
    methods["ours_no_velocity"]["rmse_x_mm"]["mean"] = 15.0
    return {"schema": schema.SCHEMA, "methods": methods, "crb_x_mm": {"mean": 8.0, "std": 1.0},
            "bcrb_x_mm": {"mean": 6.0, "std": 1.0}, "planes": {}, "motion": {},
            "data": {"episodes": 4}}


def test_targets_are_read_from_the_document():
    t = schema.targets(_doc())
    assert t["best_baseline"] == "pacnet2023"
    assert t["best_baseline_over_ours"] == pytest.approx(2.5)
    assert t["beats_best_baseline_3x"] is False
    assert t["ours_over_crb"] == pytest.approx(2.5) and t["within_2x_crb"] is False
    a = t["ablations"]
    assert a["all_planes_better_than_one"] is True
    assert a["with_velocity_better_than_without"] is False
    assert a["fusion_better_than_averaging"] is True
    assert t["crb_above_room_centre"] is False  # 8 mm against 2 m: the bound is informative
    assert t["best_baseline_over_bcrb"] == pytest.approx(50.0 / 6.0)
    assert t["paired"]["all_planes_better_than_one"] is None  # no per-trial figures
    doc = _doc()
    doc["methods"]["ours"]["per_trial_rmse_x_mm"] = [20.0, 22.0, 18.0, 20.0]
    doc["methods"]["ours_one_plane"]["per_trial_rmse_x_mm"] = [21.0, 23.0, 19.0, 21.5]
    doc["methods"]["pacnet2023"]["per_trial_rmse_x_mm"] = [60.0, 10.0, 90.0, 40.0]
    p = schema.targets(doc)["paired"]
    one = p["all_planes_better_than_one"]
    # a steady 1-1.5 mm gain on every trial is resolved although both spreads are larger
    assert one["mean_mm"] == pytest.approx(-1.125) and one["n"] == 4 and one["resolved"]
    assert p["ours_better_than_best_baseline"]["resolved"] is False  # noisy differences
    doc["targets"] = schema.targets(doc)
    assert "-1.1 ± 0.1 mm over 4 trials: resolved" in table.targets_lines(doc)
    doc = _doc()
    doc["crb_x_mm"] = {"mean": 3000.0, "std": 1.0}  # frames know less than the room prior
    doc["targets"] = schema.targets(doc)
    assert doc["targets"]["within_2x_crb"] is True and doc["targets"]["crb_above_room_centre"]
    assert "exceeds the room-centre RMSE" in table.targets_lines(doc)


def test_schema_names_what_is_wrong():
    schema.validate(_doc())
    bad = _doc()
    del bad["methods"]["he2022"]
    with pytest.raises(schema.SchemaError, match="missing"):
        schema.validate(bad)
    bad = _doc()
    bad["methods"]["ours"]["rmse_x_mm"] = {"mean": float("nan"), "std": 1.0}
    with pytest.raises(schema.SchemaError, match="methods.ours.rmse_x_mm.mean"):
        schema.validate(bad)
    bad = _doc()
    bad["methods"]["tancik2018"]["rmse_x_mm"] = None
    with pytest.raises(schema.SchemaError, match="status 'ok'"):
        schema.validate(bad)
    bad["methods"]["tancik2018"]["status"] = "not run: no weights"
    schema.validate(bad)
    bad = copy.deepcopy(_doc())
    del bad["crb_x_mm"]
    with pytest.raises(schema.SchemaError, match="crb_x_mm"):
        schema.validate(bad)


def test_table1_has_the_papers_rows_and_the_crb_ratio():
    doc = _doc()
    doc["targets"] = schema.targets(doc)
    doc["methods"]["he2022"]["velocity"] = "finite_difference"
    md = table.table1(doc)
    assert "| Baselines | pacnet2023 | 50.00 ± 10.00 | 100.00 ± 10.00 | 8.0 ± 1.0 | 6.25 |" in md
    assert "100.00 ± 10.00 †" in md  # a finite-difference velocity is marked
    assert md.index("pacnet2023") < md.index("ours_no_velocity") < md.index("| ours |")
    assert "MISSED" in table.targets_lines(doc)


def test_bounds_helpers():
    F = np.diag([4.0, 1.0])
    assert bayesian_bound([F], None) is None
    assert bayesian_bound([F], np.zeros((2, 2))) == pytest.approx(math.sqrt(0.25 + 1.0))
    assert bayesian_bound([F], np.eye(2)) < bayesian_bound([F], np.zeros((2, 2)))
    rng = np.random.default_rng(0)
    J = prior_information([rng.normal(0, [2.0, 0.5], (4000, 2))])
    assert np.sqrt(1 / np.diag(J)) == pytest.approx([2.0, 0.5], rel=0.05)
    assert pick_times(np.arange(10.0), 3) == [0.0, 4.0, 9.0] or \
        pick_times(np.arange(10.0), 3) == [0.0, 5.0, 9.0]
    assert pick_times(np.arange(2.0), 5) == [0.0, 1.0]


def test_room_prior_leaves_the_trial_out():
    from missions.evaluate.methods import room_prior

    c = np.array([1.0, 2.0])
    offsets = {0: (np.full((2, 2), 1.0), np.zeros((2, 2)), c),
               1: (np.full((4, 2), -1.0), np.zeros((4, 2)), c),
               2: (np.full((2, 2), 3.0), np.zeros((2, 2)), c)}
    out = room_prior(offsets)
    # trial 0 sees the other six steps: (4 * -1 + 2 * 3) / 6 = 1/3, never its own offset
    assert np.allclose(out[0][0], c + 1.0 / 3.0) and out[0][0].shape == (2, 2)
    assert np.allclose(out[1][0], c + 2.0) and np.all(out[1][1] == 0.0)
    assert np.allclose(room_prior({5: offsets[0]})[5][0], c)  # one trial: the centre


def test_planes_are_taken_in_the_networks_reading_order():
    from types import SimpleNamespace

    from missions.evaluate.methods import order_planes, reading_order
    from perception.types import PlanePatch

    def wall(pid: int, x: float, px: int) -> PlanePatch:
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # n = +x
        T[0, 3] = x
        valid = np.zeros((8, 8), bool)
        valid.flat[:px] = True
        img = np.zeros((8, 8, 3), np.float32)
        return PlanePatch(pid, 0.0, img, img, valid, T, (2.0, 2.0), (8, 8))

    facing, behind = wall(1, 0.0, 10), wall(2, 5.0, 60)  # the centre (2, 0) is in front of 1
    centre = np.array([2.0, 0.0])
    assert [p.plane_id for p in order_planes([behind, facing], "hidden_first", centre)] == [1, 2]
    assert [p.plane_id for p in order_planes([facing, behind], "largest", centre)] == [2, 1]
    assert reading_order(SimpleNamespace(opts=SimpleNamespace(plane_order="hidden_first"))) \
        == "hidden_first"
    assert reading_order(SimpleNamespace(opts=SimpleNamespace())) == "largest"


def test_velocity_bounds_skip_frames_without_a_step_before_them():
    F = [np.eye(2), 2 * np.eye(2), 4 * np.eye(2)]
    prev = [None, np.eye(2), 2 * np.eye(2)]
    crb, bcrb = velocity_bounds(F, prev, [math.nan, 0.5, 0.5])
    # per pair (trace F^-1 + trace P^-1) / dt^2: (1 + 2) / 0.25 and (0.5 + 1) / 0.25
    assert crb == pytest.approx(math.sqrt((12.0 + 6.0) / 2)) and bcrb is None
    _, bcrb = velocity_bounds(F, prev, [math.nan, 0.5, 0.5], np.eye(2), np.eye(2))
    assert bcrb < min(crb, math.sqrt(2.0))  # below the data's bound and the prior's
    assert velocity_bounds(F[:1], [None], [math.nan]) == (None, None)


def test_the_velocity_bound_is_set_against_standing_still():
    doc = _doc()
    doc["methods"]["room_centre"] = {**doc["methods"]["room_centre"],
                                     "rmse_v_mm_s": {"mean": 1000.0, "std": 50.0}}
    doc["bcrb_v_mm_s"] = {"mean": 990.0, "std": 10.0, "n": 2}
    doc["targets"] = schema.targets(schema.validate(doc))
    assert doc["targets"]["velocity_bcrb_over_standing_still"] == pytest.approx(0.99)
    assert "more than 1.0 % better than answering zero" in table.targets_lines(doc)
    assert "990.0 ± 10.0 ‡" in table.table1(doc)
    doc["bcrb_v_mm_s"] = {"mean": "x", "std": 1.0}
    with pytest.raises(schema.SchemaError, match="bcrb_v_mm_s.mean"):
        schema.validate(doc)
