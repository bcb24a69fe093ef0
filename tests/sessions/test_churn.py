"""Observer churn (issue 15, item 4), through real servers: 300 join-then-close cycles with the observer link
grew the participant list to 627 entries, each session message to 52-72 kB, and a reading instructor was closed
with 1013 and lost control. Now who left is pruned, observers beyond 20 are counted not listed, a newer
session state replaces a queued one, each browser's queue is bounded in bytes, and joins are rate-limited per
invitation and per address. The controller stays connected and keeps getting frames (counts, not timings)."""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.protocol.messages import JoinMsg, PingMsg, dump_message
from tests.wsutil import join, recv_json

CYCLES = 300


class Reader(threading.Thread):
    """The controller's page: reads everything (counting frames, keeping the largest session message)."""

    def __init__(self, conn: ClientConnection) -> None:
        super().__init__(daemon=True, name="controller-reader")
        self.conn = conn
        self.frames = 0
        self.largest_session = 0
        self.closed: ConnectionClosed | None = None
        self.halt = threading.Event()

    def run(self) -> None:
        try:
            while not self.halt.is_set():
                try:
                    m = self.conn.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes):
                    self.frames += 1
                elif '"type":"session"' in m:
                    self.largest_session = max(self.largest_session, len(m))
        except ConnectionClosed as exc:
            self.closed = exc


def _churn_once(url: str, token: str, timeout: float) -> str:
    """Open /ws, join as observer, read the first answer (welcome, or the refusal), close. Returns its type
    or error code."""
    with connect(url + "/ws", compression=None, open_timeout=timeout) as c:
        c.send(dump_message(JoinMsg(token=token, name="churn")))
        try:
            while True:
                m = c.recv(timeout=timeout)
                if isinstance(m, str):
                    d = json.loads(m)
                    if d["type"] in ("welcome", "error"):
                        return str(d["type"] if d["type"] == "welcome" else d["code"])
        except ConnectionClosed:
            return "closed"


