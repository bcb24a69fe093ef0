"""The kernel link (app/netlab/netns.py): two namespaces, a veth pair, nftables loss on input, tbf.

Pure tests check the command lines; the others need root, ``ip``/``tc``/``nft`` and skip with the reason
elsewhere. Every kernel test makes its own namespaces (random names) and removes them; traffic stays inside.
"""

from __future__ import annotations

import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from app.errors import ConfigError
from app.netlab.netns import (
    KernelLink,
    KernelLinkPlan,
    kernel_link,
    loss_ruleset,
    setup_commands,
    teardown_commands,
    unavailable_reason,
)
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker
from tests.net.netns_site import surgery_site_in_a
from tests.wsutil import command, join, recv_frame

SO_RCVBUFFORCE = 33  # Linux (Python names only SO_RCVBUF): root may exceed rmem_max
WHY_NOT = unavailable_reason()
needs_kernel = pytest.mark.skipif(WHY_NOT is not None, reason=WHY_NOT or "")


def _namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


# ------------------------------------------------------------------------------------------------ pure
def test_plan_builds_namespaces_veth_tbf_and_input_loss() -> None:
    plan = KernelLinkPlan(token="ab12cd", to_a_pct=3.0, to_b_pct=1.5, rate_kbit=2000)
    cmds = [" ".join(argv) for argv, _ in setup_commands(plan)]
    assert cmds[:2] == ["ip netns add telecath-ab12cd-a", "ip netns add telecath-ab12cd-b"]
    veth = "ip link add tcvab12cda netns telecath-ab12cd-a type veth peer name tcvab12cdb netns telecath-ab12cd-b"
    assert veth in cmds
    assert all(len(plan.veth(s)) <= 15 for s in ("a", "b"))  # the kernel's limit on interface names
    assert "ip -n telecath-ab12cd-a addr add 10.231.0.1/30 dev tcvab12cda" in cmds
    assert "ip -n telecath-ab12cd-b link set tcvab12cdb gso_max_size 1500 gso_max_segs 1" in cmds
    assert "tc -n telecath-ab12cd-b qdisc add dev tcvab12cdb root tbf rate 2000kbit burst 16kb latency 50ms" in cmds
    nft = [(argv, stdin) for argv, stdin in setup_commands(plan) if "nft" in argv]
    assert [argv[3] for argv, _ in nft] == ["telecath-ab12cd-a", "telecath-ab12cd-b"]  # one rule per direction
    script_a = nft[0][1] or ""
    assert "hook input" in script_a and "output" not in script_a  # loss on arrival, never EPERM at the sender
    assert 'iifname "tcvab12cda" numgen random mod 10000 < 300 counter drop' in script_a
    assert "mod 10000 < 150 counter drop" in (nft[1][1] or "")
    assert [" ".join(a) for a, _ in teardown_commands(plan)] == [
        "ip netns del telecath-ab12cd-a",
        "ip netns del telecath-ab12cd-b",
    ]


def test_no_tbf_without_a_rate_and_loss_rounds_to_hundredths() -> None:
    plan = KernelLinkPlan(token="x1")
    assert not any(argv[0] == "tc" for argv, _ in setup_commands(plan))
    assert "< 1 counter" in loss_ruleset(plan, "a", 0.01) and "< 0 counter" in loss_ruleset(plan, "a", 0.0)
    assert '"tcvx1a" counter drop' in loss_ruleset(plan, "a", 100.0)  # nft refuses "< 10000" (out of range)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"token": "ab-12"}, "token"),
        ({"token": "toolongtoken"}, "token"),
        ({"token": "ok", "to_a_pct": 101.0}, "to_a_pct"),
        ({"token": "ok", "to_b_pct": -1.0}, "to_b_pct"),
        ({"token": "ok", "to_b_pct": float("nan")}, "to_b_pct"),
        ({"token": "ok", "rate_kbit": 0.0}, "rate_kbit"),
    ],
)
def test_impossible_plans_are_refused_by_name(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        KernelLinkPlan(**kw)


# ------------------------------------------------------------------------------------------------ kernel
@pytest.fixture
def link3() -> Iterator[KernelLink]:
    with kernel_link(loss_pct=3.0) as link:
        assert {link.ns("a"), link.ns("b")} <= _namespaces()
        yield link
    # removed again (only ours: other engineers' and benches' namespaces may come and go meanwhile)
    assert not {link.ns("a"), link.ns("b")} & _namespaces()


@needs_kernel
def test_input_rule_loses_datagrams_and_counts_them(tmo: Callable[[float], float]) -> None:
    with kernel_link(to_a_pct=10.0, to_b_pct=0.0) as link:
        rx = link.socket_in("a", kind=socket.SOCK_DGRAM)
        rx.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 8 * 1024 * 1024)  # room for all of them
        rx.bind((link.a_addr, 0))
        tx = link.socket_in("b", kind=socket.SOCK_DGRAM)
        n = 1000
        for i in range(n):
            tx.sendto(struct.pack("!I", i), rx.getsockname())  # no EPERM: the drop is on the receiver's input
        got: list[int] = []
        rx.settimeout(0.05)
        deadline = time.monotonic() + tmo(10)
        while len(got) + link.dropped()["a"] < n and time.monotonic() < deadline:
            try:
                while True:
                    got.append(struct.unpack("!I", rx.recv(16))[0])
            except TimeoutError:
                pass
        dropped = link.dropped()
        rx.close()
        tx.close()
    assert len(got) + dropped["a"] == n, (len(got), dropped)  # every datagram either arrived or was dropped
    assert dropped["b"] == 0
    assert 40 <= dropped["a"] <= 160, dropped  # 10 % of 1,000 (binomial sd 9.5)
    assert got == sorted(got)


