"""Broker mode with real nats-server processes on ephemeral loopback ports (tests/broker/conftest.py): the rig
reaches browsers of several operation sites, exactly one site drives it, and faults end in a stopped, disarmed
manipulator. Every assertion is on what happened (order, counts, states); waits come from tests/timeouts.py."""

from __future__ import annotations

import asyncio
import itertools
import time
from typing import Any

import httpx
import nats
import pytest
from websockets.sync.client import ClientConnection

from app.broker.server import BrokerServer
from app.broker.subjects import RigSubjects
from app.broker.surgery_bridge import LEASE_HEADER, SITE_HEADER
from app.errors import SafetyError
from app.protocol.messages import CommandMsg, ControlMsg, StopMsg, dump_message
from tests.broker.conftest import RIG, creds
from tests.conftest import wait_until
from tests.operation_site.test_relay import BigShape, BigShapeWorld, _stalled_client
from tests.wsutil import command, join, recv_frame, recv_json

SUBJECTS = RigSubjects(RIG)


def _held(o: Any) -> bool:
    return bool(o.site.link.up and o.site.link.holds())


def _drive_until_moved(c: ClientConnection, world: Any, seq: int, timeout: float) -> int:
    """One insert command per received frame until the catheter has moved 1 mm; the next free seq."""
    start = world.update(time.monotonic_ns()).depth_mm
    deadline = time.monotonic() + timeout
    while world.update(time.monotonic_ns()).depth_mm < start + 1.0:
        if time.monotonic() >= deadline:  # a wait that gave up, not a timing
            pytest.fail("the catheter did not move")
        c.send(command(seq, 10.0))
        seq += 1
        recv_frame(c, timeout, skip_images=True)
    return seq


def _at_rest(world: Any) -> bool:
    s = world.update(time.monotonic_ns())
    return s.insert_mm_s == 0 and s.commanded_insert_mm_s == 0


def test_rig_reaches_browsers_of_two_sites_and_a_late_site_has_the_last_values(
    broker_surgery: Any, broker_operation: Any, tmo: Any
) -> None:
    s = broker_surgery()
    a = broker_operation("milan")
    wait_until(lambda: _held(a), 20, "milan to hold the rig")
    # lyon joins later: hello and chart were published once, long before; it has them from the KV bucket.
    b = broker_operation("lyon")
    wait_until(lambda: b.site.link.up, 20, "lyon's link")
    assert b.site.latest_hello() == s.site.hello and b.site.latest_chart() == s.site.chart
    assert not b.site.link.holds() and b.site.link.lease_status()["holder"] == "milan"
    for o in (a, b):
        c, _welcome = join(o.ws_url, o.tokens["observer"], "viewer", tmo(10))
        with c:
            f1, f2 = recv_frame(c, tmo(10)), recv_frame(c, tmo(10))
        assert f1.relay is not None and f2.frame_id > f1.frame_id  # the relay block is this site's own
        assert f1.relay.offset_error_ns >= 0 or f2.relay is not None
    wait_until(lambda: a.site.link.clock.synced and b.site.link.clock.synced, 10, "clock sync by request/reply")
    assert a.site.link.clock.error_ns is not None and a.site.link.clock.error_ns >= 0


def test_broker_killed_while_driving_stops_disarms_and_needs_an_arm_after_it_is_back(
    broker: BrokerServer, broker_surgery: Any, broker_operation: Any, tmo: Any
) -> None:
    s = broker_surgery()
    a = broker_operation("milan")
    wait_until(lambda: _held(a), 20, "milan to hold the rig")
    world, site = s.site.world, s.site
    inst, _ = join(a.ws_url, a.tokens["instructor"], "instructor", tmo(10), max_queue=None)
    with inst:
        seq = _drive_until_moved(inst, world, 1, tmo(10))
        stops_before = len(site.stops)
        port = broker.port
        broker.kill()
        wait_until(lambda: not site.supervisor.armed, 10, "the surgery site to disarm")
        wait_until(lambda: _at_rest(world), 10, "the catheter to stop")
        kinds = [e.kind for e in site.stops[stops_before:]]
        assert kinds and kinds[0] in ("link_stop", "hold"), kinds
        assert any("broker" in e.reason or "lapsed" in e.reason for e in site.stops[stops_before:])
        recv_json(inst, lambda m: m["type"] == "link" and m["state"] == "down", tmo(10))

        broker.start()  # the same data folder and port (the fixture stops it)
        assert broker.port == port
        # Both sites reconnect by themselves; the rig is still disarmed: commands are refused, nothing moves.
        wait_until(
            lambda: site.broker.connects >= 2 and _held(a) and site.broker.gate.active is not None,
            30,
            "both sites back on the broker, the surgery site seeing milan's renewed lease",
        )
        recv_json(inst, lambda m: m["type"] == "link" and m["state"] == "up", tmo(10))
        refused = site.gate.refused
        inst.send(command(seq, 10.0))
        seq += 1
        err = recv_json(inst, lambda m: m["type"] == "error", tmo(10), "the refusal")
        assert err["code"] == "not_armed", err
        assert site.gate.refused > refused
        assert not site.supervisor.armed and _at_rest(world)
        inst.send(dump_message(ControlMsg(action="arm")))
        wait_until(lambda: site.supervisor.armed, 10, "the explicit re-arm")
        _drive_until_moved(inst, world, seq, tmo(10))


