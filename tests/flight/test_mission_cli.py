"""``pathfinder mission check``: summaries, JSON, and user errors as one line with exit code 2."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from missions.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PLAN = ROOT / "missions" / "plans" / "default.plan"


def test_check_default_plan(capsys):
    assert main(["mission", "check", str(DEFAULT_PLAN)]) == 0
    out = capsys.readouterr().out
    assert "OK: 6 items (1 takeoff, 4 waypoint, 1 land)" in out


def test_check_json(capsys):
    assert main(["mission", "check", str(DEFAULT_PLAN), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["valid"] and s["items"] == 6 and s["kinds"]["waypoint"] == 4
    # takeoff (0,0,1.5) -> (0,2) -> (4,2) -> (4,4) -> (0,4) -> land (0,0,0): 2+4+2+4+sqrt(16+2.25)
    assert abs(s["path_length_m"] - (12 + (16 + 1.5 ** 2) ** 0.5)) < 1e-3


def test_check_bad_file_exits_2_with_one_line(tmp_path, capsys):
    doc = json.loads(DEFAULT_PLAN.read_text())
    doc["mission"]["items"][2]["command"] = 31337
    bad = tmp_path / "bad.plan"
    bad.write_text(json.dumps(doc))
    assert main(["mission", "check", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"pathfinder: error: {bad}: mission.items[2]")
    assert "31337" in err[0]


def test_max_altitude_option_applies_to_files_without_one(tmp_path, capsys):
    toml = tmp_path / "m.toml"
    toml.write_text('[[items]]\ntype = "waypoint"\nposition = [0, 1, 2.5]\n')
    assert main(["mission", "check", str(toml)]) == 0
    assert main(["mission", "check", str(toml), "--max-altitude", "2"]) == 2
    assert "above the geofence maximum 2 m" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["-5", "0", "nan", "inf"])
def test_check_bad_max_altitude_exits_2(capsys, value):
    assert main(["mission", "check", str(DEFAULT_PLAN), "--max-altitude", value]) == 2
    err = capsys.readouterr().err
    assert "--max-altitude must be a finite number > 0" in err and "Traceback" not in err


@pytest.mark.parametrize("args,needle", [
    # A negative or NaN wait would make MAVSDK wait forever; refused before connecting.
    (["--connect", "udpin://127.0.0.1:14999", "--connect-timeout", "-1"],
     "--connect-timeout must be a finite number > 0, got -1"),
    (["--connect", "udpin://127.0.0.1:14999", "--connect-timeout", "nan"],
     "--connect-timeout must be a finite number > 0, got nan"),
    (["--connect", "udpin://127.0.0.1:14999", "--timeout", "0"],
     "--timeout must be a finite number > 0"),
    (["--max-altitude", "nan"], "--max-altitude must be a finite number > 0"),
    # Validated before the SITL child starts: one line naming the flag, no pydantic dump.
    (["--instance", "-1"], "--instance: Input should be greater than or equal to 0"),
    (["--speed", "5000"], "--speed: Input should be less than or equal to 1000"),
    # Checked in this process, so never reported as the SITL child's start-up timeout.
    (["--signing-key", "/nonexistent/nokey"], "/nonexistent/nokey: no such signing key file"),
])
def test_fly_bad_options_exit_2_before_anything_starts(capsys, args, needle):
    rc = main(["mission", "fly", str(DEFAULT_PLAN), *args])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and "https://" not in err


def test_sitl_child_that_exits_reports_its_error_not_a_timeout(monkeypatch):
    from flight.errors import FlightError
    from missions.cli import mission

    # A child that prints nothing and fails: the parent must wait for its exit status.
    monkeypatch.setattr(mission, "_SITL_CHILD",
                        "import sys, time\nsys.stdout.close()\ntime.sleep(0.5)\n"
                        "sys.exit('boom: the key is bad')")
    with pytest.raises(FlightError, match="failed to start: boom: the key is bad"):
        mission.SitlProcess({"speed": 1.0, "instance": 0}).start(timeout=20.0)


@pytest.mark.parametrize("args, expected", [
    (["mission", "--help"], ["check", "fly"]),
    (["mission", "fly", "--help"], ["--connect", "--speed", "--instance", "--signing-key",
                                    "--backend", "--json"]),
])
def test_help_lists_the_actions_and_options(args, expected):
    out = subprocess.run([sys.executable, "-m", "missions.cli.main", *args], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert out.startswith("usage: pathfinder mission")
    for word in expected:
        assert word in out


def test_fly_default_plan_on_the_builtin_sitl(capsys, instance):
    from tests.flight.conftest import SPEED
    rc = main(["mission", "fly", str(DEFAULT_PLAN), "--speed", str(SPEED), "--instance",
               str(instance), "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and out["finished"] is True
    assert out["reached"] == [0, 1, 2, 3, 4, 5]
    assert out["max_waypoint_miss_m"] <= 1.0 and out["max_corridor_deviation_m"] <= 1.5
    assert out["duration_vehicle_s"] > 10 and out["wall_s"] > 0


@pytest.mark.parametrize("args,needle", [
    (["--connect", "http://nowhere:1"], "unknown scheme 'http'"),
    (["--speed", "-3"], "--speed must be a finite number > 0"),
    (["--connect", "udpin://127.0.0.1:{port}", "--connect-timeout", "0.5"],
     "no autopilot heartbeat"),
])
def test_fly_user_errors_exit_2(capsys, args, needle, instance):
    args = [a.format(port=14540 + instance) for a in args]
    rc = main(["mission", "fly", str(DEFAULT_PLAN), *args])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err
