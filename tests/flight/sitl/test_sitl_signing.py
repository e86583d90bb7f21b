"""flight.signing: key files (0600) and pymavlink signing state, without a vehicle."""

import os
import stat

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight import signing


class Wire:
    """A pymavlink file that collects what is written."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def pair(key_tx: bytes | None, key_rx: bytes | None):
    wire = Wire()
    tx = mavlink.MAVLink(wire, 255, 190)
    rx = mavlink.MAVLink(None, 1, 1)
    rx.robust_parsing = True
    if key_tx is not None:
        signing.enable_signing(tx, key_tx, link_id=3)
    if key_rx is not None:
        signing.enable_signing(rx, key_rx)
    return wire, tx, rx


def received(rx, frame: bytes) -> list[str]:
    return [m.get_type() for m in rx.parse_buffer(frame) or []]


def test_create_key_is_private_and_loads(tmp_path):
    path = tmp_path / "vehicle.key"
    key = signing.create_key(path)
    assert len(key) == 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert signing.load_key(path) == key
    with pytest.raises(signing.SigningKeyError, match="already exists"):
        signing.create_key(path)


def test_a_key_in_a_missing_directory_is_refused_naming_it(tmp_path, capsys):
    from missions.cli.main import main

    path = tmp_path / "nodir" / "vehicle.key"
    with pytest.raises(signing.SigningKeyError, match="directory .*nodir does not exist"):
        signing.create_key(path)
    assert main(["sitl", "--create-signing-key", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: the directory {path.parent} does not exist" in err
    assert "Traceback" not in err and not path.parent.exists()


def test_world_readable_key_is_refused_with_the_fix(tmp_path):
    path = tmp_path / "open.key"
    signing.create_key(path)
    os.chmod(path, 0o644)
    with pytest.raises(signing.SigningKeyError, match=r"chmod 600"):
        signing.load_key(path)


def test_malformed_and_missing_keys_are_refused(tmp_path):
    path = tmp_path / "bad.key"
    path.write_text("abcd\n")
    os.chmod(path, 0o600)
    with pytest.raises(signing.SigningKeyError, match="64 hex digits"):
        signing.load_key(path)
    with pytest.raises(signing.SigningKeyError, match="no such"):
        signing.load_key(tmp_path / "absent.key")


def test_signed_accepted_unsigned_and_wrong_key_dropped():
    key = bytes(range(32))
    wire, tx, rx = pair(key, key)
    tx.heartbeat_send(6, 8, 0, 0, 0)
    assert received(rx, wire.frames[-1]) == ["HEARTBEAT"]
    _, tx_plain, _ = pair(None, None)
    plain_wire = Wire()
    tx_plain.file = plain_wire
    tx_plain.heartbeat_send(6, 8, 0, 0, 0)
    assert received(rx, plain_wire.frames[-1]) == ["BAD_DATA"]
    wrong_wire, tx_wrong, _ = pair(bytes(32 * [7]), None)
    tx_wrong.heartbeat_send(6, 8, 0, 0, 0)
    assert received(rx, wrong_wire.frames[-1]) == ["BAD_DATA"]


def test_radio_status_may_come_unsigned():
    key = bytes(range(32))
    _, _, rx = pair(None, key)
    wire = Wire()
    plain = mavlink.MAVLink(wire, 51, 68)
    plain.radio_status_send(200, 190, 90, 10, 10, 0, 0)
    assert received(rx, wire.frames[-1]) == ["RADIO_STATUS"]


def test_replay_is_dropped():
    key = bytes(range(32))
    wire, tx, rx = pair(key, key)
    tx.heartbeat_send(6, 8, 0, 0, 0)
    frame = wire.frames[-1]
    assert received(rx, frame) == ["HEARTBEAT"]
    assert received(rx, frame) == ["BAD_DATA"]


def test_forged_timestamp_does_not_lock_out_the_genuine_sender():
    key = bytes(range(32))
    wire, tx, rx = pair(key, key)
    tx.heartbeat_send(6, 8, 0, 0, 0)
    assert received(rx, wire.frames[-1]) == ["HEARTBEAT"]
    # Same stream (link 3, 255/190), far-future timestamp, garbage signature.
    forged = bytearray(wire.frames[-1])
    forged[-12:-6] = (2**47).to_bytes(6, "little")
    forged[-6:] = b"\x00" * 6
    assert received(rx, bytes(forged)) == ["BAD_DATA"]
    tx.heartbeat_send(6, 8, 0, 0, 0)
    assert received(rx, wire.frames[-1]) == ["HEARTBEAT"]


def test_outgoing_frames_are_signed():
    key = bytes(range(32))
    wire, tx, _ = pair(key, None)
    tx.heartbeat_send(6, 8, 0, 0, 0)
    frame = wire.frames[-1]
    assert frame[0] == 0xFD and frame[2] & 0x01  # MAVLink 2, MAVLINK_IFLAG_SIGNED
    assert frame[-13] == 3  # our link id
    assert signing.signing_enabled(tx)
    signing.disable_signing(tx)
    assert not signing.signing_enabled(tx)
