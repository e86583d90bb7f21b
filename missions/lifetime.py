"""Child processes that do not outlive their parent.

Linux's ``prctl(PR_SET_PDEATHSIG)`` makes the kernel send a signal to a process when the
thread that created it dies -- also when the parent was SIGKILLed or SIGTERMed and ran no
cleanup. Used for the built-in SITL vehicle (its own session would keep it alive) and for the
data-set generator's pool workers (they would keep rendering their queue for nobody).
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable


def death_signal(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A function that, called in a child, makes the child get ``sig`` when its parent dies;
    None where that is not available (not Linux). The libc call is resolved here, in the
    parent, so a ``preexec_fn`` child only calls it (no import between fork and exec)."""
    try:
        import ctypes

        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, sig)  # 1 = PR_SET_PDEATHSIG


def die_with_parent(parent_pid: int) -> None:
    """Pool-worker initialiser: this process gets SIGTERM when its parent (``parent_pid``,
    as the parent saw itself) dies -- also if that happened before this call armed it."""
    arm = death_signal()
    if arm is None:
        return
    arm()
    if os.getppid() != parent_pid:  # the parent died first: the kernel had no one to watch
        os.kill(os.getpid(), signal.SIGTERM)
