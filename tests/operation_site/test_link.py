"""The operation site's link when the surgery site refuses it or is not there: state and reason reach browsers."""

from __future__ import annotations

import itertools
import json
import re
import socket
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


def _record_downs(o: Any) -> list[float]:
    """Back-off delays (s) of every ``down`` state the link reports from now on, in order."""
    link = o.site.link
    report = link.on_state
    delays: list[float] = []

    def record(msg: Any) -> None:
        if msg.state == "down":
            m = re.search(r"retrying in ([0-9.]+) s", msg.detail)
            assert m, msg.detail
            delays.append(float(m.group(1)))
        report(msg)

    link.on_state = record  # observes the real link's state changes; the site still gets every one
    return delays


def _doubles_to_the_cap(delays: list[float], cap: float) -> bool:
    return all(b == min(round(2 * a, 1), cap) for a, b in itertools.pairwise(delays))


def test_unreachable_surgery_site_backs_off_and_reports(
    operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    o = operation(f"ws://127.0.0.1:{port}", backoff_initial_s=0.1, backoff_max_s=0.8)
    delays = _record_downs(o)
    state = wait(lambda: o.site.link.state if "cannot reach" in o.site.link.state.detail else None, 10, "down")
    assert state.state in ("down", "connecting")
    wait(lambda: len(delays) >= 6, 20, "six failed attempts")
    # each wait doubles the one before (0.1, 0.2, 0.4, 0.8 s) and stays at the cap
    assert _doubles_to_the_cap(delays, 0.8), delays
    assert delays[-2:] == [0.8, 0.8], delays
    assert not o.site.link.up and o.site.link.connects == 0


def test_a_surgery_site_that_closes_is_retried_and_back_off_restarts_after_up(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    s = surgery()
    o = operation(s, backoff_initial_s=0.1, backoff_max_s=0.8)
    wait(lambda: o.site.link.up, 10, "the link")
    delays = _record_downs(o)
    s.stop()  # a clean shutdown: uvicorn closes both sockets
    wait(lambda: len(delays) >= 4, 20, "four failed attempts after the close")
    assert delays[0] == 0.1 and _doubles_to_the_cap(delays, 0.8), delays
    assert not o.site.link.up and o.site.link.connects == 1
    s2 = surgery(port=s.port)
    wait(lambda: o.site.link.up and o.site.link.connects == 2, 20, "the link to come back")
    n = len(delays)
    s2.stop()
    wait(lambda: len(delays) > n, 20, "the second close")
    assert delays[n] == 0.1, delays  # the back-off starts over once the link was up


def test_a_command_while_the_link_is_down_is_refused_not_queued(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    from websockets.sync.client import connect

    from app.protocol.messages import CommandMsg, JoinMsg, dump_message

    s = surgery()
    o = operation(s)
    wait(lambda: o.site.link.up, 10, "the link")
    with connect(o.ws_url + "/ws", open_timeout=tmo(5)) as ws:
        ws.send(dump_message(JoinMsg(token=o.tokens["instructor"], name="instructor")))
        wait(lambda: o.site.sessions.registry.sessions()[0].controller is not None, 10, "the instructor")
        s.stop()
        wait(lambda: not o.site.link.up, 10, "the link to go down")
        forwarded = o.site.commands_forwarded
        ws.send(dump_message(CommandMsg(seq=1, insert_mm_s=5.0, rotate_deg_s=0.0, t_client_ns=1)))
        while True:
            msg = ws.recv(timeout=tmo(5))
            if isinstance(msg, str) and json.loads(msg)["type"] == "error":
                break
        err = json.loads(msg)
        assert "not sent" in err["detail"] and "link" in err["detail"], err
        assert o.site.commands_forwarded == forwarded


def test_per_message_deflate_is_off_on_both_sites(sites: Any) -> None:
    """Even when a client offers permessage-deflate, neither site negotiates it (it costs CPU and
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