@needs_kernel
def test_tcp_stream_survives_3pct_loss_in_order(link3: KernelLink, tmo: Callable[[float], float]) -> None:
    """Numbered frames both ways over 3 % loss into each namespace: all arrive, in order, and the kernel's
    TCP retransmitted in both namespaces (the loss was real, recovered by TCP, not by us)."""
    n, size = 3000, 1000
    srv = link3.listen("a")

    def send_all(conn: socket.socket) -> None:
        for i in range(n):
            conn.sendall(struct.pack("!I", i) + bytes(size - 4))

    def read_all(conn: socket.socket, into: list[int]) -> None:
        reader = conn.makefile("rb")
        for _ in range(n):
            into.append(struct.unpack("!I", reader.read(size)[:4])[0])

    got_up: list[int] = []

    def server() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.settimeout(tmo(60))
            sender = threading.Thread(target=send_all, args=(conn,))
            sender.start()
            read_all(conn, got_up)
            sender.join(tmo(60))

    t = threading.Thread(target=server)
    t.start()
    port = link3.forward(link3.a_addr, srv.getsockname()[1])
    got_down: list[int] = []
    with socket.create_connection(("127.0.0.1", port), timeout=tmo(60)) as c:
        sender = threading.Thread(target=send_all, args=(c,))
        sender.start()
        read_all(c, got_down)
        sender.join(tmo(60))
    t.join(tmo(60))
    srv.close()
    assert got_down == list(range(n)) and got_up == list(range(n))
    dropped = link3.dropped()
    assert dropped["a"] > 0 and dropped["b"] > 0, dropped
    assert link3.tcp_stats("a")["RetransSegs"] > 0 and link3.tcp_stats("b")["RetransSegs"] > 0


