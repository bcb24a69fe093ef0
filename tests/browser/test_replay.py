"""Recording and replay: what the live page showed is recorded, and the replay page plays the same tip path."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

from app.recording.recorder import iter_telemetry, open_recording

pytestmark = pytest.mark.browser


def test_replay_reproduces_the_recorded_path(
    surgery: Any, operation: Any, browser: Any, tmp_path: Path, tmo: Callable[[float], float], wait: Any
) -> None:
    t = int(tmo(10) * 1000)
    s = surgery()
    o = operation(s, db_path=tmp_path / "rec.sqlite")
    wait(lambda: o.site.link.up, 10, "the link")
    ctx = browser.new_context()
    live = ctx.new_page()
    live.goto(o.join_url("instructor"))
    live.wait_for_function("() => telecath.hasControl === true && telecath.framesReceived > 3", timeout=t)
    live.keyboard.down("ArrowUp")
    live.wait_for_function("() => telecath.path.length > 20", timeout=t)
    live.keyboard.up("ArrowUp")
    live.wait_for_function("() => telecath.framesReceived > 60", timeout=t)
    sid = live.evaluate("() => telecath.session.session_id")

    db = open_recording(tmp_path / "rec.sqlite")
    rows = [r for r in iter_telemetry(db, sid) if r["tip_x"] is not None]
    db.close()
    assert len(rows) > 60

    replay = ctx.new_page()
    replay.goto(live.evaluate("() => document.getElementById('replay-link').href"))
    replay.wait_for_function("() => replay.loaded && replay.chartLoaded", timeout=t)
    replay.evaluate("() => replay.play(4)")
    replay.wait_for_function("() => !replay.playing && replay.t >= replay.duration", timeout=int(tmo(30) * 1000))
    # The replay's path is the recorded path, frame for frame (it may have frames recorded since we read).
    played = replay.evaluate(
        "() => replay.frames.filter(f => f.tip_x !== null).map(f => [f.frame_id, f.tip_x, f.tip_y])"
    )
    assert len(played) >= len(rows)
    assert played[: len(rows)] == [[r["frame_id"], r["tip_x"], r["tip_y"]] for r in rows]
    assert replay.evaluate("() => replay.drawnPath") == len(played)
    assert replay.evaluate("() => replay.tip") == played[-1][1:]
    shot = tmp_path / "replay.png"
    replay.screenshot(path=str(shot))
    assert shot.stat().st_size > 5000
    ctx.close()


@pytest.mark.timeout(240)  # two viser pages rendered on the CPU
@pytest.mark.slow
def test_replay_page_opens_the_session_in_3d(
    surgery: Any, operation: Any, browser: Any, tmp_path: Path, tmo: Callable[[float], float], wait: Any
) -> None:
    """The replay page's "open in 3D" starts a 3D replay and opens its viser page, which draws the recorded tip;
    a session without 3D data says why instead."""
    import time

    from tests.scene.recordings import record_3d_session

    t = int(tmo(20) * 1000)
    db = tmp_path / "rec.sqlite"
    o = operation(surgery(), db_path=db)
    wait(lambda: o.site.sessions.hello is not None, 10, "the surgery site's hello")
    sess, links = o.site.sessions.create("3d session", time.monotonic_ns())
    token = links["trainee"].split("#join=", 1)[1]
    tips = record_3d_session(db, n=10, sid=sess.session_id, hello_t_ns=2**62)
    ctx = browser.new_context()
    page = ctx.new_page()
    page.goto(f"{o.base_url}/replay.html#join={token}&session={sess.session_id}")
    page.wait_for_function("() => replay.loaded", timeout=t)
    with ctx.expect_page(timeout=t) as popup_info:
        page.click("#open-3d")
    popup = popup_info.value
    page.wait_for_function("() => replay.scene3d && replay.scene3d.url", timeout=t)
    url = page.evaluate("() => replay.scene3d.url")
    # Through the operation site's own origin: the ticket is redeemed and leaves the address bar.
    assert url.startswith("/3d/replay/") and "?ticket=" in url
    # "commit": the address bar is what this checks; viser's client (megabytes of script) loads and renders on
    # the CPU below, with its own timeout (a "load" here waited for all of it within 20 s, and missed beside
    # the other worker's 3D test). The commit itself waits for the page the site proxies from the replay's
    # viser server, started by the click: no navigation at all came within 20 s once (2026-12-25, beside the
    # other worker's 3D test), and once within 60 s either (cause not found: the file passes alone, and the
    # whole suite passed on the next two runs), so it gets the render's time and says where the popup is
    want = o.base_url + url.split("?", 1)[0]
    try:
        popup.wait_for_url(want, timeout=int(tmo(60) * 1000), wait_until="commit")
    except PlaywrightTimeoutError:
        # twice in five suite runs on 2026-12-25 no navigation came at all: say where the popup is instead
        pytest.fail(f"the 3D popup never reached {want}: it is at {popup.url!r}, showing {popup.content()[:300]!r}")
    x, y = tips[0][:2]  # paused at the start: the first recorded tip
    popup.wait_for_function(
        f"""() => {{ const m = window.__viserMutable; const o = m && m.nodeRefFromName['/catheter/tip'];
                return o && o.visible && Math.abs(o.position.x - {x}) < 0.01
                       && Math.abs(o.position.y - {y}) < 0.01; }}""",
        timeout=int(tmo(60) * 1000),  # viser's client loads and renders on the CPU (SwiftShader): slow when busy
    )
    # The popup is same-origin now (its opener's event loop): SwiftShader rendering it on the CPU would
    # starve the reload below on a loaded machine. Done with it.
    popup.close()
    # The live session of the simple 2D world has no 3D model: the page shows the server's reason.
    live = o.site.sessions.registry.sessions()[0].session_id
    page.goto(f"{o.base_url}/replay.html#join={o.tokens['observer']}&session={live}")
    page.reload()
    page.wait_for_function("() => replay.loaded", timeout=t)
    page.click("#open-3d")
    page.wait_for_function("() => replay.scene3d && replay.scene3d.error", timeout=t)
    assert "recording has no 3D data" in page.text_content("#open-3d-status")
    ctx.close()


HOSTILE_NAME = (
    '<iframe srcdoc="<script>parent.__pwned=1;alert(document.domain)</script>"></iframe>'
    '<img src=x onerror="window.__pwned=2;alert(2)">[link](javascript:alert(3))'
)


def test_a_hostile_session_name_runs_no_script_in_the_3d_replay(
    browser: Any, tmp_path: Path, tmo: Callable[[float], float]
) -> None:
    """Stored script injection (issue 15, item 6): viser's Markdown renders raw HTML, so the replay's title must
    show a hostile session name as text. No dialog fires, no element of the name exists, the text is shown."""
    from app.recording.replay import ReplayRegistry
    from tests.scene.recordings import record_3d_session

    t = int(tmo(20) * 1000)
    db = tmp_path / "rec.sqlite"
    record_3d_session(db, n=5, sid="evil", name=HOSTILE_NAME)
    registry = ReplayRegistry()
    # The replay starts its own asyncio loop; Playwright's sync API runs one in this thread: start it elsewhere.
    pool = ThreadPoolExecutor(1)
    replay = pool.submit(registry.open, db, "evil").result()
    ctx = browser.new_context()
    try:
        page = ctx.new_page()
        dialogs: list[str] = []
        page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        page.goto(replay.url)
        page.wait_for_function("() => document.body.innerText.includes('frames · ')", timeout=t)
        assert page.evaluate("() => document.querySelectorAll('iframe[srcdoc], img[src=\"x\"]').length") == 0
        assert page.evaluate("() => document.querySelectorAll('a[href^=\"javascript\"]').length") == 0
        assert "<iframe srcdoc=" in page.inner_text("body")  # shown as the characters it is made of
        assert page.evaluate("() => window.__pwned") is None
        assert dialogs == []
    finally:
        ctx.close()
        pool.submit(registry.stop_all).result()
        pool.shutdown()
