"""Output directories, checked before a command does any work (an output found unwritable
at the end loses the work: a flight, a replay, a data set)."""

from __future__ import annotations

import os
from pathlib import Path

from missions.errors import MissionsError


def check_out_dir(path: str | Path, option: str = "--out",
                  error: type[MissionsError] = MissionsError) -> None:
    """Refuse an output directory that cannot be written, before any work starts: it must be
    a writable directory, or not exist yet under a writable one (it is made later). Raises
    ``error`` naming ``option``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise error(f"{option} {p}: exists and is not a directory; give a directory "
                    "(it is created if missing)")
    parent = p.absolute()
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise error(f"{option} {p}: cannot be created, {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise error(f"{option} {p}: {parent} is not writable")
