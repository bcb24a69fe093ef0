"""Fuzzing every inbound message type against live servers (hypothesis, thousands of cases).

For each case: send it, then a ping with a fresh id, and read until that ping's pong. The server must answer
every message that is not valid for that socket with an ``error`` (counted), never crash, and keep the
connection: the pong proves it is still serving."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.sync.client import ClientConnection, connect

from app.operation_site.server import BROWSER_ACCEPTS
from app.operation_site.server import create_app as create_operation_app
from app.operation_site.settings import OperationSettings
from app.protocol.messages import (
    CommandMsg,
    ControlMsg,
    FeedbackModeMsg,
    JoinMsg,
    PingMsg,
    StopMsg,
    dump_message,
)
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker
from tests.conftest import TEST_TOKEN, scaled, start_server, wait_until

TYPES = [
    "command", "stop", "ping", "pong", "hello", "chart", "status", "event", "error", "link", "drawn",
    "feedback_mode", "join", "welcome", "control", "session", "nonsense",
]  # fmt: skip
FIELDS = [
    "seq", "insert_mm_s", "rotate_deg_s", "t_client_ns", "id", "t0_ns", "t1_ns", "reason", "action", "target",
    "mode", "frame_id", "token", "deadman", "v", "state", "kind",
]  # fmt: skip
values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=40),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)
objects = st.builds(
    lambda t, fields, v: json.dumps({"type": t, "v": v, **fields}),
    st.sampled_from(TYPES),
    st.dictionaries(st.sampled_from(FIELDS), values, max_size=6),
    st.sampled_from([1, 1, 1, 2, "1"]),
)
# Deep nesting (the review's ``"[" * 20000``): bare, or as the value of a field of a real message type.
deep = st.builds(
    lambda n, opener, wrap: (
        (f'{{"type": "{wrap}", "v": 1, "seq": 1, "x": ' if wrap else "")
        + (opener * n)
        + ("]" * n if opener == "[" else "")
        + ("}" if wrap else "")
    ),
    st.integers(min_value=1, max_value=30_000),
    st.sampled_from(["[", "{", '{"a":', "[{"]),
    st.sampled_from(["", "stop", "command", "ping"]),
)
garbage = st.one_of(
    deep,
    st.text(max_size=60),
    st.binary(max_size=80),
    st.builds(json.dumps, st.recursive(values, lambda c: st.lists(c, max_size=3), max_leaves=5)),
)
cases = st.one_of(objects, objects, garbage)


# Required fields of the messages a fuzz case can carry (docs/protocol.md), written out here, not read from
# the models the parser validates with.
REQUIRED = {
    "command": {"seq", "insert_mm_s", "rotate_deg_s", "t_client_ns"},
    "stop": {"seq"},
    "ping": {"id", "t0_ns"},
}


class Probe:
    """One live connection and the bookkeeping of what came back."""

    def __init__(self, conn: ClientConnection, allowed: tuple[type, ...]) -> None:
        self.conn = conn
        self.allowed = allowed
        self.type_names = {t.model_fields["type"].default for t in allowed}
        self.ping_id = 1_000_000
        self.errors = 0
        self.codes: list[str] = []  # error codes of the last case

    def expect_bad(self, case: str | bytes) -> bool:
        """Certainly bad by docs/protocol.md's rules, decided here without the parser under test: binary on a
        JSON socket, not JSON, not an object, a type this socket does not take, a version other than 1, or a
        command/stop/ping without its required fields. Anything else may still be refused (role, replay,
        limits, a field's range) with an error, which is fine; only the connection must keep serving."""
        if isinstance(case, bytes):
            return True
        try:
            raw = json.loads(case)
        except (ValueError, RecursionError):  # nested far past docs/protocol.md's bound of 16 levels
            return True
        if not isinstance(raw, dict):
            return True
        if raw.get("type") not in self.type_names or raw.get("v", 1) != 1:
            return True
        return not REQUIRED.get(raw["type"], set()) <= raw.keys()

    def send_and_check(self, case: str | bytes) -> None:
        bad = self.expect_bad(case)
        self.conn.send(case)
        self.ping_id += 1
        self.conn.send(dump_message(PingMsg(id=self.ping_id, t0_ns=time.monotonic_ns())))
        errors = 0
        self.codes = []
        deadline = time.monotonic() + scaled(5)
        while True:
            if time.monotonic() >= deadline:
                pytest.fail(f"no pong after {case!r}: the connection stopped serving")
            m = self.conn.recv(timeout=scaled(5))
            if isinstance(m, bytes):
                continue
            d = json.loads(m)
            if d["type"] == "error":
                errors += 1
                assert d["detail"] and d["code"]
                self.codes.append(d["code"])
            elif d["type"] == "pong" and d["id"] == self.ping_id:
                break
        if bad:
            assert errors >= 1, f"{case!r} was not answered with an error"
        self.errors += errors


@pytest.fixture(scope="module")
def live() -> Iterator[dict[str, Any]]:
    s_settings = SurgerySettings(link_token=TEST_TOKEN, port=0, source="simple")
    world = SimpleWorld(limits=s_settings.limits, fps=s_settings.fps, now_ns=time.monotonic_ns())
    s = start_server(create_surgery_app(s_settings, world, make_tracker(s_settings, world)))
    o_settings = OperationSettings(link_token=TEST_TOKEN, surgery_url=s.ws_url, port=0)
    o = start_server(create_operation_app(o_settings))
    wait_until(lambda: o.site.link.up, 10, "the link")
    _, links = o.site.sessions.create("fuzz", time.monotonic_ns())
    token = links["instructor"].split("#join=")[1]
    # The probes' sockets live as long as the module's servers (opened here, closed at its teardown): a
    # connection a test opened and left to the next would count as its leak (tests/leaks.py).
    # ping_interval=None: the probes' own keepalive (a pong within 20 s) is not under test, and on a loaded machine
    # with a second test worker it closed the probe with 1011 mid-fuzz; every case ends in a ping/pong of its own.
    # max_queue=None: between tests nobody reads a probe, and with websockets' default high-water mark (16 frames,
    # half a second of telemetry) its reader thread stopped reading, so it no longer answered the server's own
    # keepalive pings and, at load 14, the operation site dropped the socket before the next test used it.
    browser = connect(
        o.ws_url + "/ws", compression=None, open_timeout=scaled(5), max_size=None, ping_interval=None, max_queue=None
    )
    browser.send(dump_message(JoinMsg(token=token, name="fuzzer")))
    control = connect(
        s.ws_url + "/ws/control",
        additional_headers={"Authorization": f"Bearer {TEST_TOKEN}"},
        compression=None,
        open_timeout=scaled(5),
        max_size=None,
        ping_interval=None,
        max_queue=None,
    )
    try:
        yield {
            "surgery": s,
            "operation": o,
            "token": token,
            "browser_probe": Probe(browser, BROWSER_ACCEPTS),
            "control_probe": Probe(control, (CommandMsg, StopMsg, PingMsg, ControlMsg, FeedbackModeMsg)),
        }
    finally:
        browser.close()
        control.close()
        o.stop()
        s.stop()


# The servers run in threads of this process and websockets' keepalive pings draw from the global ``random``
# (``random.getrandbits``); Hypothesis sees the global state change during a draw and blames the strategies,
# more often on a loaded machine. Our strategies use no ``random``: that one warning is not an error here.
pytestmark = pytest.mark.filterwarnings(
    "ignore:Do not use the `random` module inside strategies:hypothesis.errors.HypothesisDeprecationWarning"
)
FUZZ = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
# The servers' threads draw from the global ``random`` while hypothesis draws an example (websockets' keepalive
# ping payload, ``random.getrandbits``: the operation site's link pings every 5 s, uvicorn every 20 s).
# Hypothesis then warns that a strategy used ``random``, which under filterwarnings=error failed the test now
# and then. The strategies here use no ``random``: that one warning is ignored, nothing else.
OTHER_THREADS_RANDOM = pytest.mark.filterwarnings(
    "ignore:Do not use the `random` module inside strategies:hypothesis.errors.HypothesisDeprecationWarning"
)


@pytest.mark.slow  # 1000 messages over a real socket
@OTHER_THREADS_RANDOM
@FUZZ
@given(case=cases)
def test_fuzz_browser_socket(live: dict[str, Any], case: str | bytes) -> None:
    live["browser_probe"].send_and_check(case)


@pytest.mark.slow  # 1000 messages over a real socket
@OTHER_THREADS_RANDOM
@FUZZ
@given(case=cases)
def test_fuzz_surgery_control_socket(live: dict[str, Any], case: str | bytes) -> None:
    live["control_probe"].send_and_check(case)


@pytest.mark.parametrize("socket", ["browser_probe", "control_probe"])
def test_deep_nesting_answered_and_socket_kept(live: dict[str, Any], socket: str) -> None:
    """The review's repro: ``"[" * 20000 + "]" * 20000`` raised RecursionError and dropped the socket (on
    /ws/control a link loss that stopped and disarmed the rig). Now: an ``invalid`` error, the pong after it,
    and the surgery site saw no link loss."""
    probe = live.get(socket)
    if probe is None:
        pytest.skip("the fuzz test of this socket did not run")
    s = live["surgery"].site
    links_lost = sum(1 for ev in s.stops if ev.kind == "link_stop")
    before = probe.errors
    for case in ("[" * 20000 + "]" * 20000, '{"type": "stop", "v": 1, "seq": 1, "reason": ' + "[" * 20000 + "}"):
        probe.send_and_check(case)
        assert probe.codes == ["invalid"], probe.codes
    assert probe.errors >= before + 2
    assert sum(1 for ev in s.stops if ev.kind == "link_stop") == links_lost


def test_servers_survived(live: dict[str, Any]) -> None:
    """After the fuzzing both sites are still linked and streaming, and both sockets still answer bad input with
    an error (run alone, this test sends those cases itself: it never passes on nothing)."""
    for key in ("browser_probe", "control_probe"):
        for case in (b"\x00\x01", "{not json", json.dumps({"type": "nonsense", "v": 1}), '{"type": "command"}'):
            assert live[key].expect_bad(case)
            live[key].send_and_check(case)
    o = live["operation"]
    wait_until(lambda: o.site.link.up, 10, "the link after fuzzing")
    n = o.site.frames_relayed
    wait_until(lambda: o.site.frames_relayed > n + 5, 10, "telemetry after fuzzing")
