"""The operation site's link when the surgery site refuses it or is not there: state and reason reach browsers."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def test_wrong_link_token_keeps_link_down_with_the_reason(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    s = surgery()
    o = operation(s, link_token="a-different-token-0123456789")
    state = wait(
        lambda: o.site.link.state if "1008" in o.site.link.state.detail else None, 10, "the refusal to be reported"
    )
    assert state.state in ("down", "connecting") and "token" in state.detail
    assert not o.site.link.up and o.site.frames_relayed == 0
    assert s.site.frames > 0 and not s.site.fanout.clients  # the surgery site streams to nobody


def test_unreachable_surgery_site_backs_off_and_reports(
    operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    o = operation(f"ws://127.0.0.1:{port}")
    state = wait(lambda: o.site.link.state if "cannot reach" in o.site.link.state.detail else None, 10, "down")
    assert state.state == "down" and "retrying in" in state.detail


def test_per_message_deflate_is_off_on_both_sites(sites: Any) -> None:
    """Even when a client offers permessage-deflate, neither site negotiates it (stack.md: it costs CPU and
    delay for binary telemetry that does not compress)."""
    from websockets.sync.client import connect

    for url in (sites.surgery.ws_url + "/ws/telemetry", sites.operation.ws_url + "/ws"):
        with connect(url, compression="deflate", additional_headers={"Authorization": "Bearer x"}) as c:
            assert c.response is not None
            assert "permessage-deflate" not in c.response.headers.get("Sec-WebSocket-Extensions", ""), url
