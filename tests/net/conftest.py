"""Fixtures of the net tests.

``arun(coro)`` runs a coroutine to completion on a fresh event loop in its own thread: Playwright's sync API
(the session-wide ``browser`` fixture) leaves a running loop in the main thread, where ``asyncio.run`` fails.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine
from typing import Any

import pytest


def run_in_thread(coro: Coroutine[Any, Any, Any]) -> Any:
    result: list[Any] = []
    error: list[BaseException] = []

    def target() -> None:
        try:
            result.append(asyncio.run(coro))
        except BaseException as exc:
            error.append(exc)

    t = threading.Thread(target=target, name="net-test-loop")
    t.start()
    t.join()
    if error:
        raise error[0]
    return result[0]


@pytest.fixture
def arun() -> Callable[[Coroutine[Any, Any, Any]], Any]:
    return run_in_thread
