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


def test_unreachable_surgery_site_counts_attempts_caps_back_off_and_hints(link_token: str) -> None:
    """Nothing listens at --surgery: each attempt has its own number, the back-off doubles to its cap and stays
    there, and the reason says what to check (a new user's first mistake)."""
    import asyncio
    import re
    import socket

    from app.operation_site.link import SurgeryLink
    from app.operation_site.settings import OperationSettings
    from app.protocol.messages import LinkMsg

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    settings = OperationSettings(
        link_token=link_token, surgery_url=f"ws://127.0.0.1:{port}", backoff_initial_s=0.01, backoff_max_s=0.04
    )
    states: list[LinkMsg] = []
    delays: list[float] = []

    async def run() -> None:
        seen = asyncio.Event()

        def on_state(msg: LinkMsg) -> None:
            states.append(msg)
            if msg.state == "down":
                delays.append(link.retry_delay_s)
                if len(delays) == 6:
                    seen.set()

        link = SurgeryLink(settings, lambda *_: None, lambda _: None, on_state)
        link.start()
        try:
            await asyncio.wait_for(seen.wait(), 30)
        finally:
            await link.stop()

    asyncio.run(run())
    attempts = [
        int(m.group(1)) for s in states if s.state == "connecting" and (m := re.fullmatch(r"attempt (\d+)", s.detail))
    ]
    assert attempts[:6] == [1, 2, 3, 4, 5, 6]
    assert delays == [0.01, 0.02, 0.04, 0.04, 0.04, 0.04]
    down = [s.detail for s in states if s.state == "down"]
    assert "(attempt 2;" in down[0] and "(attempt 6;" in down[4] and "capped at 0.04 s" in down[0]
    assert all(f"is `telecath surgery-site` running at ws://127.0.0.1:{port}? check --surgery" in d for d in down)