def test_one_operation_site_killed_the_other_sites_browsers_see_no_gap(
    broker_surgery: Any, broker_operation: Any, tmo: Any
) -> None:
    s = broker_surgery()
    a = broker_operation("milan")
    b = broker_operation("lyon")
    wait_until(lambda: _held(a) and b.site.link.up, 20, "both sites on the rig")
    client = next(c for c in s.site.fanout.clients if c.name == "broker")
    c, _ = join(b.ws_url, b.tokens["observer"], "viewer", tmo(10), max_queue=None)
    with c:
        ids = [recv_frame(c, tmo(10)).frame_id for _ in range(10)]
        dropped_before = client.dropped_frames
        a.stop()  # milan goes away (its lease lapses: the surgery site stops and disarms)
        ids += [recv_frame(c, tmo(10)).frame_id for _ in range(60)]
        dropped = client.dropped_frames - dropped_before
        browser = next(x for x in b.site.fanout.clients)
    gaps = sum(y - x - 1 for x, y in itertools.pairwise(ids))
    assert all(y > x for x, y in itertools.pairwise(ids))
    # Every frame missing at lyon's browser was replaced (newest wins) at the surgery site or at lyon's own fan-out.
    assert gaps <= dropped + browser.dropped_frames, (ids, dropped, browser.dropped_frames)
    wait_until(lambda: not s.site.supervisor.armed, 10, "milan's lapsed lease to disarm the rig")
    # milan's holding ended: the surgery site saw it lapse, or (when lyon's clock saw the lapse first and lyon
    # took the rig before the surgery site's next look) saw it handed to lyon; either ends it and disarms
    ends = s.site.broker.lease_ends
    assert any("of milan lapsed" in r or "handed from milan to lyon" in r for r in ends), ends


def test_a_slow_browser_delays_nobody(broker_surgery: Any, broker_operation: Any, tmo: Any) -> None:
    """A stalled browser at milan (tiny receive buffer, never reads) while 24 kB frames come at 90 Hz: its slot is
    replaced (newest wins), and the live browsers at milan and lyon keep getting the stream meanwhile."""
    s = broker_surgery(
        world=BigShapeWorld(fps=90, now_ns=time.monotonic_ns()), reconstructor=BigShape(), fps=90, stereo_every=1
    )
    a = broker_operation("milan")
    b = broker_operation("lyon")
    wait_until(lambda: a.site.link.up and b.site.link.up, 20, "both sites on the rig")
    stalled = _stalled_client(a.port, a.tokens["observer"])
    try:
        fast_a, _ = join(a.ws_url, a.tokens["observer"], "fast-a", tmo(10), max_queue=None)
        fast_b, _ = join(b.ws_url, b.tokens["observer"], "fast-b", tmo(10), max_queue=None)
        with fast_a, fast_b:
            stalled_client = next(c for c in a.site.fanout.clients if c.name == "stalled")
            ids: dict[str, list[int]] = {"a": [], "b": []}
            t_give_up = time.monotonic() + tmo(30)
            while stalled_client.dropped_frames < 60:  # 60 frames the stalled browser never got
                if time.monotonic() >= t_give_up:
                    pytest.fail("the stalled client never stalled: the test proves nothing")
                for key, c in (("a", fast_a), ("b", fast_b)):
                    ids[key].append(recv_frame(c, tmo(10)).frame_id)
        assert s.site.frames > 0
    finally:
        stalled.close()
    for key, got in ids.items():
        span = got[-1] - got[0] + 1
        assert len(got) >= 0.5 * span, f"browser {key} got {len(got)} of {span} frames while the other stalled"


