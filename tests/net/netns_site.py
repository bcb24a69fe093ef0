"""A surgery site served inside a kernel link's namespace A, dialled from here through namespace B
(app/netlab/netns.py); shared by the kernel-link tests of tests/net."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import Any

from app.netlab.netns import KernelLink
from app.serving import QuietServer, make_config


@contextlib.contextmanager
def surgery_site_in_a(
    klink: KernelLink, app: Any, operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> Iterator[Callable[..., Any]]:
    """Serve ``app`` on a socket in namespace A and yield ``dial(**kw)``: an operation site (the ``operation``
    fixture, ``kw`` passed on) linked to it through B. On exit the operation sites stop first, while their link's
    peer still answers (stopped after the surgery site, a link kept redialling through the forwarder and its
    shutdown outlasted the fixture's wait), then the surgery site."""
    sock = klink.listen("a")
    server = QuietServer(make_config(app, klink.a_addr, sock.getsockname()[1]))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    dialled: list[Any] = []

    def dial(**kw: Any) -> Any:
        port = klink.forward(klink.a_addr, sock.getsockname()[1])
        dialled.append(operation(f"ws://127.0.0.1:{port}", **kw))
        return dialled[-1]

    try:
        wait(lambda: server.started, 10, "the surgery site in namespace A")
        yield dial
    finally:
        for o in dialled:
            o.stop()
        server.should_exit = True
        thread.join(tmo(10))
        sock.close()
