"""Shared fixtures: real uvicorn servers on ephemeral loopback ports, linked telecath sites, Chromium.

Reuse them from any test folder:
- ``serve(app) -> Served`` starts a real uvicorn server for ``app`` on 127.0.0.1, port 0, in a background
  thread and stops it at teardown (``served.stop()`` stops it earlier; ``serve(app, port=p)`` rebinds a port).
- ``surgery(**settings)`` / ``operation(surgery_served)`` build and serve the two sites; ``sites`` is a linked
  pair with the link up. ``link_token`` is the token both use. The operation site comes with one session:
  ``served.tokens[role]`` are its invitation tokens, ``served.join_url(role)`` the page URL that joins it
  (the first instructor to join holds control).
- ``no_leaks`` (autouse) fails the test that leaked a socket, transport, task or thread (tests/leaks.py).
- ``browser`` (session) and ``page`` drive /usr/bin/chromium through Playwright with the team's launch args.
- Hypothesis runs without its per-example deadline or too-slow check (the ``telecath`` profile): no wall clock.
- ``tmo(seconds)`` scales a timeout by the machine's load and ``TELECATH_TEST_TIMEOUT_FACTOR``
  (:mod:`tests.timeouts`); ``wait_until(pred, seconds, what)`` waits for a condition (no sleeps as
  synchronisation).
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

from app.operation_site.server import create_app as create_operation_app
from app.operation_site.settings import OperationSettings
from app.serving import QuietServer, bound_port, make_config
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker
from tests import leaks
from tests.timeouts import scaled, timeout_factor

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
TEST_TOKEN = "test-link-token-0123456789"

# Hypothesis's per-example deadline (200 ms) and its too-slow health check are wall-clock assertions: on a loaded
# 2-core machine they failed tests/wiimote/test_reports.py::test_round_trip_0x33 although every example passed.
# Timings belong in bench/; a test decides on what happened.
settings.register_profile("telecath", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("telecath")
# scripts/mutation runs pytest with --hypothesis-profile=mutation: the same examples for every mutant (derandomized,
# so a mutant's verdict does not depend on a random seed), fewer of them (each mutant reruns its tests; the
# deterministic edge tests carry the boundaries), and no example database (a failure found against one mutant must
# not leak into the next one's run).
settings.register_profile(
    "mutation", settings.get_profile("telecath"), derandomize=True, max_examples=25, database=None
)


def wait_until(predicate: Callable[[], Any], seconds: float, what: str, interval_s: float = 0.005) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned), or fail after ``seconds`` (scaled)."""
    limit = scaled(seconds)
    deadline = time.monotonic() + limit
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {limit:.1f} s (x{timeout_factor():.1f} for load) waiting for {what}")
        time.sleep(interval_s)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Files with a ``slow`` test first, then files with a ``browser`` test, then the rest (each in collection
    order). scripts/test runs pytest-xdist with ``--dist loadfile``, which hands out whole files in this order:
    the long files start early on both workers instead of one of them finishing alone at the end."""
    rank: dict[Any, int] = {}
    for item in items:
        r = 0 if item.get_closest_marker("slow") else 1 if item.get_closest_marker("browser") else 2
        rank[item.path] = min(rank.get(item.path, 2), r)
    items.sort(key=lambda item: rank[item.path])  # stable: a file's own tests keep their order


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    """pytest-timeout's per-test limit (pyproject's ``timeout``, or a test's ``@pytest.mark.timeout``) scales
    with the load like every other wait (tests/timeouts.py), read as the test starts."""
    marker = item.get_closest_marker("timeout")
    base = float(marker.args[0]) if marker is not None and marker.args else float(item.config.getini("timeout"))
    if base > 0:
        item.add_marker(pytest.mark.timeout(scaled(base)), append=False)
    return (yield)


@pytest.fixture(autouse=True)
def no_leaks(request: pytest.FixtureRequest) -> Iterator[None]:
    """Fails the test that leaked a socket, transport, file, event loop, pending asyncio task or thread
    (tests/leaks.py): garbage is collected at its teardown, after its own fixtures closed what they opened.

    Playwright's sync API runs an asyncio loop for the module's ``browser``; that loop's executor threads
    (``asyncio_N``) start when a page first needs one and belong to the module fixture, not to the test."""
    threads = set(threading.enumerate())
    ignore = frozenset({"asyncio_*"}) if "browser" in request.fixturenames else frozenset()
    with leaks.watch() as log:
        yield
        found = leaks.collect_leaks()
    found += log.found + leaks.new_threads_alive(threads, ignore=ignore)
    if found:
        pytest.fail("this test leaked (close what it opens):\n  " + "\n  ".join(found), pytrace=False)


@pytest.fixture
def tmo() -> Callable[[float], float]:
    """``tmo(seconds)``: a timeout scaled by the machine's load and TELECATH_TEST_TIMEOUT_FACTOR."""
    return scaled


@pytest.fixture
def wait() -> Callable[..., Any]:
    """``wait(predicate, seconds, what)``: :func:`wait_until` as a fixture (test folders cannot import this)."""
    return wait_until


@dataclass
class Served:
    """A running server: ``base_url`` (http://127.0.0.1:PORT), ``ws_url`` (ws://...), the app and a stop()."""

    app: Any
    port: int
    server: QuietServer
    thread: threading.Thread
    tokens: dict[str, str] = field(default_factory=dict)  # operation site: invitation token per role

    def join_url(self, role: str = "instructor") -> str:
        """The page URL with an invitation (operation site; the token rides in the fragment)."""
        return f"{self.base_url}/#join={self.tokens[role]}"

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def site(self) -> Any:
        return self.app.state.site

    def stop(self) -> None:
        if self.thread.is_alive():
            self.server.should_exit = True
            self.thread.join(scaled(10))
            assert not self.thread.is_alive(), "server did not stop within 10 s"


