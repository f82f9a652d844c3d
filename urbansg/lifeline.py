"""Child processes that die with the process that started them, so a SIGKILLed server leaves no orphans.

The parent starts the child with ``child_env()`` (its own pid in URBANSG_PARENT_PID); the child calls
``exit_with_parent()`` as it starts. That asks Linux for SIGTERM when the parent dies (PR_SET_PDEATHSIG), then
checks the parent is still the expected pid (it may have died before the request), and also watches
os.getppid(): for systems without the signal, and because Linux sends it when the forking *thread* ends.

The request is made in the child, not in a Popen preexec_fn: a preexec_fn makes CPython fork() instead of
vfork(), which runs gRPC's fork handlers in the child of a gRPC server, and those abort it (epoll_wait: bad fd).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal
import threading
import time

log = logging.getLogger(__name__)

PARENT_PID_ENV = "URBANSG_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def child_env() -> dict[str, str]:
    """The environment for a child that calls ``exit_with_parent()``: this process is its parent."""
    return {**os.environ, PARENT_PID_ENV: str(os.getpid())}


def exit_with_parent(check_s: float = 1.0, grace_s: float = 30.0) -> None:
    """In a child started with ``child_env()``: SIGTERM this process (its own handler then stops it cleanly)
    once the parent is gone, and exit hard if that has not ended it within ``grace_s``. No-op otherwise."""
    raw = os.environ.pop(PARENT_PID_ENV, None)  # popped: this process's own children are not ours to watch
    if not raw:
        return
    parent = int(raw)
    _request_parent_death_signal()
    threading.Thread(target=_watch, args=(parent, check_s, grace_s), name="parent-watch", daemon=True).start()


def _request_parent_death_signal() -> None:
    try:
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: the watch alone
        return
    if prctl(_PR_SET_PDEATHSIG, signal.SIGTERM) != 0:
        log.warning("PR_SET_PDEATHSIG failed (errno %d): relying on the parent watch", ctypes.get_errno())


def _watch(parent: int, check_s: float, grace_s: float) -> None:
    while os.getppid() == parent:  # checked at once: the parent may have died before the signal was asked for
        time.sleep(check_s)
    log.warning("parent process %d is gone: stopping", parent)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    os._exit(1)
