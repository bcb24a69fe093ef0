"""The kernel's own network stack between two network namespaces, with real packet loss (needs root).

Beside the in-project proxy (:mod:`app.netlab.impairment`, which models loss as stalls), this runs a link through
the kernel so that TCP's own retransmission and congestion control act on real lost packets::

    namespace A  ──veth──  namespace B
    (a_addr)               (b_addr)

- loss: an nftables rule ``numgen random mod 10000 < N drop`` in each namespace's **input** hook, on the veth
  only, one rule per direction (a drop in the sender's *output* hook would make ``send`` fail with EPERM, a
  local error rather than a lost packet);
- bandwidth: ``tbf`` on each veth end (optional);
- segments: the veth's GSO is limited to one MTU-sized segment, so each dropped packet is one wire packet
  (not a 64 KiB TSO super-packet);
- delay and jitter: not here (this kernel has no netem); stack :class:`~app.netlab.impairment.ImpairmentProxy`
  on top for them.

The pure part (:class:`KernelLinkPlan`, :func:`setup_commands`, :func:`loss_ruleset`, :func:`teardown_commands`)
builds the command lines; :func:`kernel_link` runs them and removes the namespaces again. Hand-written here:
the namespace/veth/tc/nft commands (iproute2 and nftables do the work) and a small TCP forwarder. Entering a
namespace in-process uses ``setns(2)`` through ctypes on a thread of its own (Python 3.11 has no
``os.setns``): sockets keep the namespace they were created in, so the calling threads never change namespace.

Use from a test or a bench::

    from app.netlab.netns import kernel_link, unavailable_reason

    if (why := unavailable_reason()) is not None:
        pytest.skip(why)
    with kernel_link(loss_pct=3.0) as link:          # A and B, 3 % loss into each, removed on exit
        # a server inside A, as a process ...
        proc = link.popen("a", [sys.executable, "-m", "app.cli", "surgery-site", "--host", link.a_addr,
                                "--port", "8700"], env={**os.environ, "TELECATH_LINK_TOKEN": token})
        # ... or in-process (uvicorn: server.run(sockets=[sock])):
        sock = link.listen("a")                      # bound to link.a_addr:<ephemeral>, listening, inside A
        # reach it from this (root) namespace through B and the lossy veth:
        port = link.forward(link.a_addr, 8700)      # 127.0.0.1:port here -> B -> veth -> A
        # operation site: --surgery ws://127.0.0.1:<port> [--impair china-japan: delay/jitter on top]
        link.set_loss(to_a_pct=1.0, to_b_pct=1.0)    # change the loss live
        link.dropped()                               # {"a": packets dropped into A, "b": ... into B}
        link.tcp_stats("b")["RetransSegs"]           # the kernel's TCP counters of a namespace
        link.qdisc_stats("b")["overlimits"]          # with rate_kbit: packets tbf held back

Put the surgery site in A and dial it from the operation site through :meth:`KernelLink.forward` (which
leaves from B), so A's input loss hits the commands (up) and B's the telemetry (down). The forwarder adds one
loopback hop (bytes unchanged, in order, back-pressured); the lossy TCP connection is the one across the veth.
A process started with :meth:`KernelLink.popen` needs a moment to listen: poll it through the forwarded port
(connections refused until then are logged and closed).
:func:`unavailable_reason` says why the link cannot be made here (not root, no ``nft``/``ip``/``tc``, or a
throwaway namespace with a veth pair and an nftables table cannot be made: a container without the
capabilities or modules).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import functools
import json
import logging
import os
import secrets
import shutil
import socket
import subprocess
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from app.errors import ConfigError

__all__ = [
    "KernelLink",
    "KernelLinkPlan",
    "Side",
    "kernel_link",
    "loss_ruleset",
    "setup_commands",
    "teardown_commands",
    "unavailable_reason",
]

log = logging.getLogger(__name__)

Side = Literal["a", "b"]
Command = tuple[list[str], str | None]  # argv, text for its stdin (or None)

_NFT_TABLE = "telecath_loss"
_LOSS_SCALE = 10_000  # numgen modulus: loss in steps of 0.01 %
_CLONE_NEWNET = 0x40000000
_T = TypeVar("_T")


# ----------------------------------------------------------------------------------------- pure: the plan
@dataclass(frozen=True)
class KernelLinkPlan:
    """Names, addresses and impairments of one link; ``token`` makes the names unique on the machine.

    ``to_a_pct`` is the share of packets dropped on arrival in A (B -> A), ``to_b_pct`` into B.
    ``rate_kbit`` (None: unlimited) shapes each direction with ``tbf``."""

    token: str
    to_a_pct: float = 0.0
    to_b_pct: float = 0.0
    rate_kbit: float | None = None
    a_addr: str = "10.231.0.1"
    b_addr: str = "10.231.0.2"
    prefix_len: int = 30

    def __post_init__(self) -> None:
        if not (self.token.isalnum() and self.token.isascii() and 1 <= len(self.token) <= 8):
            raise ConfigError(f"kernel link token must be 1-8 ASCII letters/digits, got {self.token!r}")
        for name, pct in (("to_a_pct", self.to_a_pct), ("to_b_pct", self.to_b_pct)):
            _check_pct(name, pct)
        if self.rate_kbit is not None and not (8.0 <= self.rate_kbit <= 10_000_000.0):
            raise ConfigError(f"rate_kbit must be in [8, 10000000] kbit/s or None, got {self.rate_kbit!r}")

    def ns(self, side: Side) -> str:
        return f"telecath-{self.token}-{side}"

    def veth(self, side: Side) -> str:
        return f"tcv{self.token}{side}"  # at most 12 characters (the kernel allows 15)

    def addr(self, side: Side) -> str:
        return self.a_addr if side == "a" else self.b_addr


def _check_pct(name: str, pct: float) -> None:
    if not isinstance(pct, (int, float)) or not (0.0 <= float(pct) <= 100.0):
        raise ConfigError(f"{name} must be a loss in percent in [0, 100], got {pct!r}")


def loss_ruleset(plan: KernelLinkPlan, side: Side, pct: float) -> str:
    """The nft script (for ``nft -f -`` inside ``side``'s namespace) that (re)makes its loss rule.

    Drops ``pct`` % of the packets arriving on the veth, counted; traffic on the namespace's own loopback is
    untouched. Deleting and re-adding the table makes the script idempotent (it also changes loss live)."""
    _check_pct("loss", pct)
    threshold = round(float(pct) * _LOSS_SCALE / 100.0)
    # numgen's value is in [0, modulus): "< modulus" is out of nft's range, so 100 % drops everything plainly.
    pick = "" if threshold >= _LOSS_SCALE else f"numgen random mod {_LOSS_SCALE} < {threshold} "
    return (
        f"table inet {_NFT_TABLE}\n"
        f"delete table inet {_NFT_TABLE}\n"
        f"table inet {_NFT_TABLE} {{\n"
        "  chain input {\n"
        "    type filter hook input priority 0; policy accept;\n"
        f'    iifname "{plan.veth(side)}" {pick}counter drop\n'
        "  }\n"
        "}\n"
    )


def setup_commands(plan: KernelLinkPlan) -> list[Command]:
    """Command lines that make both namespaces, the veth pair, addresses, GSO limit, tbf and loss rules."""
    a, b = plan.ns("a"), plan.ns("b")
    cmds: list[Command] = [
        (["ip", "netns", "add", a], None),
        (["ip", "netns", "add", b], None),
        (f"ip link add {plan.veth('a')} netns {a} type veth peer name {plan.veth('b')} netns {b}".split(), None),
    ]
    for side in ("a", "b"):
        ns, dev = plan.ns(side), plan.veth(side)
        cmds += [
            (["ip", "-n", ns, "link", "set", "lo", "up"], None),
            (["ip", "-n", ns, "link", "set", dev, "gso_max_size", "1500", "gso_max_segs", "1"], None),
            (["ip", "-n", ns, "addr", "add", f"{plan.addr(side)}/{plan.prefix_len}", "dev", dev], None),
            (["ip", "-n", ns, "link", "set", dev, "up"], None),
        ]
        if plan.rate_kbit is not None:
            rate = f"{plan.rate_kbit:g}kbit"
            tbf = f"tc -n {ns} qdisc add dev {dev} root tbf rate {rate} burst 16kb latency 50ms"
            cmds.append((tbf.split(), None))
        pct = plan.to_a_pct if side == "a" else plan.to_b_pct
        cmds.append((["ip", "netns", "exec", ns, "nft", "-f", "-"], loss_ruleset(plan, side, pct)))
    return cmds


def teardown_commands(plan: KernelLinkPlan) -> list[Command]:
    """``ip netns del`` for both namespaces (the veth ends and rules vanish with them)."""
    return [(["ip", "netns", "del", plan.ns(side)], None) for side in ("a", "b")]


# ----------------------------------------------------------------------------------------- adapter
def unavailable_reason() -> str | None:
    """None when a kernel link can be made here, else why not (for ``pytest.skip``)."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "the kernel link needs root (network namespaces, nftables)"
    missing = [t for t in ("ip", "tc", "nft") if shutil.which(t) is None]
    if missing:
        return f"the kernel link needs {', '.join(missing)}: apt-get install -y iproute2 nftables"
    if not os.path.exists("/proc/self/ns/net"):
        return "this kernel has no network namespaces"
    return _probe()


# A throwaway namespace (gone when ``unshare``'s child exits) in which a veth pair and an nftables table are
# made: root alone is not enough in a container without CAP_SYS_ADMIN/CAP_NET_ADMIN or without the modules.
_PROBE = "ip link add tcprobe0 type veth peer name tcprobe1 && nft add table inet tcprobe"


@functools.cache
def _probe() -> str | None:
    if shutil.which("unshare") is None:
        return None  # util-linux is part of every Debian; without it, the setup itself will say what failed
    try:
        res = subprocess.run(
            ["unshare", "--net", "sh", "-c", _PROBE], capture_output=True, text=True, timeout=20, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot probe for network namespaces here: {exc}"
    if res.returncode != 0:
        detail = (res.stderr.strip().splitlines() or ["no message"])[-1]
        return (
            f"cannot make a network namespace with a veth pair and nftables here ({detail}): "
            "the kernel link needs CAP_SYS_ADMIN and CAP_NET_ADMIN (e.g. a privileged container), veth and nf_tables"
        )
    return None


def _run(cmd: Command) -> str:
    argv, stdin = cmd
    res = subprocess.run(argv, input=stdin, capture_output=True, text=True, timeout=20, check=False)
    if res.returncode != 0:
        raise ConfigError(f"kernel link: {' '.join(argv)} failed ({res.returncode}): {res.stderr.strip()}")
    return res.stdout


def _in_netns(ns: str, fn: Callable[[], _T]) -> _T:
    """Run ``fn`` on a short-lived thread that has entered namespace ``ns`` (the caller's thread stays)."""
    out: list[_T] = []
    err: list[BaseException] = []

    def target() -> None:
        try:
            _enter(ns)
            out.append(fn())
        except BaseException as exc:
            err.append(exc)

    t = threading.Thread(target=target, name=f"netns-{ns}")
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


def _enter(ns: str) -> None:
    """setns(2) the calling thread into the named network namespace (``ip netns`` keeps it in /run/netns)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{ns}", os.O_RDONLY)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"setns into {ns}: {os.strerror(e)}")
    finally:
        os.close(fd)


class _Forwarder:
    """127.0.0.1:port in this namespace -> (host, port) dialled from inside namespace ``ns``.

    Its own thread and asyncio loop; the thread enters ``ns`` first, so every socket it dials lives there,
    while its listening socket was made by the caller in the caller's namespace. Bytes pass unchanged, in
    order, with back-pressure (``drain``)."""

    def __init__(self, ns: str, host: str, port: int) -> None:
        self.ns, self.target = ns, (host, port)
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind(("127.0.0.1", 0))
        self._lsock.listen(64)
        self._lsock.setblocking(False)
        self.port = int(self._lsock.getsockname()[1])
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: list[BaseException] = []
        self._thread = threading.Thread(target=self._main, name=f"netns-forward-{ns}", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error:
            raise self._error[0]

    def _main(self) -> None:
        try:
            _enter(self.ns)
        except BaseException as exc:
            self._error.append(exc)
            self._ready.set()
            return
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        conns: set[asyncio.Task[None]] = set()

        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.current_task()
            if task is not None:
                conns.add(task)
            try:
                await self._pipe_both(reader, writer)
            except asyncio.CancelledError:
                pass  # the forwarder is stopping: close quietly (asyncio logs a cancelled connection task)
            finally:
                if task is not None:
                    conns.discard(task)

        server = await asyncio.start_server(handle, sock=self._lsock)
        self._ready.set()
        await self._stop.wait()
        server.close()
        for t in list(conns):
            t.cancel()
        if conns:
            await asyncio.wait(list(conns), timeout=2.0)
        with contextlib.suppress(Exception):
            await server.wait_closed()

    async def _pipe_both(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # created on this thread: inside self.ns
        sock.setblocking(False)
        try:
            await asyncio.get_running_loop().sock_connect(sock, self.target)
        except OSError as exc:
            log.info("netns forward: cannot reach %s:%d from %s: %s", *self.target, self.ns, exc)
            sock.close()
            c_writer.close()
            return
        s_reader, s_writer = await asyncio.open_connection(sock=sock)
        for w in (c_writer, s_writer):
            with contextlib.suppress(OSError):
                w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        async def pipe(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            with contextlib.suppress(ConnectionError, OSError):
                while data := await r.read(65536):
                    w.write(data)
                    await w.drain()
                if w.can_write_eof():
                    w.write_eof()

        tasks = [asyncio.ensure_future(pipe(c_reader, s_writer)), asyncio.ensure_future(pipe(s_reader, c_writer))]
        try:
            await asyncio.wait(tasks, return_when=asyncio.ALL_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            for w in (c_writer, s_writer):
                w.close()

    def close(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
        self._lsock.close()


class KernelLink:
    """A made link (see :func:`kernel_link`): names, addresses and ways to put servers and clients in it."""

    def __init__(self, plan: KernelLinkPlan) -> None:
        self.plan = plan
        self._procs: list[subprocess.Popen[Any]] = []
        self._forwarders: list[_Forwarder] = []

    @property
    def a_addr(self) -> str:
        return self.plan.a_addr

    @property
    def b_addr(self) -> str:
        return self.plan.b_addr

    def ns(self, side: Side) -> str:
        """The namespace's name (for ``ip netns exec NAME ...``)."""
        return self.plan.ns(side)

    def exec_argv(self, side: Side, argv: Sequence[str]) -> list[str]:
        """``argv`` prefixed to run inside ``side``'s namespace."""
        return ["ip", "netns", "exec", self.plan.ns(side), *argv]

    def popen(self, side: Side, argv: Sequence[str], **kw: Any) -> subprocess.Popen[Any]:
        """Start a process inside ``side``'s namespace (``subprocess.Popen`` arguments in ``kw``). It is
        terminated (then killed) when the link closes, before the namespaces are removed."""
        proc: subprocess.Popen[Any] = subprocess.Popen(self.exec_argv(side, argv), **kw)
        self._procs.append(proc)
        return proc

    def socket_in(self, side: Side, family: int = socket.AF_INET, kind: int = socket.SOCK_STREAM) -> socket.socket:
        """A new socket that lives in ``side``'s namespace (whatever thread then uses it)."""
        return _in_netns(self.plan.ns(side), lambda: socket.socket(family, kind))

    def listen(self, side: Side, port: int = 0, backlog: int = 64) -> socket.socket:
        """A TCP socket inside ``side``'s namespace, bound to its veth address and listening (blocking; for
        uvicorn ``Server.run(sockets=[sock])`` or ``asyncio.start_server(sock=sock)``)."""
        sock = self.socket_in(side)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.plan.addr(side), port))
            sock.listen(backlog)
        except OSError:
            sock.close()
            raise
        return sock

    def forward(self, host: str, port: int, via: Side = "b") -> int:
        """A port on 127.0.0.1 here whose connections are dialled to ``host:port`` from inside ``via``'s
        namespace: the way from this namespace into the link. Stops when the link closes."""
        fwd = _Forwarder(self.plan.ns(via), host, port)
        self._forwarders.append(fwd)
        return fwd.port

    def set_loss(self, to_a_pct: float | None = None, to_b_pct: float | None = None) -> None:
        """Change the loss into A and/or B now (None keeps it)."""
        sides: tuple[tuple[Side, float | None], ...] = (("a", to_a_pct), ("b", to_b_pct))
        for side, pct in sides:
            if pct is not None:
                _run((self.exec_argv(side, ["nft", "-f", "-"]), loss_ruleset(self.plan, side, pct)))

    def dropped(self) -> dict[str, int]:
        """Packets the loss rules have dropped so far: ``{"a": into A, "b": into B}``."""
        out: dict[str, int] = {}
        sides: tuple[Side, ...] = ("a", "b")
        for side in sides:
            text = _run((self.exec_argv(side, ["nft", "-j", "list", "table", "inet", _NFT_TABLE]), None))
            out[side] = _counter_packets(json.loads(text))
        return out

    def tcp_stats(self, side: Side) -> dict[str, int]:
        """The kernel's TCP counters in ``side``'s namespace (``/proc/net/snmp``: RetransSegs, OutSegs, ...)."""
        text = _run((self.exec_argv(side, ["cat", "/proc/net/snmp"]), None))
        return _snmp_section(text, "Tcp")

    def qdisc_stats(self, side: Side) -> dict[str, Any]:
        """The root queueing discipline on ``side``'s veth end as ``tc -s -j`` reports it: ``kind`` ("tbf"
        with a rate, else the kernel's default), ``options`` (tbf: ``rate`` in bytes/s, ``burst``), and the
        counters ``bytes``, ``packets``, ``drops``, ``overlimits`` (packets tbf held back for want of tokens)."""
        argv = ["tc", "-s", "-j", "qdisc", "show", "dev", self.plan.veth(side)]
        qdiscs = json.loads(_run((self.exec_argv(side, argv), None)) or "[]")
        root = [q for q in qdiscs if q.get("root")]
        if not root:
            raise ConfigError(f"kernel link: no root qdisc on {self.plan.veth(side)} in {self.plan.ns(side)}")
        return dict(root[0])

    def close(self) -> None:
        for fwd in self._forwarders:
            with contextlib.suppress(Exception):
                fwd.close()
        for proc in self._procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
        self._forwarders.clear()
        self._procs.clear()


