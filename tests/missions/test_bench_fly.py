"""``pathfinder bench fly --repeat N``: the median flight and every flight's figures."""

from __future__ import annotations

import pytest

from missions.bench.fly import summarise_runs
from missions.cli.main import main


def _run(load: float, frames: int, lag_max: float) -> dict:
    return {"perception_load": load, "realtime_factor": 1.0, "frames": frames,
            "frames_skipped": 450 - frames, "lag_s": {"mean": 0.1, "max": lag_max},
            "rmse_x_mm": 1700.0 + frames, "centre_rmse_x_mm": 1800.0, "stage_ms": {"vio": 30.0}}


def test_repeated_flights_print_the_median_one_with_each_flights_figures():
    runs = [_run(1.2, 330, 0.4), _run(0.5, 440, 0.2), _run(0.9, 390, 0.3)]
    s = summarise_runs(runs)
    # the median flight's own figures, not a mix of flights
    assert s["perception_load"] == 0.9 and s["frames"] == 390 and s["rmse_x_mm"] == 2090.0
    assert s["stage_ms"] == {"vio": 30.0} and s["repeat"] == 3
    assert [r["frames"] for r in s["runs"]] == [330, 440, 390]
    assert s["range"]["perception_load"] == [0.5, 1.2]
    assert s["range"]["lag_max_s"] == [0.2, 0.4]
    # an even count takes the lower median
    assert summarise_runs(runs[:2])["perception_load"] == 0.5
    with pytest.raises(ValueError, match="no flights"):
        summarise_runs([])


def test_repeat_must_be_positive(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "fly", "--repeat", "0"])
    assert exc.value.code == 2
    assert "--repeat: must be at least 1, got 0" in capsys.readouterr().err
