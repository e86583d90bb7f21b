"""``pathfinder bench NAME``: bad arguments exit 2 with one line naming the option, before
anything is measured (missions/bench/*.py)."""

import pytest

from missions.cli.main import main


@pytest.mark.parametrize("argv, needle", [
    (["nlos", "--threads", "0"], "--threads must be at least 1, got 0"),
    (["nlos", "--iterations", "0"], "--iterations must be at least 1, got 0"),
    (["nlos", "--train-steps", "-1"], "--train-steps must be at least 0, got -1"),
    (["sim", "--width", "0"], "--width must be in 1..8192, got 0"),
    (["sim", "--height", "9000"], "--height must be in 1..8192, got 9000"),
    (["transport", "--frames", "0"], "--frames must be at least 1, got 0"),
    (["transport", "--reference-frames", "-1"], "--reference-frames must be at least 1"),
    (["vio", "--width", "0"], "--width must be in 1..8192, got 0"),
    (["vio", "--fast-yaw-segments", "-1"], "--fast-yaw-segments must be at least 0, got -1"),
    (["signal", "--steps", "0"], "--steps must be at least 1, got 0"),
    (["planner", "--speed", "0"], "--speed must be a finite number in (0, 1000], got 0.0"),
    (["planner", "--speed", "nan"], "--speed must be a finite number in (0, 1000], got nan"),
    (["planner", "--instance", "-1"], "--instance must be in 0..999, got -1"),
])
def test_bad_arguments_exit_2_naming_the_option(capsys, argv, needle):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_structurally_wrong_mission_file_is_named(tmp_path, capsys):
    plan = tmp_path / "m.plan"
    plan.write_text('{"fileType": "Plan", "geoFence": "none", "mission": '
                    '{"plannedHomePosition": [47.4, 8.5, 488], "items": []}}')
    assert main(["bench", "planner", "--mission", str(plan), "--scenarios", "1"]) == 2
    assert f"{plan}: geoFence: expected an object" in capsys.readouterr().err