def test_hand_off_stops_first_and_the_new_holder_arms(
    broker: BrokerServer, broker_surgery: Any, broker_operation: Any, tmo: Any
) -> None:
    s = broker_surgery()
    a = broker_operation("milan")
    wait_until(lambda: _held(a), 20, "milan to hold the rig")
    b = broker_operation("lyon")
    wait_until(lambda: b.site.link.up, 20, "lyon's link")
    site, world = s.site, s.site.world
    ia, _ = join(a.ws_url, a.tokens["instructor"], "ann", tmo(10), max_queue=None)
    ib, _ = join(b.ws_url, b.tokens["instructor"], "bob", tmo(10), max_queue=None)
    with ia, ib:
        _drive_until_moved(ia, world, 1, tmo(10))
        ka = {"Authorization": f"Bearer {a.site.instructor_key}"}
        kb = {"Authorization": f"Bearer {b.site.instructor_key}"}
        assert httpx.post(f"{b.base_url}/api/broker/accept", headers=kb).status_code == 409  # not offered yet
        r = httpx.post(f"{a.base_url}/api/broker/offer", json={"to": "lyon"}, headers=ka)
        assert r.status_code == 200 and r.json()["offered_to"] == "lyon"
        applied_before = site.broker.applied
        stops_before = len(site.stops)
        r = httpx.post(f"{b.base_url}/api/broker/accept", headers=kb, timeout=tmo(10))
        assert r.status_code == 200 and r.json()["held_here"]
        wait_until(
            lambda: site.broker.gate.active is not None and site.broker.gate.active.holder == "lyon",
            10,
            "the surgery site to see lyon's holding",
        )
        # The hand-off stopped and disarmed the manipulator, before anything of lyon's was applied.
        new = site.stops[stops_before:]
        # (a watchdog hold may come first: milan's last command is older than the window by now)
        handed = [e for e in new if e.kind == "link_stop" and "handed from milan to lyon" in e.reason]
        assert len(handed) == 1 and handed[0].disarmed, new
        assert all(e.kind in ("hold", "link_stop") for e in new), new
        assert not site.supervisor.armed and world.update(time.monotonic_ns()).commanded_insert_mm_s == 0
        wait_until(lambda: _at_rest(world), 10, "the catheter to come to rest")
        assert site.broker.applied == applied_before
        # milan no longer drives: its site refuses locally; lyon arms and drives.
        wait_until(lambda: not a.site.link.holds(), 10, "milan to see it no longer holds the rig")
        ia.send(command(1000, 10.0))
        recv_json(ia, lambda m: m["type"] == "error", tmo(10), "milan's refusal")
        ib.send(dump_message(ControlMsg(action="arm")))
        wait_until(lambda: site.supervisor.armed, 10, "lyon's arm")
        _drive_until_moved(ib, world, 1, tmo(10))


def test_a_site_without_the_lease_cannot_move_the_rig_but_can_stop_it(
    broker: BrokerServer, broker_surgery: Any, broker_operation: Any, tmo: Any
) -> None:
    s = broker_surgery()
    a = broker_operation("milan")
    c = broker_operation("oslo", take_lease=False)
    wait_until(lambda: _held(a) and c.site.link.up, 20, "milan holding, oslo on the rig")
    site = s.site

    async def check() -> None:
        with_lease_refused = site.broker.refused_lease
        # oslo's own link refuses to send a command it has no lease for ...
        try:
            await c.site.link.send(CommandMsg(seq=1, insert_mm_s=10.0, rotate_deg_s=0.0, t_client_ns=1, deadman=True))
            raise AssertionError("oslo sent a command without the lease")
        except SafetyError as exc:
            assert exc.code == "not_lease_holder"
        # ... and a forged lease header from a client with operation credentials is refused by the surgery site.
        cr = creds(broker, "operation")
        nc = await nats.connect(broker.url, user=cr.user, password=cr.password)
        try:
            errors = await nc.subscribe(SUBJECTS.errors("oslo"))
            cmd = CommandMsg(seq=10_000, insert_mm_s=10.0, rotate_deg_s=0.0, t_client_ns=1, deadman=True)
            await nc.publish(
                SUBJECTS.control, dump_message(cmd).encode(), headers={LEASE_HEADER: "forged", SITE_HEADER: "oslo"}
            )
            err = await errors.next_msg(timeout=tmo(10))
            assert b"not_lease_holder" in err.data
            assert site.broker.refused_lease == with_lease_refused + 1
            # A stop from anyone is applied (stopping always wins).
            stops = len(site.stops)
            await nc.publish(SUBJECTS.control, dump_message(StopMsg(seq=0)).encode(), headers={SITE_HEADER: "oslo"})
            await nc.flush()
            for _ in range(200):
                if len(site.stops) > stops:
                    break
                await asyncio.sleep(0.01)
            assert site.stops[-1].kind == "stop"
        finally:
            await nc.close()

    asyncio.run(check())
    assert site.gate.commands == 0 and _at_rest(site.world)