@needs_kernel
@pytest.mark.slow
def test_site_link_over_kernel_loss(
    link3: KernelLink,
    operation: Callable[..., Any],
    link_token: str,
    tmo: Callable[[float], float],
    wait: Callable[..., Any],
) -> None:
    """The surgery site in namespace A, the operation site dialling it through B over 3 % loss each way: the
    link comes up, telemetry frames arrive in order and every command sent arrives and is applied."""
    settings = SurgerySettings(
        link_token=link_token, port=0, watchdog_ms=5000, hold_limit_ms=60_000, start_armed=True, coast_budget_mm=100.0
    )
    world = SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
    app = create_surgery_app(settings, world, make_tracker(settings, world))
    with surgery_site_in_a(link3, app, operation, wait, tmo) as dial:
        o = dial()
        wait(lambda: o.site.link.up and o.site.latest_chart() is not None, 15, "the link through the namespaces")
        gate = app.state.site.gate
        # Every state the link passes through, so that a drop (which drops the commands in flight, by design)
        # is named in the failure rather than seen as "commands missing".
        states: list[str] = []
        on_state = o.site.link.on_state

        def record(st: Any) -> None:
            states.append(f"{st.state}: {st.detail}")
            on_state(st)

        o.site.link.on_state = record
        c, _ = join(o.ws_url, o.tokens["instructor"], "trainee", tmo(10))
        with c:
            frames = [recv_frame(c, tmo(10), skip_images=True).frame_id]
            sent = 0
            # Drive until both directions have lost packets and both kernels have retransmitted (at 3 % that takes
            # a few hundred packets; B mostly sends ACKs, whose loss a later ACK covers, so its first retransmit
            # may come later than its first loss)
            deadline = time.monotonic() + tmo(60)
            retrans = {"a": 0, "b": 0}
            while True:
                d = link3.dropped()
                if d["a"] >= 3 and d["b"] >= 3 and sent >= 100 and sent % 10 == 0:
                    retrans = {side: link3.tcp_stats(side)["RetransSegs"] for side in ("a", "b")}
                    if retrans["a"] > 0 and retrans["b"] > 0:
                        break
                if time.monotonic() > deadline:
                    break
                sent += 1
                c.send(command(sent, 2.0))
                frames.append(recv_frame(c, tmo(10), skip_images=True).frame_id)
            assert d["a"] >= 3 and d["b"] >= 3, f"too few packets lost in 60 s: {d}"
            assert retrans["a"] > 0 and retrans["b"] > 0, f"no retransmission on a side in 60 s: {retrans}, {d}"
            assert not states, f"the link went down while driving over 3 % loss: {states}"
            wait(lambda: gate.commands + gate.refused >= sent, 15, f"all {sent} commands at the surgery site")
        assert gate.commands == sent and gate.refused == 0, (gate.commands, gate.refused, sent, states)
        assert frames == sorted(set(frames)), "telemetry frames out of order or repeated"


@needs_kernel
def test_namespaces_removed_after_an_error_and_loss_changes_live() -> None:
    names: list[str] = []
    with pytest.raises(RuntimeError, match="boom"), kernel_link(loss_pct=0.0) as link:
        names = [link.ns("a"), link.ns("b")]
        link.set_loss(to_a_pct=100.0)
        rx = link.socket_in("a", kind=socket.SOCK_DGRAM)
        rx.bind((link.a_addr, 0))
        tx = link.socket_in("b", kind=socket.SOCK_DGRAM)
        for _ in range(20):
            tx.sendto(b"x", rx.getsockname())
        assert link.dropped()["a"] == 20
        rx.close()
        tx.close()
        raise RuntimeError("boom")
    assert names and not set(names) & _namespaces()


@needs_kernel
def test_tbf_shapes_each_direction_and_every_byte_arrives(tmo: Callable[[float], float]) -> None:
    """With ``rate_kbit`` each veth end has a tbf root qdisc at that rate; 300 kB sent at once (far above its
    16 kB burst) are held back by it (overlimits counted) and still all arrive. Without a rate: no tbf."""
    with kernel_link(rate_kbit=800) as link:
        for side in ("a", "b"):
            q = link.qdisc_stats(side)
            assert q["kind"] == "tbf" and q["options"]["rate"] == 100_000, q  # 800 kbit/s = 100,000 B/s
        srv = link.listen("a")
        got: list[int] = []

        def server() -> None:
            conn, _ = srv.accept()
            with conn:
                conn.settimeout(tmo(30))
                n = 0
                while chunk := conn.recv(65536):
                    n += len(chunk)
                got.append(n)

        t = threading.Thread(target=server)
        t.start()
        with link.socket_in("b") as c:
            c.settimeout(tmo(30))
            c.connect((link.a_addr, srv.getsockname()[1]))
            c.sendall(bytes(300_000))
        t.join(tmo(30))
        srv.close()
        sent = link.qdisc_stats("b")
    assert got == [300_000]
    assert sent["overlimits"] > 0 and sent["bytes"] >= 300_000, sent
    with kernel_link() as plain:
        assert plain.qdisc_stats("b")["kind"] != "tbf"


@needs_kernel
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs util-linux's setpriv to drop a capability")
def test_root_without_the_capability_gets_a_reason_not_a_failure() -> None:
    """Root in a container without CAP_SYS_ADMIN cannot make namespaces: the kernel tests then skip with the
    reason (a throwaway namespace is probed) instead of failing in the middle of the setup."""
    code = "from app.netlab.netns import unavailable_reason; print(unavailable_reason())"
    res = subprocess.run(
        ["setpriv", "--bounding-set", "-sys_admin", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    why = res.stdout.strip()
    assert "Operation not permitted" in why and "CAP_SYS_ADMIN" in why, why
    assert unavailable_reason() is None  # with the capability, here, the link can be made
