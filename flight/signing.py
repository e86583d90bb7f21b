"""MAVLink 2 message signing: key files and pymavlink's signing state.

A key file holds one 32-byte secret key as 64 hexadecimal digits (one line; ``#`` comments
and blank lines are allowed). It must be a regular file readable and writable by its owner
only (mode ``0600`` or stricter): :func:`load_key` refuses a key that group or others can
read, as OpenSSH does for private keys. :func:`create_key` writes a fresh random key with
mode ``0600``, atomically (temp file, then rename), and never replaces an existing file.

:func:`enable_signing` configures a pymavlink ``MAVLink`` object (or a ``mavutil``
connection, whose ``.mav`` it uses) to sign everything it sends and to drop every received
message that is unsigned or wrongly signed, except the ones the MAVLink specification lets a
receiver accept unsigned (RADIO_STATUS, from radios that cannot sign) when
``allow_unsigned`` is left at its default.

The signing timestamp (10 microsecond units since 2015-01-01 UTC, as the specification
defines it) starts from the wall clock, so that a peer that has seen a newer stream does not
reject ours as a replay. The replay check itself is pymavlink's, with one change: pymavlink
records a stream's timestamp *before* it compares the signature, so one forged frame with a
large timestamp would lock out the genuine sender; :func:`enable_signing` installs a check
that verifies the signature first and only then advances the stream's timestamp.

PX4 and MAVSDK do not implement signing: a signed PathFinder link works with the built-in
SITL vehicle and pymavlink clients only.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import struct
import tempfile
import time
import types
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from flight.errors import FlightError

#: Length of a MAVLink 2 signing key (bytes).
KEY_LEN = 32
#: Seconds between the Unix epoch and the MAVLink signing epoch (2015-01-01 00:00:00 UTC).
SIGNING_EPOCH_UNIX_S = 1420070400
#: MAVLink message IDs accepted unsigned by default: RADIO_STATUS (109), which the
#: specification lets a receiver accept from radios that cannot sign.
DEFAULT_UNSIGNED_IDS: frozenset[int] = frozenset({109})


class SigningKeyError(FlightError, PermissionError):
    """A signing key file is missing, malformed or readable by others (names the file)."""


def load_key(path: str | Path) -> bytes:
    """Read a 32-byte signing key from a hex key file that only its owner may read."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise SigningKeyError(f"{path}: no such signing key file") from None
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot read signing key: {err.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"{path}: signing key must be a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(
            f"{path}: signing key is accessible by group or others "
            f"(mode {stat.S_IMODE(st.st_mode):04o}); run 'chmod 600 {path}'"
        )
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as err:
        raise SigningKeyError(f"{path}: cannot read signing key: {err}") from None
    lines = [ln.strip() for ln in text.splitlines()]
    digits = "".join(ln for ln in lines if ln and not ln.startswith("#"))
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise SigningKeyError(f"{path}: signing key must be {2 * KEY_LEN} hex digits") from None
    if len(key) != KEY_LEN:
        raise SigningKeyError(
            f"{path}: signing key must be {2 * KEY_LEN} hex digits, got {len(digits)}"
        )
    return key


def create_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Write a new (random unless given) key to ``path`` with mode 0600; never overwrites."""
    path = Path(path)
    key = secrets.token_bytes(KEY_LEN) if key is None else bytes(key)
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"{path}: a signing key is {KEY_LEN} bytes, got {len(key)}")
    if path.exists():
        raise SigningKeyError(f"{path}: already exists; refusing to overwrite a signing key")
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():  # not made for the user: a typo would hide the key elsewhere
        raise SigningKeyError(f"{path}: the directory {directory} does not exist (or is not a "
                              "directory); create it first")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=directory)
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot write a key in {directory}: "
                              f"{err.strerror}") from None
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write("# MAVLink 2 signing key (keep secret; mode 0600)\n")
            f.write(key.hex() + "\n")
        # link() fails if the target appeared meanwhile: no silent overwrite.
        os.link(tmp, path)
    except FileExistsError:
        raise SigningKeyError(f"{path}: already exists; refusing to overwrite") from None
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
    return key


def replace_key(path: str | Path, key: bytes) -> None:
    """Atomically replace the key in ``path`` (mode 0600), e.g. after SETUP_SIGNING."""
    path = Path(path)
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"{path}: a signing key is {KEY_LEN} bytes, got {len(key)}")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write("# MAVLink 2 signing key (keep secret; mode 0600)\n")
            f.write(key.hex() + "\n")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01 UTC) for a Unix time."""
    unix_s = time.time() if unix_s is None else unix_s
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def enable_signing(
    mav: Any,
    key: bytes,
    link_id: int = 0,
    allow_unsigned: Iterable[int] | Callable[[Any, int], bool] | None = DEFAULT_UNSIGNED_IDS,
    sign_outgoing: bool = True,
    initial_timestamp: int | None = None,
) -> None:
    """Sign ``mav``'s outgoing messages and drop unsigned or badly signed incoming ones.

    ``mav`` is a pymavlink ``MAVLink`` object or a ``mavutil`` connection. ``allow_unsigned``
    is a set of message IDs accepted without a valid signature (default: RADIO_STATUS), a
    callback ``(mav, msg_id) -> bool``, or ``None`` to accept nothing unsigned.
    """
    mav = getattr(mav, "mav", mav)
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise SigningKeyError(f"signing link_id must be 0..255, got {link_id}")
    s = mav.signing
    s.secret_key = bytes(key)
    s.link_id = link_id
    s.sign_outgoing = sign_outgoing
    start = signing_timestamp() if initial_timestamp is None else int(initial_timestamp)
    s.timestamp = max(s.timestamp, start)
    if allow_unsigned is None:
        s.allow_unsigned_callback = _reject_all
    elif callable(allow_unsigned):
        s.allow_unsigned_callback = allow_unsigned
    else:
        ids = frozenset(int(i) for i in allow_unsigned)
        s.allow_unsigned_callback = lambda _mav, msg_id: msg_id in ids
    # An instance attribute shadows the class method that decode() calls.
    mav.check_signature = types.MethodType(_check_signature_first, mav)


def disable_signing(mav: Any) -> None:
    """Stop signing and accept unsigned messages again."""
    mav = getattr(mav, "mav", mav)
    mav.signing.secret_key = None
    mav.signing.sign_outgoing = False
    mav.signing.allow_unsigned_callback = None


def signing_enabled(mav: Any) -> bool:
    """Whether ``mav`` (MAVLink object or mavutil connection) has a signing key set."""
    return getattr(mav, "mav", mav).signing.secret_key is not None


def _reject_all(_mav: Any, _msg_id: int) -> bool:
    return False


_SIGN_TS = struct.Struct("<IH")


def _check_signature_first(self: Any, msgbuf: bytearray, src_system: int, src_component: int
                           ) -> bool:
    """pymavlink's check, but the stream timestamp only advances for a valid signature."""
    key = self.signing.secret_key
    if key is None or len(msgbuf) < 13:
        return False
    h = hashlib.sha256()
    h.update(key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = self.signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False  # replayed or reordered
    elif timestamp + 6000 * 1000 < self.signing.timestamp:
        return False  # a new stream more than a minute old: a replay
    self.signing.stream_timestamps[stream] = timestamp
    self.signing.timestamp = max(self.signing.timestamp, timestamp)
    return True
