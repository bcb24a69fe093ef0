"""Running the sites' ASGI apps with uvicorn: one worker, per-message deflate off (binary
telemetry does not compress; deflate would cost CPU and delay), loopback default.

:class:`QuietServer` leaves signal handling to its caller, so the demo can run two servers in one loop and stop
both on one Ctrl-C, and tests can run servers in threads.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import socket
import struct
import sys
from collections.abc import AsyncIterator, Callable, Generator
from pathlib import Path
from typing import Any

import uvicorn
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from app.errors import ConfigError
from app.log_hygiene import install_log_hygiene

__all__ = [
    "GIL_SWITCH_INTERVAL_S",
    "TRANSPORT_EXTENSION",
    "QuietServer",
    "TransportWebSocketProtocol",
    "add_tls_arguments",
    "api_docs_options",
    "bound_port",
    "bounded_send_queue",
    "make_config",
    "serve_forever",
    "site_lifespan",
    "tune_for_latency",
]

# Each site runs several threads in one process (the surgery site's capture thread and loop; the operation
# site's loop, viser's loop and the scene worker). With CPython's default 5 ms GIL switch interval a thread
# waiting for the GIL waits up to 5 ms per hand-over. Measured with 1 ms instead: the 3D update's p99 at 50
# fly-through viewers fell from 28.6 to 16.8-19.1 ms (bench/scene.py).
GIL_SWITCH_INTERVAL_S = 0.001

#: The ASGI scope extension under which :class:`TransportWebSocketProtocol` hands an endpoint its connection's
#: asyncio transport (see :func:`bounded_send_queue`).
TRANSPORT_EXTENSION = "telecath.transport"
#: Linux ``SIOCOUTQNSD``: the bytes of a TCP socket's send queue not yet sent (not counting those sent and
#: waiting for their acknowledgement). Python's socket module does not name it.
SIOCOUTQNSD = 0x894B


class TransportWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's default WebSocket protocol (``ws="auto"`` picks it: websockets' sans-I/O core) that also puts the
    connection's asyncio transport in the ASGI scope, ``scope["extensions"][TRANSPORT_EXTENSION]``, so that an
    endpoint can bound and read its socket's send queue (:func:`bounded_send_queue`). Nothing else changes."""

    def handle_connect(self, event: Any) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)
        if scope is not None and self.response.status_code == 101:
            scope["extensions"][TRANSPORT_EXTENSION] = self.transport


def bounded_send_queue(scope: Any, notsent_lowat: int) -> Callable[[], int] | None:
    """Bound the kernel's queue of a WebSocket served through :func:`make_config` and return how to read what it
    has not yet put on the network; ``None`` when the server did not hand over its transport.

    Sets ``TCP_NOTSENT_LOWAT`` to ``notsent_lowat`` bytes on the socket: the kernel then takes more only while
    fewer than that wait unsent (without it, the send buffer grows to ``tcp_wmem``'s maximum, 4 MiB here, 16 s at
    2 Mbit/s), so further bytes stay in the transport's buffer, where the application sees them. The function
    returned gives the transport's buffered bytes plus the kernel's unsent ones (``SIOCOUTQNSD``): what a new
    message would wait behind before it leaves this machine."""
    transport: Any = (scope.get("extensions") or {}).get(TRANSPORT_EXTENSION)
    if transport is None or not hasattr(transport, "get_write_buffer_size"):  # asyncio's or uvloop's transport
        return None
    sock = transport.get_extra_info("socket")
    fd = sock.fileno() if sock is not None else -1
    if fd >= 0:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, notsent_lowat)
        except (OSError, AttributeError, ValueError, OverflowError):  # not TCP, or not Linux: the transport's
            fd = -1  # buffer alone still counts
    zero = bytes(4)

    def unsent() -> int:
        n = int(transport.get_write_buffer_size())
        if fd >= 0 and not transport.is_closing():
            with contextlib.suppress(OSError):
                n += int(struct.unpack("i", fcntl.ioctl(fd, SIOCOUTQNSD, zero))[0])
        return n

    return unsent


def tune_for_latency() -> None:
    """Set the process's GIL switch interval for latency (see :data:`GIL_SWITCH_INTERVAL_S`). Each site calls
    it when it starts; it only ever lowers the interval."""
    if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def make_config(
    app: Any,
    host: str,
    port: int,
    log_level: str = "warning",
    tls_cert: str | None = None,
    tls_key: str | None = None,
) -> uvicorn.Config:
    """uvicorn settings for a telecath site (one worker; no deflate on telemetry). With ``tls_cert`` and
    ``tls_key`` (PEM files) it serves https:// and wss:// (docs/security.md, "TLS")."""
    if bool(tls_cert) != bool(tls_key):
        raise ConfigError("TLS needs both --tls-cert and --tls-key (PEM files)")
    for f in (tls_cert, tls_key):
        if f and not Path(f).is_file():
            raise ConfigError(f"TLS file {f} does not exist")
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        lifespan="on",
        ws=TransportWebSocketProtocol,
        ws_per_message_deflate=False,
        ws_max_size=2**21,
        access_log=False,
        timeout_graceful_shutdown=2,
        ssl_certfile=tls_cert,
        ssl_keyfile=tls_key,
    )


class QuietServer(uvicorn.Server):
    """A uvicorn server that does not install signal handlers; stop it with ``should_exit = True``."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


def bound_port(server: uvicorn.Server) -> int:
    """The TCP port a started server listens on (resolves port 0)."""
    for s in server.servers:
        for sock in s.sockets:
            return int(sock.getsockname()[1])
    raise RuntimeError("the server is not listening yet")


def site_lifespan(site: Any) -> Callable[[Any], contextlib.AbstractAsyncContextManager[None]]:
    """A FastAPI lifespan that starts ``site`` (``await site.start()``) and always stops it. Building it installs
    the log hygiene (:mod:`app.log_hygiene`: query strings redacted, control characters escaped) for the
    process, so both sites have it whoever serves them."""
    install_log_hygiene()

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        await site.start()
        try:
            yield
        finally:
            await site.stop()

    return lifespan


def api_docs_options(enabled: bool) -> dict[str, Any]:
    """FastAPI's keyword arguments for its API docs: ``/docs``, ``/redoc`` and ``/openapi.json`` are served only
    when a site is started with ``--api-docs`` (they list every endpoint to whoever asks)."""
    return {} if enabled else {"docs_url": None, "redoc_url": None, "openapi_url": None}


def add_tls_arguments(p: argparse.ArgumentParser, scheme: str) -> None:
    """``--tls-cert`` / ``--tls-key`` for a site's command (docs/security.md, "TLS")."""
    p.add_argument(
        "--tls-cert", default=None, help=f"serve {scheme} with this PEM certificate (with --tls-key; default: no TLS)"
    )
    p.add_argument("--tls-key", default=None, help="PEM private key for --tls-cert (default: none)")


def serve_forever(app: Any, host: str, port: int, args: argparse.Namespace) -> int:
    """Run one site with uvicorn until Ctrl-C, with TLS when the flags ask for it."""
    uvicorn.Server(make_config(app, host, port, log_level="info", tls_cert=args.tls_cert, tls_key=args.tls_key)).run()
    return 0
