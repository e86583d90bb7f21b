"""``pathfinder sitl`` as a subprocess: ready line, heartbeats, clean exit, user errors."""

import os
import signal
import socket
import subprocess
import sys

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from sitl_client import free_instance

from flight import signing


def launch(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "missions.cli.main", "sitl", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run(capsys, *args: str) -> tuple[int, str]:
    """``pathfinder sitl ARGS`` in-process (user errors return before the vehicle runs)."""
    from missions.cli.main import main

    code = main(["sitl", *args])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_runs_heartbeats_and_exits_cleanly_on_signal(sig):
    instance = free_instance()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + instance}",
                                          dialect="common")
    proc = launch("--instance", str(instance), "--speed", "4", "--no-imu-noise",
                  "--home", "47.4,8.5,500")
    try:
        line = proc.stdout.readline()
        assert "ready" in line and f"127.0.0.1:{14580 + instance}" in line
        hb = listener.wait_heartbeat(timeout=10)
        assert hb is not None and hb.autopilot == 12  # MAV_AUTOPILOT_PX4
        home = listener.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10)
        assert home.lat == 474000000 and home.alt == 500000
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()


def test_bad_options_are_one_line_errors(capsys):
    instance = free_instance()
    for args, needle in ((("--speed", "-2"), "speed"), (("--speed", "nan"), "finite number"),
                         (("--home", "91,0,0"), "home"),
                         (("--param", "NOPE=1"), "unknown parameter"),
                         (("--param", "MPC_XY_CRUISE"), "NAME=NUMBER")):
        code, err = run(capsys, "--instance", str(instance), *args)
        assert code == 2, args
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert err.startswith("pathfinder: error:") and needle in err


def test_world_readable_key_and_busy_port_are_user_errors(capsys, tmp_path):
    instance = free_instance()
    key = tmp_path / "k.key"
    signing.create_key(key)
    os.chmod(key, 0o644)
    code, err = run(capsys, "--instance", str(instance), "--signing-key", str(key))
    assert code == 2 and "chmod 600" in err
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 14580 + instance))
    try:
        code, err = run(capsys, "--instance", str(instance))
        assert code == 2 and "cannot bind" in err
    finally:
        busy.close()


def test_create_signing_key_then_refuse_to_overwrite(capsys, tmp_path):
    from missions.cli.main import main

    path = tmp_path / "new.key"
    assert main(["sitl", "--create-signing-key", str(path)]) == 0
    assert oct(path.stat().st_mode & 0o777) == "0o600" and len(signing.load_key(path)) == 32
    assert main(["sitl", "--create-signing-key", str(path)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_help_lists_the_px4_flags(capsys):
    from missions.cli.main import main

    with pytest.raises(SystemExit) as exit_:
        main(["sitl", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--speed", "--home", "--instance", "--signing-key"):
        assert flag in out
