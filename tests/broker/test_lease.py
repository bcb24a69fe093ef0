"""The control lease's pure core (app/broker/lease.py) against a model of a compare-and-set KV key.

Hypothesis drives several operation sites, a surgery site and time through random interleavings of reads,
writes, hand-offs, commands and silence; the properties are the issue's rules: exactly one holder, commands
admitted only for the holding the surgery site last read, and every end of a holding reported (stop and disarm)
before anything of the next one is admitted.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.broker.lease import Lease, LeaseGate, LeaseView, Write, offer, plan, release
from app.errors import ProtocolError

TTL_MS = 300
MS = 1_000_000


@dataclass
class Key:
    """A JetStream KV key as far as the lease uses it: a value and a revision, written by compare-and-set."""

    value: Lease | None = None
    revision: int = 0
    history: list[Lease | None] = field(default_factory=list)

    def cas(self, w: Write, counter: itertools.count) -> bool:
        if w.last != self.revision:
            return False
        self.value, self.revision = w.value, next(counter)
        self.history.append(w.value)
        return True


def test_lease_value_round_trips_and_bad_values_say_what_is_wrong() -> None:
    lease = Lease("milan", "abc", 500, offer_to="lyon")
    assert Lease.decode(lease.encode()) == lease
    for bad in (b"{", b"{}", b'{"holder":"","lease_id":"x","ttl_ms":500}', b'{"holder":"a","lease_id":"x","ttl_ms":5}'):
        with pytest.raises(ProtocolError) as err:
            Lease.decode(bad)
        assert err.value.code == "bad_lease"


def test_two_sites_taking_a_free_rig_at_once_one_wins() -> None:
    counter, key = itertools.count(1), Key()
    views = {s: LeaseView() for s in ("a", "b")}
    ids = iter(f"id{i}" for i in range(10))
    for v in views.values():
        v.observe(key.value, key.revision, 0)
    writes = {
        s: plan(v, s, 0, want=True, accept=False, ttl_ms=TTL_MS, new_id=lambda: next(ids)) for s, v in views.items()
    }
    assert all(w is not None and w.kind == "create" for w in writes.values())
    won = [s for s, w in writes.items() if w is not None and key.cas(w, counter)]
    assert won == ["a"] and key.value is not None and key.value.holder == "a"


def test_gate_hand_off_ends_the_old_holding_first_and_refuses_its_commands() -> None:
    gate = LeaseGate()
    a, b = Lease("a", "ida", TTL_MS), Lease("b", "idb", TTL_MS)
    assert gate.observe(a, 1, 0) == [] and gate.admits("ida", 0)
    assert gate.observe(Lease("a", "ida", TTL_MS, offer_to="b"), 2, 10 * MS) == []  # an offer is not an end
    assert gate.admits("ida", 10 * MS) and not gate.admits("idb", 10 * MS)
    ends = gate.observe(b, 3, 20 * MS)
    assert [e.lease.lease_id for e in ends] == ["ida"] and "handed from a to b" in ends[0].reason
    assert gate.admits("idb", 20 * MS) and not gate.admits("ida", 20 * MS)


def test_gate_lapse_is_reported_once_and_a_renewal_after_it_is_a_reconnect() -> None:
    gate = LeaseGate()
    a = Lease("a", "ida", TTL_MS)
    gate.observe(a, 1, 0)
    assert gate.tick(TTL_MS * MS) == []  # exactly TTL: not lapsed yet ("unchanged for longer than")
    ends = gate.tick(TTL_MS * MS + 1)
    assert len(ends) == 1 and "lapsed" in ends[0].reason
    assert gate.tick(10 * TTL_MS * MS) == [] and not gate.admits("ida", 10 * TTL_MS * MS)
    assert gate.observe(a, 2, 11 * TTL_MS * MS) == [] and gate.admits("ida", 11 * TTL_MS * MS)
    assert gate.ends == 1


def test_offer_and_release_only_by_the_holder() -> None:
    v = LeaseView()
    v.observe(Lease("a", "ida", TTL_MS), 4, 0)
    assert offer(v, "a", "b").value == Lease("a", "ida", TTL_MS, offer_to="b")
    assert release(v, "a").value is None and release(v, "a").last == 4
    for bad in (lambda: offer(v, "b", "c"), lambda: offer(v, "a", "a"), lambda: release(v, "b")):
        with pytest.raises(ValueError):
            bad()


SITES = ("a", "b", "c")
step = st.one_of(
    st.tuples(st.just("wait"), st.integers(1, 2 * TTL_MS)),
    st.tuples(st.just("site"), st.sampled_from(SITES)),  # read the key, then write what plan() says
    st.tuples(st.just("surgery"), st.just("")),  # the surgery site reads the key
    st.tuples(st.just("command"), st.sampled_from(SITES)),  # a site sends a command with the lease it believes
    st.tuples(st.just("offer"), st.sampled_from(list(itertools.permutations(SITES, 2)))),
    st.tuples(st.just("release"), st.sampled_from(SITES)),
)


@given(st.lists(step, max_size=80), st.sets(st.sampled_from(SITES)), st.sets(st.sampled_from(SITES)))
def test_random_interleavings_keep_one_holder_and_stop_between_holdings(
    steps: list[tuple[str, object]], wanting: set[str], accepting: set[str]
) -> None:
    counter, key, now = itertools.count(1), Key(), 0
    ids = (f"id{i}" for i in itertools.count())
    views = {s: LeaseView() for s in SITES}
    mine: dict[str, str] = {}  # the lease id each site believes it holds
    gate = LeaseGate()
    log: list[tuple[str, str]] = []  # ("admit", lease id) / ("end", lease id), in order

    def surgery_read() -> None:
        log.extend(("end", e.lease.lease_id) for e in gate.observe(key.value, key.revision, now))

    for kind, arg in steps:
        log.extend(("end", e.lease.lease_id) for e in gate.tick(now))
        if kind == "wait":
            now += int(arg) * MS  # type: ignore[call-overload]
        elif kind == "surgery":
            surgery_read()
        elif kind == "site":
            s = str(arg)
            views[s].observe(key.value, key.revision, now)
            w = plan(
                views[s], s, now, want=s in wanting, accept=s in accepting, ttl_ms=TTL_MS, new_id=lambda: next(ids)
            )
            if w is not None and key.cas(w, counter):
                assert w.value is not None
                mine[s] = w.value.lease_id
                views[s].observe(key.value, key.revision, now)
        elif kind == "command":
            s = str(arg)
            if s in mine and gate.admits(mine[s], now):
                log.append(("admit", mine[s]))
                # Only the holding the surgery site last read is admitted, and it names the sender.
                assert gate.active is not None and gate.active.holder == s and gate.active.lease_id == mine[s]
        else:
            pair = arg if kind == "offer" else (arg, "")
            s, to = str(pair[0]), str(pair[1])  # type: ignore[index]
            views[s].observe(key.value, key.revision, now)
            try:
                w = offer(views[s], s, to) if kind == "offer" else release(views[s], s)
            except ValueError:
                assert key.value is None or key.value.holder != s
                continue
            key.cas(w, counter)
    # Exactly one holder at a time: every value written names one site; a take or accept starts a new lease id.
    holders = [v.holder for v in key.history if v is not None]
    assert all(h in SITES for h in holders)
    # Between commands admitted for two different holdings, the first holding's end was reported.
    last_admitted: str | None = None
    ended: set[str] = set()
    for what, lease_id in log:
        if what == "end":
            ended.add(lease_id)
        elif last_admitted is not None and lease_id != last_admitted:
            assert last_admitted in ended, f"{lease_id} admitted while {last_admitted} was not ended: {log}"
            last_admitted = lease_id
        else:
            last_admitted = lease_id
    assert gate.ends == sum(1 for what, _ in log if what == "end")  # every end reported was logged once
