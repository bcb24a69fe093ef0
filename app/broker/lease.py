"""The control lease of a rig (pure, no I/O): exactly one operation site holds the rig at a time.

The lease is one value in a JetStream KV bucket (:data:`app.broker.subjects.LEASE_BUCKET`, key = rig), written
only by revision-checked compare-and-set (``create`` when absent, ``update(last=revision)`` otherwise), so of two
sites that try at once exactly one succeeds. The value names the ``holder`` site, a fresh random ``lease_id``
for each holding (commands carry it in the ``Telecath-Lease`` header), the ``ttl_ms`` and, during a hand-off,
``offer_to``: the site the holder offered the rig to, which takes it over when its instructor accepts.

No party compares clocks with another: each one judges a lease by **its own clock** from the moment it first
saw the current revision (:class:`LeaseView`). A holding lapses when its revision has not changed for
``ttl_ms``; the holder renews (re-writes it, a new revision) every third of that. Who acts on what:

- the surgery site (:class:`LeaseGate`) admits commands carrying the lease it last read, while that has not
  lapsed; whenever an admitted holding ends (lapsed, released, handed to another site) it reports the end once,
  and the surgery site stops and disarms *before* it admits anything of the next holding;
- an operation site (:func:`plan`) renews its own holding, takes a free or lapsed one when it wants the rig,
  and accepts one offered to it.

Hand-written: the rules are this project's; the compare-and-set itself is JetStream's.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

from app.errors import ProtocolError, SafetyError

__all__ = [
    "Change",
    "Lease",
    "LeaseEnd",
    "LeaseGate",
    "LeaseView",
    "NotLeaseHolder",
    "Seen",
    "Write",
    "offer",
    "plan",
    "release",
]

MIN_TTL_MS, MAX_TTL_MS = 100, 600_000


class NotLeaseHolder(SafetyError):
    """A command, arm or feedback mode from a site that does not hold the rig (stops are always taken)."""

    code = "not_lease_holder"


@dataclass(frozen=True, slots=True)
class Lease:
    """One holding of a rig: ``holder`` site, its ``lease_id``, ``ttl_ms``, and a pending hand-off ``offer_to``."""

    holder: str
    lease_id: str
    ttl_ms: int
    offer_to: str = ""

    def encode(self) -> bytes:
        return json.dumps(
            {"holder": self.holder, "lease_id": self.lease_id, "ttl_ms": self.ttl_ms, "offer_to": self.offer_to},
            separators=(",", ":"),
        ).encode()

    @classmethod
    def decode(cls, data: bytes) -> Lease:
        """The lease in a KV value; :class:`ProtocolError` saying what is wrong when it is not one."""
        try:
            d = json.loads(data)
            lease = cls(str(d["holder"]), str(d["lease_id"]), int(d["ttl_ms"]), str(d.get("offer_to", "")))
        except (ValueError, KeyError, TypeError) as exc:
            raise ProtocolError(f"not a telecath lease value ({type(exc).__name__}: {exc})", "bad_lease") from exc
        if not (lease.holder and lease.lease_id and MIN_TTL_MS <= lease.ttl_ms <= MAX_TTL_MS):
            raise ProtocolError(f"lease value out of range: {lease}", "bad_lease")
        return lease


@dataclass(frozen=True, slots=True)
class Seen:
    """What one party last read: the lease (None: no key, or deleted), its KV revision, when it first saw it."""

    lease: Lease | None
    revision: int
    since_ns: int


ChangeKind = Literal["taken", "renewed", "offered", "handed", "released"]


@dataclass(frozen=True, slots=True)
class Change:
    kind: ChangeKind
    before: Lease | None
    after: Lease | None


class LeaseView:
    """One party's knowledge of a rig's lease, from its own reads and its own clock."""

    def __init__(self) -> None:
        self.seen: Seen | None = None

    def observe(self, lease: Lease | None, revision: int, now_ns: int) -> Change | None:
        """A read of the KV key (revision 0: no key). Returns what changed since the last read, or None when the
        revision is the one already seen (its age keeps counting from when it was first seen)."""
        old = self.seen
        if old is not None and old.revision == revision:
            return None
        was = None if old is None or self._lapsed(old, now_ns) else old.lease
        self.seen = Seen(lease, revision, now_ns)
        if lease is None:
            return Change("released", was, None) if was is not None else None
        if was is None:
            return Change("taken", None, lease)
        if was.lease_id != lease.lease_id:
            return Change("handed", was, lease)
        if was.offer_to != lease.offer_to:
            return Change("offered", was, lease)
        return Change("renewed", was, lease)

    @staticmethod
    def _lapsed(seen: Seen, now_ns: int) -> bool:
        return seen.lease is None or now_ns - seen.since_ns > seen.lease.ttl_ms * 1_000_000

    def lapsed(self, now_ns: int) -> bool:
        """No current holding: never read, no key, or its revision unchanged for longer than its TTL."""
        return self.seen is None or self._lapsed(self.seen, now_ns)

    def current(self, now_ns: int) -> Lease | None:
        """The holding that has not lapsed, by this party's clock, or None."""
        return None if self.seen is None or self.lapsed(now_ns) else self.seen.lease


