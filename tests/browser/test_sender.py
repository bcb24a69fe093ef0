"""The page's command sender in Chromium (issue 16): a Worker-timed sender with its interval measured and
shown; a hidden or unfocused page releases the dead-man with an explicit stop; a stalled link shows
"holding: link stalled N ms" and resumes by itself, without a re-arm."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from app.protocol.messages import CommandMsg

pytestmark = pytest.mark.browser


@dataclass
class Linked:
    surgery: Any
    operation: Any


@pytest.fixture
def driving(surgery: Callable[..., Any], operation: Callable[..., Any], wait: Any) -> Linked:
    """Like ``sites`` but with the production 100 ms window: a hold is what a stall must cause."""
    s = surgery(watchdog_ms=100)
    o = operation(s)
    wait(lambda: o.site.link.up and o.site.latest_chart() is not None, 10, "the link to come up")
    return Linked(s, o)


def _instructor(browser: Any, sites: Any, t: int) -> Any:
    page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
    page.goto(sites.operation.join_url("instructor"))
    page.wait_for_function("() => telecath.hasControl === true && telecath.link === 'up'", timeout=t)
    return page


def test_worker_sender_measures_its_interval_and_blur_releases_the_deadman(
    driving: Linked, browser: Any, tmo: Callable[[float], float], wait: Any
) -> None:
    t = int(tmo(10) * 1000)
    site = driving.surgery.site
    page = _instructor(browser, driving, t)
    try:
        assert page.evaluate("() => telecath.sender.timer") == "worker"
        depth0 = site.world.truth()["depth_mm"]
        page.keyboard.down("ArrowUp")
        wait(lambda: site.world.truth()["depth_mm"] > depth0 + 1, 10, "the held key to insert")
        page.wait_for_function("() => telecath.sender.intervals.length >= 10", timeout=t)
        page.wait_for_function("() => /^every \\d+ ms \\(p99 \\d+, max \\d+\\)$/.test(telecath.sender.text)", timeout=t)
        # both read in one task: the Worker's next tick cannot update the readout between them
        shown, text = page.evaluate("() => [document.querySelector('#sender').innerText, telecath.sender.text]")
        assert shown == text

        # Focus lost while the key is still down: an explicit stop, and no moving command after it.
        stops = len(site.stops)
        page.evaluate("() => window.dispatchEvent(new Event('blur'))")
        ev = wait(lambda: next((e for e in site.stops[stops:] if "lost focus" in e.reason), None), 5, "the page's stop")
        assert ev.kind == "stop" and page.evaluate("() => telecath.releases") == 1
        sent = page.evaluate("() => telecath.commandsSent")
        page.wait_for_function(f"() => telecath.commandsSent >= {sent} + 5", timeout=t)  # zero heartbeats
        assert site.world.update(site.clock_ns()).commanded_insert_mm_s == 0
        page.keyboard.up("ArrowUp")

        # Hidden (the tab switched away): the same, with its own reason.
        page.keyboard.down("ArrowUp")
        wait(lambda: site.world.update(site.clock_ns()).commanded_insert_mm_s > 0, 10, "driving again")
        stops = len(site.stops)
        page.evaluate(
            "() => { Object.defineProperty(document, 'hidden', { value: true, configurable: true });"
            " document.dispatchEvent(new Event('visibilitychange')); }"
        )
        wait(lambda: any("was hidden" in e.reason for e in site.stops[stops:]), 5, "the hidden page's stop")
        wait(lambda: site.world.update(site.clock_ns()).commanded_insert_mm_s == 0, 5, "the catheter to stop")
        page.keyboard.up("ArrowUp")
        assert site.supervisor.armed
    finally:
        page.context.close()


def test_a_stalled_link_holds_and_resumes_without_rearm(
    driving: Linked, browser: Any, tmo: Callable[[float], float], wait: Any
) -> None:
    """The operation site stops forwarding commands for ~0.6 s while the trainee holds the key (a stall on the
    site link): the surgery site holds, the page shows it, and driving resumes by itself when commands flow."""
    t = int(tmo(10) * 1000)
    o, site = driving.operation.site, driving.surgery.site
    stall = threading.Event()
    forward = o.forward

    async def stalled_forward(msg: Any, *, origin: str) -> None:
        if stall.is_set() and isinstance(msg, CommandMsg):
            return  # lost on the way: a stall of the site link
        await forward(msg, origin=origin)

    o.forward = stalled_forward
    page = _instructor(browser, driving, t)
    try:
        page.keyboard.down("ArrowUp")
        wait(lambda: site.world.update(site.clock_ns()).commanded_insert_mm_s > 0, 10, "the held key to insert")
        stall.set()
        wait(lambda: site.supervisor.holding, 5, "the surgery site to hold")
        page.wait_for_function("() => /^holding: link stalled \\d+ ms/.test(telecath.controlText)", timeout=t)
        assert "holding: link stalled" in page.inner_text("#control-state")
        page.wait_for_function(
            "() => telecath.events.some(e => e.startsWith('hold: holding: link stalled'))", timeout=t
        )
        assert site.supervisor.armed and "DISARMED" not in page.inner_text("body")
        stall.clear()
        wait(lambda: not site.supervisor.holding, 5, "the next fresh command to resume")
        wait(lambda: site.world.update(site.clock_ns()).commanded_insert_mm_s > 0, 5, "insertion to resume")
        page.wait_for_function("() => /^armed · [1-9]\\d* holds?\\/min$/.test(telecath.controlText)", timeout=t)
        page.wait_for_function("() => telecath.events.some(e => e.startsWith('resume: resumed after'))", timeout=t)
        page.keyboard.up("ArrowUp")
        assert site.supervisor.armed and site.supervisor.holds >= 1
        kinds = [e.kind for e in site.stops]
        assert "hold" in kinds and "resume" in kinds and "hold_timeout" not in kinds
    finally:
        o.forward = forward
        page.context.close()
