"""Running the sites' ASGI apps with uvicorn: one worker, per-message deflate off (binary
telemetry does not compress; deflate would cost CPU and delay), loopback default.

:class:`QuietServer` leaves signal handling to its caller, so the demo can run two servers in one loop and stop
both on one Ctrl-C, and tests can run servers in threads.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import AsyncIterator, Callable, Generator
from pathlib import Path
from typing import Any

import uvicorn

from app.errors import ConfigError
from app.log_hygiene import install_log_hygiene

__all__ = [
    "GIL_SWITCH_INTERVAL_S",
    "QuietServer",
    "add_tls_arguments",
    "api_docs_options",
    "bound_port",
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