def test_permission_denials(broker: BrokerServer, broker_surgery: Any, broker_operation: Any, tmo: Any) -> None:
    """Viewer credentials cannot publish commands or write the lease; operation credentials cannot publish
    telemetry; surgery credentials cannot publish commands. A viewer-only relay still shows the rig."""
    s = broker_surgery()
    v = broker_operation("viewer1", role="viewer")
    wait_until(lambda: v.site.link.up, 20, "the viewer relay's link")
    site = s.site

    async def check() -> None:
        async def attempt(role: str, subject: str, lease_write: bool = False, denied: bool = True) -> list[str]:
            """Publish on ``subject`` with ``role``'s credentials; the server's permission errors, in order."""
            errors: list[str] = []

            async def on_error(exc: Exception) -> None:
                errors.append(str(exc).lower())

            cr = creds(broker, role)
            nc = await nats.connect(broker.url, user=cr.user, password=cr.password, error_cb=on_error)
            try:
                await nc.publish(subject, b'{"type":"stop","seq":0}')
                await nc.flush(timeout=tmo(10))  # the server answered the publish (an -ERR) before this PONG
                write = None
                if lease_write:
                    kv = await nc.jetstream(timeout=tmo(5)).key_value("telecath_lease")
                    # a refused write gets no reply (only the -ERR below): its request runs until cancelled
                    write = asyncio.ensure_future(kv.create(RIG, b"{}"))
                    await nc.flush(timeout=tmo(10))  # the -ERR of the refused write came before this PONG
                # nats-py hands each -ERR to error_cb in a task of its own: wait for it (bounded), then close.
                deadline = time.monotonic() + tmo(5)
                while denied and len([e for e in errors if "permissions violation" in e]) < 1 + lease_write:
                    if time.monotonic() > deadline or (write is not None and write.done()):
                        break
                    await asyncio.sleep(0.01)
                if write is not None:
                    if write.done() and not write.cancelled() and write.exception() is None:
                        raise AssertionError("a viewer wrote the lease")
                    write.cancel()
                    await asyncio.gather(write, return_exceptions=True)
            finally:
                await nc.close()
            return [e for e in errors if "permissions violation" in e]

        received = site.broker.received
        denied = {
            "viewer control": await attempt("viewer", SUBJECTS.control, lease_write=True),
            "surgery control": await attempt("surgery", SUBJECTS.control),
            "operation telemetry": await attempt("operation", SUBJECTS.telemetry),
            "viewer events": await attempt("viewer", SUBJECTS.events),
        }
        for what, errs in denied.items():
            assert errs, f"{what}: the server reported no permission violation"
        assert any("$kv.telecath_lease" in e for e in denied["viewer control"]), denied
        assert site.broker.received == received  # nothing reached the surgery site's command subject
        # The positive control: the same publish with operation credentials does arrive.
        assert await attempt("operation", SUBJECTS.control, denied=False) == []
        for _ in range(500):
            if site.broker.received > received:
                break
            await asyncio.sleep(0.01)
        assert site.broker.received == received + 1

    asyncio.run(check())
    with join(v.ws_url, v.tokens["observer"], "watcher", tmo(10))[0] as c:
        assert recv_frame(c, tmo(10)).relay is not None


def test_in_broker_mode_the_direct_control_socket_is_refused(broker_surgery: Any, link_token: str, tmo: Any) -> None:
    """Exactly one controller: a surgery site in broker mode closes /ws/control (1008, with the reason); its
    telemetry socket still serves (read only)."""
    from websockets.exceptions import ConnectionClosed

    from tests.wsutil import bearer_ws

    s = broker_surgery()
    with bearer_ws(s.ws_url + "/ws/control", link_token) as c:
        try:
            c.recv(timeout=tmo(10))
            raise AssertionError("the control socket stayed open in broker mode")
        except ConnectionClosed as exc:
            assert exc.rcvd is not None and exc.rcvd.code == 1008 and "broker mode" in exc.rcvd.reason
    with bearer_ws(s.ws_url + "/ws/telemetry", link_token) as t:
        assert recv_frame(t, tmo(10)).frame_id >= 0