def _counter_packets(doc: dict[str, Any]) -> int:
    total = 0
    for item in doc.get("nftables", []):
        for expr in item.get("rule", {}).get("expr", []):
            if "counter" in expr:
                total += int(expr["counter"]["packets"])
    return total


def _snmp_section(text: str, section: str) -> dict[str, int]:
    lines = [ln.split() for ln in text.splitlines() if ln.startswith(f"{section}:")]
    if len(lines) < 2:
        raise ConfigError(f"no {section} counters in /proc/net/snmp")
    names, values = lines[0][1:], lines[1][1:]
    return {n: int(v) for n, v in zip(names, values, strict=True)}


@contextlib.contextmanager
def kernel_link(
    loss_pct: float = 0.0,
    *,
    to_a_pct: float | None = None,
    to_b_pct: float | None = None,
    rate_kbit: float | None = None,
) -> Iterator[KernelLink]:
    """Make namespaces A and B joined by a veth pair with ``loss_pct`` % loss into each (``to_a_pct`` /
    ``to_b_pct`` override one direction) and optional ``tbf`` bandwidth; yield the :class:`KernelLink`;
    stop its processes and forwarders and delete both namespaces on exit, whatever happened.

    Raises :class:`~app.errors.ConfigError` with the reason if the link cannot be made (see
    :func:`unavailable_reason`)."""
    why = unavailable_reason()
    if why is not None:
        raise ConfigError(why)
    plan = KernelLinkPlan(
        token=secrets.token_hex(3),
        to_a_pct=loss_pct if to_a_pct is None else to_a_pct,
        to_b_pct=loss_pct if to_b_pct is None else to_b_pct,
        rate_kbit=rate_kbit,
    )
    link = KernelLink(plan)
    try:
        for cmd in setup_commands(plan):
            _run(cmd)
        yield link
    finally:
        link.close()
        for argv, _ in teardown_commands(plan):
            subprocess.run(argv, capture_output=True, timeout=20, check=False)  # absent if setup failed early
