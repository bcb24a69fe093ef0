"""The page reports frames drawn only once its clock offset is known: a report before the first pong would put
its browser-clock times on the operation site's timeline unconverted (a feedback delay of days, and an RFC 3550
jitter that takes minutes to decay on the dashboard)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import pytest

import app.operation_site.server as operation_server
from app.protocol.messages import ErrorMsg, dump_message

pytestmark = pytest.mark.browser


def test_no_drawn_report_before_the_first_pong(
    sites: Any, page: Any, monkeypatch: pytest.MonkeyPatch, tmo: Callable[[float], float], wait: Any
) -> None:
    release = threading.Event()
    real_pong = operation_server.pong

    def held_pong(msg: Any, t1: int, t2: int) -> str:  # the real site, with its pongs held back until released
        if release.is_set():
            return real_pong(msg, t1, t2)
        return dump_message(ErrorMsg(code="invalid", detail="pong held back by the test", count=1))

    monkeypatch.setattr(operation_server, "pong", held_pong)
    o = sites.operation
    page.goto(o.join_url())
    t = int(tmo(15) * 1000)
    page.wait_for_function("() => window.telecath && telecath.framesReceived > 20", timeout=t)
    assert page.evaluate("() => telecath.offsetNs") is None  # no pong yet: not synchronised
    assert list(o.site.drawn) == [], "drawn reports were sent before the clock offset was known"

    release.set()
    wait(lambda: len(o.site.drawn) > 5, tmo(10), "drawn reports once the page has its clock offset")
    assert all(d.offset_error_ns > 0 for d in o.site.drawn)
