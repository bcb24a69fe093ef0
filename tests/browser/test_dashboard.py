"""The instructor dashboard in Chromium, on the real operation site linked to a real surgery site, while a
trainee's chart page draws frames: its plots update with measured delays, and the preset switcher and the mode
buttons act on the server."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from app.netlab.dashboard import DelayMonitor, ImpairmentComponent, install_dashboard
from app.netlab.impairment import ImpairmentProxy
from app.protocol.messages import FeedbackModeMsg

pytestmark = pytest.mark.browser


def _plot(page: Any, name: str) -> dict[str, Any]:
    return page.evaluate(
        f"""() => {{ const p = window.__dashboard.plots.{name}; const x = p.data[0];
            const c = document.querySelector('#plot-{name} canvas'); const d = c.getContext('2d')
              .getImageData(0, 0, c.width, c.height).data; let ink = 0;
            for (let i = 3; i < d.length; i += 4) if (d[i] > 0) ink++;
            return {{n: x.length, last: x.length ? x[x.length - 1] : null, ink, draws: window.__dashboard.draws,
                     y: p.data.slice(1).map(s => s.filter(v => v !== null).length)}}; }}"""
    )


def test_dashboard_plots_update_with_real_delays(
    surgery: Callable[..., Any],
    operation: Callable[..., Any],
    browser: Any,
    wait: Callable[..., Any],
    tmo: Callable[[float], float],
) -> None:
    s = surgery()
    proxy = ImpairmentProxy("127.0.0.1", s.port)  # transparent to start with, on the real link
    holder: list[Any] = []

    async def send_mode(msg: FeedbackModeMsg) -> None:  # as the assembled site does: on to the surgery site
        await holder[0].site.link.send(msg)

    monitor = DelayMonitor(proxy=proxy, send_feedback_mode=send_mode)
    o = operation(f"ws://{proxy.url_host_port}", components=(ImpairmentComponent(proxy), monitor))
    holder.append(o)
    install_dashboard(o.app, monitor)
    wait(lambda: o.site.link.up, 10, "the link through the impairment proxy")

    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    try:
        trainee = ctx.new_page()
        trainee.goto(o.join_url("trainee") if hasattr(o, "join_url") else o.base_url + "/")
        dash = ctx.new_page()
        dash.goto(o.base_url + "/dashboard")
        t = int(tmo(15) * 1000)
        dash.wait_for_function(
            "() => window.__dashboard && window.__dashboard.plots.stages.data[0].length > 3", timeout=t
        )
        first = _plot(dash, "stages")
        dash.wait_for_function(
            f"() => {{ const x = window.__dashboard.plots.stages.data[0]; return x[x.length - 1] > {first['last']}; }}",
            timeout=t,
        )
        later = _plot(dash, "stages")
        assert later["draws"] > first["draws"] and later["last"] > first["last"]
        assert later["ink"] > 500, "the stage plot's canvas is blank"
        e2e = _plot(dash, "e2e")
        assert e2e["y"][0] > 3, "no end-to-end feedback delays plotted"
        # the summary table shows a measured feedback median
        rows = dash.eval_on_selector_all(
            "#summary tbody tr", "rs => rs.map(r => Array.from(r.cells).map(c => c.textContent))"
        )
        fb = [r for r in rows if r[0].startswith("feedback")]
        assert fb and float(fb[0][1]) > 0, rows
        stages = dash.eval_on_selector_all("#where div", "ds => ds.map(d => d.dataset.stage)")
        assert "track" in stages and "draw" in stages, stages  # the where-the-ms-go bar shows the stages

        dash.select_option("#preset", "china-japan")
        wait(lambda: proxy.settings.name == "china-japan", 5, "the preset to reach the proxy")
        dash.fill("#delay_ms", "-5")
        dash.click("#apply")
        dash.wait_for_function("() => document.getElementById('error').textContent.includes('delay_ms')", timeout=t)
        assert proxy.settings.name == "china-japan"  # refused, old settings kept
        dash.click("button[data-mode=images]")
        wait(lambda: monitor.mode == "images", 5, "the mode switch")
        # Image mode is measured like coordinates: the trainee's page draws the JPEG frames, and their
        # delays, with the surgery site's encode stage, reach the dashboard's log and its rates plot.
        wait(lambda: s.site.feedback_mode == "images", 10, "the surgery site to switch to images")
        wait(lambda: any(r.mode == "images" and r.kind == "frame" for r in monitor.tracker.log), 15, "an image row")
        row = next(r for r in reversed(monitor.tracker.log) if r.mode == "images" and r.kind == "frame")
        assert {"encode", "feedback", "draw"} <= set(row.values), row.values
        assert row.nbytes > 5_000, row.nbytes  # a JPEG, not telemetry
        dash.wait_for_function(
            "() => window.__dashboard.plots.rates.data[2].some(v => v !== null && v > 10000)", timeout=t
        )
    finally:
        ctx.close()
