"""Recording and replay: what the live page showed is recorded, and the replay page plays the same tip path."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.sessions.recorder import iter_telemetry, open_recording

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