class PromptServer(QuietServer):
    """The tests' uvicorn server: it looks at ``should_exit`` every 10 ms, not on uvicorn's 100 ms tick (the suite
    starts and stops hundreds of servers; stopping one took 170-200 ms, up to 100 of them waiting for the
    tick). ``on_tick`` still runs every 100 ms, so the Date header and ``limit_max_requests`` behave as uvicorn's."""

    async def main_loop(self) -> None:
        counter = 0
        should_exit = await self.on_tick(counter)
        while not should_exit:
            for _ in range(10):
                await asyncio.sleep(0.01)
                if self.should_exit:
                    return
            counter = (counter + 1) % 864000
            should_exit = await self.on_tick(counter)


def start_server(app: Any, port: int = 0, **config: Any) -> Served:
    """Start ``app`` under uvicorn on 127.0.0.1:``port`` in a thread; returns once it listens. ``config`` goes
    to :func:`make_config` (e.g. ``tls_cert``/``tls_key``)."""
    server = PromptServer(make_config(app, "127.0.0.1", port, **config))
    failure: list[BaseException] = []

    def run() -> None:
        try:
            server.run()
        except BaseException as exc:  # SystemExit from a failed bind included
            failure.append(exc)

    thread = threading.Thread(target=run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + scaled(10)
    while not server.started:
        if failure or not thread.is_alive():
            raise RuntimeError(f"server failed to start on port {port}: {failure[:1]}")
        if time.monotonic() > deadline:
            raise RuntimeError("server did not start within 10 s")
        time.sleep(0.005)
    return Served(app=app, port=bound_port(server), server=server, thread=thread)


@pytest.fixture
def serve() -> Iterator[Callable[..., Served]]:
    started: list[Served] = []

    def _serve(app: Any, port: int = 0, **config: Any) -> Served:
        s = start_server(app, port, **config)
        started.append(s)
        return s

    yield _serve
    for s in reversed(started):
        s.stop()


@pytest.fixture
def link_token() -> str:
    return TEST_TOKEN


@pytest.fixture
def surgery(serve: Callable[..., Served], link_token: str) -> Callable[..., Served]:
    """``surgery(port=0, **settings) -> Served``: a surgery site with the simple world."""

    def _make(port: int = 0, world: Any = None, **kw: Any) -> Served:
        # Tests drive the catheter with commands paced by frames; on a loaded CI machine a pause longer than the
        # 100 ms production watchdog would disarm it mid-test. Watchdog tests pass watchdog_ms explicitly.
        kw.setdefault("watchdog_ms", 500)
        # The same for the window's shrinking with speed (0.8 mm: 80 ms at 10 mm/s): lax unless a test asks for
        # the production budget (settings.DEFAULT_COAST_BUDGET_MM) with the production watchdog.
        kw.setdefault("coast_budget_mm", 100.0)
        # Production sites start disarmed (an explicit arm is needed); tests that drive the catheter start armed.
        # tests/surgery_site/test_safety.py and tests/sessions/test_faults.py check the production default.
        kw.setdefault("start_armed", True)
        settings = SurgerySettings(link_token=kw.pop("link_token", link_token), port=port, **kw)
        world = world or SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
        return serve(create_surgery_app(settings, world, make_tracker(settings, world)), port)

    return _make


@pytest.fixture
def operation(serve: Callable[..., Served], link_token: str) -> Callable[..., Served]:
    """``operation(surgery_served_or_url, components=(), **settings) -> Served``: an operation site linked to it."""

    def _make(target: Served | str, components: tuple[Any, ...] = (), **kw: Any) -> Served:
        url = target.ws_url if isinstance(target, Served) else target
        kw.setdefault("backoff_max_s", 0.5)
        settings = OperationSettings(link_token=kw.pop("link_token", link_token), surgery_url=url, port=0, **kw)
        served = serve(create_operation_app(settings, components))
        # Every browser must join a session: make one and keep its invitation tokens (before any browser).
        _, links = served.site.sessions.create("test session", time.monotonic_ns())
        served.tokens = {role: link.split("#join=", 1)[1] for role, link in links.items()}
        return served

    return _make


@dataclass
class Sites:
    surgery: Served
    operation: Served


@pytest.fixture
def sites(surgery: Callable[..., Served], operation: Callable[..., Served]) -> Sites:
    """A surgery site and an operation site on loopback with the link up."""
    s = surgery()
    o = operation(s)
    wait_until(lambda: o.site.link.up and o.site.latest_chart() is not None, 10, "the link to come up")
    return Sites(surgery=s, operation=o)


class ScaledBrowser:
    """A Playwright browser whose contexts' default timeouts (30 s for clicks, screenshots, navigations) scale
    with the load like every other wait (tests/timeouts.py); everything else is the browser's own."""

    def __init__(self, browser: Any) -> None:
        self._browser = browser

    def __getattr__(self, name: str) -> Any:
        return getattr(self._browser, name)

    def new_context(self, **kw: Any) -> Any:
        context = self._browser.new_context(**kw)
        context.set_default_timeout(scaled(30) * 1000)
        context.set_default_navigation_timeout(scaled(30) * 1000)
        return context


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian Chromium through Playwright (never skipped: the browser must be installed).

    Module scope, not session: Playwright's sync API keeps an asyncio loop running in the main thread while it
    lives, which would break every later test that calls ``asyncio.run``."""
    from playwright.sync_api import sync_playwright

    assert os.path.exists(CHROMIUM), f"{CHROMIUM} is missing: apt-get install -y chromium (scripts/test does it)"
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield ScaledBrowser(b)
        finally:
            b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    try:
        yield pg
    finally:
        context.close()
