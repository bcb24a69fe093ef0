"""Leak checks run after every test (the autouse ``no_leaks`` fixture in tests/conftest.py).

A socket, transport, file or event loop left open, or an asyncio task left pending, used to surface as a
``ResourceWarning`` (or an asyncio log line) in whichever test happened to run when the garbage collector got to
it. After each test this module collects garbage at once, with ``ResourceWarning`` raised as an error, and
turns what it finds into a failure *of the test that leaked it*:

- ``ResourceWarning`` from a finaliser (unclosed socket / transport / file / event loop) during that collection;
- asyncio's "Task was destroyed but it is pending!" / "Task exception was never retrieved" / "unclosed" log
  records emitted while the test ran or during the collection;
- a thread the test started that is still alive once the test's own fixtures have been torn down (given a few
  load-scaled seconds to finish).

Threads owned by fixtures of wider scope (a module's Chromium, a session's server) started before the test and
are not counted, nor a library's process-wide singleton (:data:`PROCESS_THREADS`). Close what a test opens:
``with`` blocks, ``served.stop()``, ``await writer.wait_closed()``.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from tests.timeouts import scaled

__all__ = ["AsyncioLeakLog", "collect_leaks", "new_threads_alive", "watch"]

# process-wide singletons a library starts once and keeps (not a test's leak): tqdm's progress-bar monitor
PROCESS_THREADS = frozenset({"tqdm_monitor"})
_ASYNCIO_LEAK_MARKERS = (
    "Task was destroyed but it is pending",
    "Task exception was never retrieved",
    "unclosed",
    "Unclosed",
)


class AsyncioLeakLog(logging.Handler):
    """Records asyncio's log lines that mean something was leaked (pending task destroyed, transport unclosed)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.found: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if any(m in msg for m in _ASYNCIO_LEAK_MARKERS):
            self.found.append(msg.splitlines()[0][:300])


def collect_leaks() -> list[str]:
    """``gc.collect()`` with ResourceWarning as an error; returns what finalisers complained about.

    Cheap because of ``gc.freeze()``: what survives one test's collection moves to the permanent generation, so
    the next test's collection visits only the objects created since (not the whole heap of numba, OpenCV,
    hypothesis...: a full collection took about a second per test on a loaded 2-core machine). Frozen objects
    are still freed by reference counting; only reference cycles among them that die later are never collected
    (a module fixture's garbage, torn down after its last test), which costs a little memory, not a check."""
    found: list[str] = []
    old_hook = sys.unraisablehook

    def hook(u: Any) -> None:
        exc = u.exc_value
        if isinstance(exc, ResourceWarning):
            found.append(str(exc)[:300])
        else:
            old_hook(u)

    sys.unraisablehook = hook
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", ResourceWarning)
            gc.collect()
    finally:
        sys.unraisablehook = old_hook
        gc.freeze()
    return found


def new_threads_alive(
    before: set[threading.Thread], grace_s: float = 2.0, ignore: frozenset[str] = frozenset()
) -> list[str]:
    """Threads started since ``before`` still alive after ``grace_s`` (load-scaled) seconds. Not counted: names
    in :data:`PROCESS_THREADS` or ``ignore``, and ``asyncio_N`` executor workers when ``ignore`` holds
    ``"asyncio_*"``."""
    deadline = time.monotonic() + scaled(grace_s)

    def counted(t: threading.Thread) -> bool:
        if t in before or not t.is_alive() or t.name in PROCESS_THREADS or t.name in ignore:
            return False
        return not ("asyncio_*" in ignore and t.name.startswith("asyncio_"))

    while True:
        alive = [t for t in threading.enumerate() if counted(t)]
        if not alive or time.monotonic() > deadline:
            return [f"thread {t.name!r} (daemon={t.daemon})" for t in alive]
        time.sleep(0.01)


@contextmanager
def watch() -> Iterator[AsyncioLeakLog]:
    """Attach an :class:`AsyncioLeakLog` to the ``asyncio`` logger for the duration."""
    log = AsyncioLeakLog()
    logger = logging.getLogger("asyncio")
    logger.addHandler(log)
    try:
        yield log
    finally:
        logger.removeHandler(log)
