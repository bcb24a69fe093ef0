"""An asyncio TCP proxy that impairs the link between the two sites, acting on the real bytes.

Kernel netem is not available here, so the operation site dials this proxy instead of the surgery site
(``--surgery ws://127.0.0.1:<proxy port>``) and the proxy dials the surgery site. Each direction has one
:class:`~app.net.shaper.Shaper` shared by all connections (the link is one bottleneck), which decides when
each chunk may leave; this module only reads, waits and writes.

Back-pressure: a direction stops reading from its source while more than ``max_queued_bytes`` wait to
leave, and waits for ``drain()`` on its destination, so a slow link fills the sender's socket buffers and
the sender's own ``send`` blocks, as over a real slow TCP path (the sender's newest-value-wins slot then
drops stale frames). The proxy's receive buffers are made small so that this happens early: the proxy models
a bottleneck router whose buffer is ``max_queued_bytes``, and its kernel's receive queue must not add a second,
hidden one (16 KiB asked, which the kernel doubles; it was 64 KiB, a few tenths of a second at 2 Mbit/s).

Settings change live with :meth:`ImpairmentProxy.update`; invalid settings raise ``ConfigError`` and the
old ones stay. Listens on loopback only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import socket
import time
from collections import deque
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from app.errors import ConfigError
from app.net.link_settings import LinkSettings, link_settings_from_dict
from app.net.shaper import Shaper

__all__ = ["CHUNK_BYTES", "ImpairmentProxy"]

log = logging.getLogger(__name__)

CHUNK_BYTES = 8192  # read size: the grain of scheduling (8 KiB = 33 ms at 2 Mbit/s)
_RCVBUF = 16 * 1024  # asked of the kernel (which doubles it): a small hidden queue in front of max_queued_bytes
_LOOPBACK = ("127.0.0.1", "::1", "localhost")


class _Direction:
    """One direction of one connection: a reader task and a writer task joined by a bounded queue."""

    def __init__(self, name: str, shaper: Shaper, max_queued: int, counters: dict[str, int]) -> None:
        self.name = name
        self.shaper = shaper
        self.max_queued = max_queued
        self.queue: deque[tuple[int, bytes]] = deque()
        self.queued = 0
        self.cond = asyncio.Condition()
        self.eof = False
        self.counters = counters

    async def read_loop(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                async with self.cond:
                    await self.cond.wait_for(lambda: self.queued < self.max_queued)
                data = await reader.read(CHUNK_BYTES)
                if not data:
                    break
                release = self.shaper.schedule(len(data), time.monotonic_ns())
                async with self.cond:
                    self.queue.append((release, data))
                    self.queued += len(data)
                    self.counters["bytes_in"] += len(data)
                    self.cond.notify_all()
        except (ConnectionError, OSError) as exc:
            log.debug("%s: read ended: %s", self.name, exc)
        finally:
            async with self.cond:
                self.eof = True
                self.cond.notify_all()

    async def write_loop(self, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                async with self.cond:
                    await self.cond.wait_for(lambda: bool(self.queue) or self.eof)
                    if not self.queue:
                        break
                    release = self.queue[0][0]
                wait_ns = release - time.monotonic_ns()
                if wait_ns > 0:
                    await asyncio.sleep(wait_ns / 1e9)
                now = time.monotonic_ns()
                out: list[bytes] = []
                async with self.cond:
                    while self.queue and self.queue[0][0] <= now:
                        _, data = self.queue.popleft()
                        out.append(data)
                    n = sum(len(d) for d in out)
                    self.queued -= n
                    self.counters["bytes_out"] += n
                    self.cond.notify_all()
                writer.write(b"".join(out))
                await writer.drain()
            if writer.can_write_eof():
                writer.write_eof()
        except (ConnectionError, OSError) as exc:
            log.debug("%s: write ended: %s", self.name, exc)


class ImpairmentProxy:
    """A TCP proxy ``127.0.0.1:port -> target`` with per-direction delay, jitter, bandwidth and stalls.

    ``up`` is client -> target, ``down`` target -> client. Use ``async with`` or start()/stop().
    """

    def __init__(
        self,
        target_host: str,
        target_port: int,
        settings: LinkSettings | None = None,
        *,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        max_queued_bytes: int = 64 * 1024,
        seed: int | None = None,
    ) -> None:
        if listen_host not in _LOOPBACK:
            raise ConfigError(f"the impairment proxy listens on loopback only; got listen_host={listen_host!r}")
        if max_queued_bytes < CHUNK_BYTES:
            raise ConfigError(f"max_queued_bytes must be at least {CHUNK_BYTES}, got {max_queued_bytes}")
        self.target = (target_host, target_port)
        self._listen = (listen_host, listen_port)
        self._settings = settings if settings is not None else LinkSettings()
        rng = random.Random(seed)
        self._up = Shaper(self._settings.up, random.Random(rng.random()))
        self._down = Shaper(self._settings.down, random.Random(rng.random()))
        self._max_queued = max_queued_bytes
        self._server: asyncio.Server | None = None
        self._lsock: socket.socket | None = self._bind()
        self._tasks: set[asyncio.Task[None]] = set()
        self._handlers: set[asyncio.Task[Any]] = set()  # asyncio's own connection tasks: let them end
        self._writers: set[asyncio.StreamWriter] = set()
        self.counters: dict[str, dict[str, int]] = {
            "up": {"bytes_in": 0, "bytes_out": 0},
            "down": {"bytes_in": 0, "bytes_out": 0},
        }
        self.connections = 0

    @classmethod
    def for_url(cls, url: str, settings: LinkSettings | None = None, **kw: Any) -> tuple[ImpairmentProxy, str]:
        """A proxy in front of the server of ``url`` (``ws://host:port[/path]``) and the same URL through it.

        The operation site uses the returned URL as its surgery URL: ``--impair PRESET`` in two lines."""
        parts = urlsplit(url)
        if parts.scheme not in ("ws", "http") or parts.hostname is None or parts.port is None:
            raise ConfigError(f"cannot put the impairment link in front of {url!r}: need ws://host:port")
        proxy = cls(parts.hostname, parts.port, settings, **kw)
        return proxy, urlunsplit(parts._replace(netloc=proxy.url_host_port))

    @property
    def settings(self) -> LinkSettings:
        return self._settings

    @property
    def port(self) -> int:
        """The listening port, known from construction (bound and listening at once, served by start())."""
        if self._lsock is None:
            raise RuntimeError("proxy stopped")
        return int(self._lsock.getsockname()[1])

    @property
    def url_host_port(self) -> str:
        """``127.0.0.1:<port>``, to put in the operation site's surgery URL instead of the surgery site's."""
        return f"{self._listen[0]}:{self.port}"

    def _bind(self) -> socket.socket:
        # Small receive buffers, set before listen/connect so the TCP window is small from the start: the
        # proxy's back-pressure then reaches the sender after its queue and a few kB instead of after megabytes.
        host, port = self._listen
        host = "127.0.0.1" if host == "localhost" else host
        lsock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
        try:
            lsock.bind((host, port))
        except OSError as exc:
            lsock.close()
            raise ConfigError(f"the impairment proxy cannot listen on {host}:{port}: {exc}; pick another port") from exc
        lsock.listen(64)
        lsock.setblocking(False)
        return lsock

    def update(self, settings: LinkSettings | dict[str, Any]) -> LinkSettings:
        """Apply new settings now (a dict is validated against the current ones first).

        Raises :class:`ConfigError` and keeps the old settings if they are invalid.
        """
        new = settings if isinstance(settings, LinkSettings) else link_settings_from_dict(settings, self._settings)
        self._up.settings = new.up
        self._down.settings = new.down
        self._settings = new
        log.info("link: settings now %s", new.name)
        return new

    def stats(self) -> dict[str, Any]:
        """Counters for the dashboard: bytes in/out and stalls per direction, connections so far."""
        out: dict[str, Any] = {"connections": self.connections, "settings": self._settings.to_dict()}
        for name, shaper in (("up", self._up), ("down", self._down)):
            s = shaper.stats()
            out[name] = {**self.counters[name], "stalls": s.stalls, "chunks": s.chunks}
        return out

    async def start(self) -> None:
        """Serve the socket bound in the constructor (connections made before now wait in the backlog)."""
        if self._lsock is None:
            raise RuntimeError("proxy already stopped")
        self._server = await asyncio.start_server(self._handle, sock=self._lsock)
        log.debug("link: listening on %s:%d -> %s:%d", self._listen[0], self.port, *self.target)

    def close(self) -> None:
        """Release the listening socket of a proxy that was never started (stop() does this otherwise)."""
        if self._server is None and self._lsock is not None:
            self._lsock.close()
            self._lsock = None

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):
            w.close()
        for t in list(self._tasks):
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._handlers:
            await asyncio.wait(list(self._handlers), timeout=2.0)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None
        if self._lsock is not None:
            self._lsock.close()
            self._lsock = None

    async def __aenter__(self) -> ImpairmentProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _spawn(self, coro: Any) -> asyncio.Task[None]:
        task: asyncio.Task[None] = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _dial(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        infos = await asyncio.get_running_loop().getaddrinfo(*self.target, type=socket.SOCK_STREAM)
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
        sock.setblocking(False)
        try:
            await asyncio.get_running_loop().sock_connect(sock, addr)
        except OSError:
            sock.close()
            raise
        return await asyncio.open_connection(sock=sock)

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        me = asyncio.current_task()
        if me is not None:
            self._handlers.add(me)
            me.add_done_callback(self._handlers.discard)
        self.connections += 1
        peer = c_writer.get_extra_info("peername")
        try:
            s_reader, s_writer = await self._dial()
        except OSError as exc:
            log.warning("link: cannot reach %s:%d for %s: %s", *self.target, peer, exc)
            c_writer.close()
            return
        for w in (c_writer, s_writer):
            sock = w.get_extra_info("socket")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._writers.add(w)
        up = _Direction("up", self._up, self._max_queued, self.counters["up"])
        down = _Direction("down", self._down, self._max_queued, self.counters["down"])
        tasks = [
            self._spawn(up.read_loop(c_reader)),
            self._spawn(up.write_loop(s_writer)),
            self._spawn(down.read_loop(s_reader)),
            self._spawn(down.write_loop(c_writer)),
        ]
        try:
            # When either side's writer finishes (its source closed and the queue drained), close both.
            await asyncio.wait([tasks[1], tasks[3]], return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            pass  # the loop is shutting down: close quietly (asyncio logs a cancelled connection task)
        finally:
            for w in (c_writer, s_writer):
                w.close()
                self._writers.discard(w)
            for t in tasks:
                t.cancel()
