"""The chart page in Debian Chromium: it loads, draws the navigation chart, and ArrowUp advances the drawn tip."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.browser


def _state(page: Any) -> dict[str, Any]:
    return page.evaluate(
        "() => ({link: telecath.link, tip: telecath.tip, chart: telecath.chartLoaded, frames: telecath.framesReceived,"
        " delay: telecath.delayMs, sent: telecath.commandsSent, path: telecath.path.length})"
    )


def _chart_pixels(page: Any) -> int:
    """How many canvas pixels carry the chart's edge colour (the page tints edges 92,200,255)."""
    return page.evaluate(
        """() => { const c = document.getElementById('chart'); const d = c.getContext('2d')
              .getImageData(0, 0, c.width, c.height).data; let n = 0;
              for (let i = 0; i < d.length; i += 4) if (d[i] === 92 && d[i+1] === 200 && d[i+2] === 255) n++;
              return n; }"""
    )


def test_page_draws_chart_and_arrowup_advances_tip(
    sites: Any, page: Any, tmp_path: Path, tmo: Callable[[float], float]
) -> None:
    page.goto(sites.operation.join_url())
    t = int(tmo(10) * 1000)
    page.wait_for_function("() => window.telecath && telecath.link === 'up' && telecath.chartLoaded", timeout=t)
    page.wait_for_function("() => telecath.framesReceived > 5 && telecath.tip !== null", timeout=t)
    assert _chart_pixels(page) > 500, "the canvas does not show the chart's edges"
    before = _state(page)["tip"]
    truth_before = sites.surgery.site.world.truth()["depth_mm"]

    page.keyboard.down("ArrowUp")
    page.wait_for_function(f"() => telecath.tip && telecath.tip[0] > {before[0] + 15}", timeout=t)
    page.keyboard.up("ArrowUp")

    after = _state(page)
    assert after["sent"] > 0
    assert sites.surgery.site.world.truth()["depth_mm"] > truth_before + 2
    assert after["path"] >= 2
    page.wait_for_function("() => telecath.delayMs !== null", timeout=t)
    delay = page.evaluate("() => telecath.delayMs")
    # what happened, not how fast (timings are bench/delay.py's): a positive age, and the readout shows it
    assert isinstance(delay, (int, float)) and delay > 0, f"no delay readout: {delay!r}"
    assert "delay" in page.inner_text("#delay")
    # the readout counts every frame id once, drawn or hidden by a newer frame's draw (app/static/ages.js)
    ids = page.evaluate("() => telecath.ageLog.map((r) => r[0])")
    assert len(ids) > 5 and ids == list(range(ids[0], ids[0] + len(ids)))
    shot = tmp_path / "chart.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 5000
