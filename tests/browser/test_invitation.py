"""The page opened with a wrong (or expired) invitation, or with none, in Chromium: it says what to do, does not
claim to have joined, and does not reconnect in a loop (the site answered; retrying cannot help)."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

import pytest

pytestmark = pytest.mark.browser

INVALID = "this invitation is not valid: ask the instructor for a new link"


@pytest.fixture
def site(operation: Callable[..., Any]) -> Any:
    """An operation site (its surgery site need not be up: joining is the operation site's business)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return operation(f"ws://127.0.0.1:{port}")


def _opened_sockets(page: Any) -> list[str]:
    urls: list[str] = []
    page.on("websocket", lambda ws: urls.append(ws.url))
    return urls


def test_wrong_invitation_says_so_and_stops_retrying(site: Any, page: Any, tmo: Callable[[float], float]) -> None:
    t = int(tmo(10) * 1000)
    opened = _opened_sockets(page)
    page.goto(f"{site.base_url}/#join=not-a-real-invitation-token")
    page.wait_for_function(
        "() => window.telecath && telecath.refused !== null && telecath.socket === 'closed'", timeout=t
    )
    state = page.evaluate(
        "() => ({refused: telecath.refused, joined: telecath.joined, link: telecath.link, "
        "retry: telecath.retryScheduled, attempts: telecath.connectAttempts, codes: telecath.errors.map(e => e.code)})"
    )
    assert state == {
        "refused": INVALID,
        "joined": False,
        "link": "refused",
        "retry": False,
        "attempts": 1,
        "codes": ["unauthorized"],
    }
    assert page.inner_text("#notice") == INVALID and page.is_visible("#notice")
    assert "unreachable" not in page.inner_text("body")
    # An observation window, not synchronisation: the old page reconnected after 200 ms, 400 ms, ... (~4 a second).
    page.wait_for_timeout(1000)
    assert page.evaluate("() => [telecath.connectAttempts, telecath.retryScheduled]") == [1, False]
    assert len(opened) == 1


def test_page_without_invitation_says_how_to_get_one(site: Any, page: Any, tmo: Callable[[float], float]) -> None:
    t = int(tmo(10) * 1000)
    opened = _opened_sockets(page)
    page.goto(f"{site.base_url}/")
    page.wait_for_function("() => window.telecath && telecath.refused !== null", timeout=t)
    notice = page.inner_text("#notice")
    assert "needs an invitation link" in notice and "ask the instructor" in notice and "#join=" in notice
    assert "join first" not in notice and "'type'" not in notice  # not the protocol's words
    assert page.evaluate("() => [telecath.joined, telecath.connectAttempts, telecath.retryScheduled]") == [
        False,
        0,
        False,
    ]
    assert opened == []


def test_valid_invitation_joins(site: Any, page: Any, tmo: Callable[[float], float]) -> None:
    """The same page with a real invitation joins: ``joined`` turns true and no notice shows."""
    t = int(tmo(10) * 1000)
    page.goto(site.join_url("observer"))
    page.wait_for_function(
        "() => window.telecath && telecath.joined === true && telecath.role === 'observer'", timeout=t
    )
    assert page.evaluate("() => telecath.refused") is None and page.is_hidden("#notice")
