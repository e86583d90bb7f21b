"""Suite-wide test set-up: the light transport's persistent cache lives in a temporary
directory of the test session (shared by the xdist workers of one run), never in ~/.cache."""

import os

import pytest

# Ray clusters the tests start stay on 127.0.0.1: without this Ray swaps loopback addresses
# for the machine's network address (missions/dataset.py does the same for its own clusters;
# set before any test imports Ray, as Ray reads it on import).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")


@pytest.fixture(scope="session", autouse=True)
def transport_cache_dir(tmp_path_factory, worker_id):
    """Point $PATHFINDER_CACHE at this session's temporary directory (subprocesses inherit it)."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if worker_id != "master" else base  # one directory for all workers
    path = root / "pathfinder-cache"
    path.mkdir(exist_ok=True)
    old = os.environ.get("PATHFINDER_CACHE")
    os.environ["PATHFINDER_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("PATHFINDER_CACHE", None)
    else:
        os.environ["PATHFINDER_CACHE"] = old