@dataclass(frozen=True, slots=True)
class LeaseEnd:
    """An admitted holding ended: the surgery site stops and disarms (a link drop) before admitting another."""

    lease: Lease
    reason: str


class LeaseGate:
    """The surgery site's side: which lease its commands must carry, and when a holding ended.

    Every end of an admitted holding (lapsed, released, handed over) is reported exactly once, by
    :meth:`observe` or :meth:`tick`, before :meth:`admits` can accept anything of another holding."""

    def __init__(self) -> None:
        self.view = LeaseView()
        self.active: Lease | None = None  # the holding commands are admitted for
        self.ends = 0

    def observe(self, lease: Lease | None, revision: int, now_ns: int) -> list[LeaseEnd]:
        """A read of the lease key; the ended holdings (at most one) to act on, in order."""
        ends = self.tick(now_ns)
        self.view.observe(lease, revision, now_ns)
        current = self.view.current(now_ns)
        if self.active is not None and (current is None or current.lease_id != self.active.lease_id):
            if current is None:
                reason = f"the control lease of {self.active.holder} was released"
            else:
                reason = f"the rig was handed from {self.active.holder} to {current.holder}"
            ends.append(self._end(reason))
        if current is not None:
            self.active = current
        return ends

    def tick(self, now_ns: int) -> list[LeaseEnd]:
        """The admitted holding lapsed (not renewed within its TTL, by this site's clock)?"""
        if self.active is not None and self.view.lapsed(now_ns):
            return [
                self._end(
                    f"the control lease of {self.active.holder} lapsed (not renewed within "
                    f"{self.active.ttl_ms} ms: site or broker unreachable)"
                )
            ]
        return []

    def lose(self, reason: str) -> list[LeaseEnd]:
        """This site lost its view of the lease (its broker connection dropped): the admitted holding ends now."""
        return [self._end(reason)] if self.active is not None else []

    def _end(self, reason: str) -> LeaseEnd:
        assert self.active is not None
        end = LeaseEnd(self.active, reason)
        self.active = None
        self.ends += 1
        return end

    def admits(self, lease_id: str, now_ns: int) -> bool:
        """Does a command carrying ``lease_id`` act for the current holding? (Call :meth:`tick` first.)"""
        return (
            self.active is not None
            and bool(lease_id)
            and lease_id == self.active.lease_id
            and not (self.view.lapsed(now_ns))
        )


WriteKind = Literal["create", "renew", "take", "accept", "offer", "release"]


@dataclass(frozen=True, slots=True)
class Write:
    """A compare-and-set to make: put ``value`` (None: delete) if the key's revision is still ``last``
    (0: the key must not exist)."""

    kind: WriteKind
    value: Lease | None
    last: int


def plan(
    view: LeaseView, me: str, now_ns: int, *, want: bool, accept: bool, ttl_ms: int, new_id: Callable[[], str]
) -> Write | None:
    """What operation site ``me`` writes next, from what it last read: renew its own holding; accept one offered
    to it (``accept``: its instructor said yes); take a free or lapsed one (``want``). None: nothing to write."""
    seen = view.seen
    if seen is None:
        return None  # read first
    lease = seen.lease
    if lease is None:
        return Write("create", Lease(me, new_id(), ttl_ms), seen.revision) if want else None
    if lease.holder == me:
        return Write("renew", lease, seen.revision)
    if accept and lease.offer_to == me:
        return Write("accept", Lease(me, new_id(), ttl_ms), seen.revision)
    if want and view.lapsed(now_ns):
        return Write("take", Lease(me, new_id(), ttl_ms), seen.revision)
    return None


def offer(view: LeaseView, me: str, to: str) -> Write:
    """The holder ``me`` offers the rig to site ``to`` (``""`` withdraws the offer). ValueError if ``me`` does
    not hold it as last read."""
    seen = view.seen
    if seen is None or seen.lease is None or seen.lease.holder != me:
        raise ValueError(f"{me} does not hold the rig; only the holder can hand it over")
    if to == me:
        raise ValueError("a site cannot hand the rig to itself")
    return Write("offer", replace(seen.lease, offer_to=to), seen.revision)


def release(view: LeaseView, me: str) -> Write:
    """The holder ``me`` gives the rig up (the surgery site stops and disarms). ValueError if it does not hold it."""
    seen = view.seen
    if seen is None or seen.lease is None or seen.lease.holder != me:
        raise ValueError(f"{me} does not hold the rig")
    return Write("release", None, seen.revision)