def test_observer_churn_leaves_the_controller_connected_with_a_short_list(
    surgery: Any, operation: Any, wait: Any, tmo: Callable[[float], float], tmp_path: Path
) -> None:
    s = surgery()
    o = operation(s, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    site, session = o.site, o.site.sessions.registry.sessions()[0]
    ctl, welcome = join(o.ws_url, o.tokens["instructor"], "Dr I", tmo(5), max_queue=None)
    assert session.controller == welcome["participant_id"]
    reader = Reader(ctl)
    reader.start()
    client = site.participants[welcome["participant_id"]][1]
    relayed0, sent0, dropped0 = site.frames_relayed, client.sent_frames, client.dropped_frames
    outcomes: dict[str, int] = {}
    for _ in range(CYCLES):
        r = _churn_once(o.ws_url, o.tokens["observer"], tmo(5))
        outcomes[r] = outcomes.get(r, 0) + 1
    # Every churner is gone: only the controller is left in the live state.
    wait(lambda: len(site.participants) == 1, 10, "the churners to be gone")
    relayed = site.frames_relayed - relayed0
    sent, dropped = client.sent_frames - sent0, client.dropped_frames - dropped0
    reader.halt.set()
    reader.join(tmo(5))
    assert reader.closed is None and not client.closed.is_set(), f"controller closed: {client.close_reason}"
    ctl.send(dump_message(PingMsg(id=77, t0_ns=0)))
    recv_json(ctl, lambda m: m["type"] == "pong" and m["id"] == 77, tmo(5))
    assert session.controller == welcome["participant_id"]  # still holds control
    assert [p["id"] for p in session.public()["participants"]] == [welcome["participant_id"]]  # type: ignore[union-attr]
    ctl.close()

    print(
        f"\nchurn: {outcomes}; frames relayed {relayed}, sent {sent}, replaced {dropped}; "
        f"largest session message {reader.largest_session} B"
    )
    assert set(outcomes) <= {"welcome", "rate_limited"}, outcomes
    assert outcomes.get("rate_limited", 0) > 0  # joins are limited per invitation / address
    assert 0 < reader.largest_session < 4000, reader.largest_session  # no list of hundreds of entries
    # Full frame rate, as counts: every frame relayed during the churn was sent to the controller or replaced
    # by a newer one in its newest-wins slot, and nearly all were sent.
    assert sent + dropped >= relayed - 2 and sent >= 0.9 * relayed, (relayed, sent, dropped)
    # The recording keeps who came and went.
    db = sqlite3.connect(f"file:{site.settings.db_path}?mode=ro", uri=True)
    kinds = dict(
        db.execute("SELECT kind, COUNT(*) FROM events WHERE session_id = ? GROUP BY kind", (session.session_id,))
    )
    db.close()
    assert kinds.get("join", 0) == outcomes["welcome"] + 1 and kinds.get("leave", 0) >= outcomes["welcome"]


def test_unlimited_churn_with_a_controller_not_reading_keeps_it_connected(
    surgery: Any, operation: Any, wait: Any, tmo: Callable[[float], float], tmp_path: Path
) -> None:
    """The review's repro without the join limit (lifted here, as for a crowd of real observers behind one
    address): 300 observers join and leave while the controller does not read at all (a page on a poor link,
    at its worst). Every churner is welcomed; the participant list stays one entry, no session message the
    controller gets names more than 20 observers, and afterwards the controller is still connected, holds
    control and gets frames. (Before the fix each message listed everyone who ever joined.)"""
    s = surgery()
    o = operation(s, db_path=tmp_path / "rec.sqlite", join_burst=10 * CYCLES)
    wait(lambda: o.site.link.up, 10, "the link")
    site, session = o.site, o.site.sessions.registry.sessions()[0]
    ctl, welcome = join(o.ws_url, o.tokens["instructor"], "Dr I", tmo(5))  # bounded client buffer: stops reading
    client = site.participants[welcome["participant_id"]][1]
    relayed0, sent0, dropped0 = site.frames_relayed, client.sent_frames, client.dropped_frames
    outcomes: dict[str, int] = {}
    for _ in range(CYCLES):  # the controller reads nothing meanwhile
        r = _churn_once(o.ws_url, o.tokens["observer"], tmo(5))
        outcomes[r] = outcomes.get(r, 0) + 1
    assert outcomes == {"welcome": CYCLES}, outcomes
    wait(lambda: len(site.participants) == 1, 10, "the churners to be gone")
    assert not client.closed.is_set(), f"controller closed: {client.close_reason}"
    # Now read everything that waited, up to a pong: the largest session message, and frames.
    largest = frames = 0
    ctl.send(dump_message(PingMsg(id=78, t0_ns=0)))
    while True:
        m = ctl.recv(timeout=tmo(5))
        if isinstance(m, bytes):
            frames += 1
            continue
        if '"type":"session"' in m:
            largest = max(largest, len(m))
        elif json.loads(m).get("id") == 78:
            break
    relayed = site.frames_relayed - relayed0
    sent, dropped = client.sent_frames - sent0, client.dropped_frames - dropped0
    print(
        f"\nunlimited churn, controller not reading: {outcomes}; frames relayed {relayed}, sent {sent}, replaced "
        f"{dropped}; largest session message {largest} B; control messages replaced {client.replaced_messages}"
    )
    assert 0 < largest < 4000, largest
    assert frames > 0 and sent + dropped >= relayed - 2, (frames, relayed, sent, dropped)
    assert session.controller == welcome["participant_id"]
    assert [p["id"] for p in session.public()["participants"]] == [welcome["participant_id"]]  # type: ignore[union-attr]
    ctl.close()


def test_made_up_invitations_grow_no_join_limit(
    surgery: Any, operation: Any, wait: Any, tmo: Callable[[float], float]
) -> None:
    """The per-invitation join limit is keyed by the invitation a token opens, after checking it: joins with
    made-up tokens are refused as unauthorized and leave no bucket behind (they only count against the address)."""
    o = operation(surgery(), join_burst=100)
    limits = o.site.join_limits
    for i in range(5):
        assert _churn_once(o.ws_url, f"made-up-invitation-token-{i:04d}", tmo(5)) == "unauthorized"
    assert len(limits["invitation"]) == 0 and len(limits["address"]) == 1
    assert _churn_once(o.ws_url, o.tokens["observer"], tmo(5)) == "welcome"
    assert _churn_once(o.ws_url, o.tokens["observer"], tmo(5)) == "welcome"
    assert len(limits["invitation"]) == 1
