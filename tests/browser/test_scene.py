"""The viser 3D view in Debian Chromium: it connects, the scene nodes exist, and the fly-through camera follows the
tip and turns with the (simulated) Wiimote. With ``TELECATH_DOCS_IMG=1`` it saves docs/img/scene_overview.png and
docs/img/scene_flythrough.png (the pictures in docs/scene.md); otherwise its screenshots go to a temporary folder, so
a test run never changes the checkout."""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.protocol.messages import HelloMsg, LinkMsg
from app.protocol.telemetry import Relay, Telemetry, quantise_shape
from app.scene.manual_wiimote import ManualWiimote
from app.viewer.scene import SceneServer, SceneSettings
from app.viewer.scene_gui import NODE_NAMES

pytestmark = pytest.mark.browser
DOCS_IMG = Path(__file__).resolve().parents[2] / "docs" / "img"


def _docs_img() -> bool:
    return os.environ.get("TELECATH_DOCS_IMG") == "1"


def _shots(tmp_path: Path) -> Path:
    """Where the screenshots go: docs/img when ``TELECATH_DOCS_IMG=1`` asks to refresh the docs, else ``tmp_path``."""
    return DOCS_IMG if _docs_img() else tmp_path


# The docs' pictures are 960x600; the test's own page is a quarter of that: SwiftShader renders on the CPU, so
# every follower frame and screenshot costs a quarter as much (the test took 24 s of a quiet 2-core run at 960x600).
VIEWPORT = {"width": 960, "height": 600} if _docs_img() else {"width": 480, "height": 300}


class _Site:
    def __init__(self, hello: HelloMsg) -> None:
        self.hello = hello
        self.subs: list[Any] = []

    def subscribe(self, s: Any) -> None:
        self.subs.append(s)

    def unsubscribe(self, s: Any) -> None:
        self.subs.remove(s)

    async def send_command(self, msg: Any, *, origin: str) -> None: ...

    def latest_hello(self) -> HelloMsg:
        return self.hello

    def latest_chart(self) -> None:
        return None


@pytest.fixture
def scene() -> Iterator[tuple[SceneServer, Any]]:
    """A SceneServer on the simulator's phantom and cameras, hosted on its own asyncio loop thread."""
    from app.sim.cameras import front_camera, paper_stereo_pair

    left, _right = paper_stereo_pair()
    hello = HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=30.0,
        camera_models={"left": left.to_hello(), "front": front_camera().to_hello()},
    )
    loop = asyncio.new_event_loop()
    th = threading.Thread(target=loop.run_forever, daemon=True)
    th.start()
    sc = SceneServer(SceneSettings(mesh_voxel_mm=2.0))  # a lighter mesh: SwiftShader renders it on the CPU
    asyncio.run_coroutine_threadsafe(sc.start(_Site(hello)), loop).result(60)
    try:
        yield sc, left
    finally:
        asyncio.run_coroutine_threadsafe(sc.stop(), loop).result(30)
        loop.call_soon_threadsafe(loop.stop)
        th.join(10)
        loop.close()


def _drive(sc: SceneServer, left: Any, upto: int, step: int = 4, branch: str = "left_common_carotid") -> np.ndarray:
    """Feed telemetry of a catheter advancing along the centerline towards ``branch`` (stereo shape in the left
    camera frame), its tip ``upto`` points along that path."""
    tree = sc.tree
    assert tree is not None
    b = next(i for i, br in enumerate(tree.branches) if br.name == branch)
    route = tree.path_to(int(np.nonzero(tree.branch_of == b)[0][-1]))
    last = None
    for k, n in enumerate(range(20, min(upto, len(route)), step)):
        pts = tree.points[route[:n]]
        pc = left.world_to_camera(pts)
        now = time.monotonic_ns()
        sc.on_telemetry(
            Telemetry(
                frame_id=k,
                t_capture_ns=now - 60_000_000,
                t_processed_ns=now,
                t_sent_ns=now,
                tip_px=(300.0, 200.0),
                speed_px_s=20.0,
                moving=True,
                speed_mm_s=12.0,
                force_n=0.2 + 0.01 * k,
                tip_mm=tuple(pc[-1]),
                shape=quantise_shape(pc),
                relay=Relay(now, now, 0, 300_000),
            ),
            b"",
        )
        last = pts[-1]
        time.sleep(0.02)  # pacing the feed like a 50 Hz source, not synchronisation
    assert last is not None
    return last


def _min_png_bytes() -> int:
    """A rendered scene's PNG is larger than a blank page's: 20 kB at 960x600, scaled by the pixel count."""
    return 20_000 * VIEWPORT["width"] * VIEWPORT["height"] // (960 * 600)


def _camera(page: Any) -> dict[str, Any]:
    return page.evaluate(
        """() => { const m = window.__viserMutable; const c = m.camera;
          const o = m.nodeRefFromName['/flythrough/wiimote'];
          const V = c.position.constructor; const p = new V(); o.updateWorldMatrix(true, false); o.getWorldPosition(p);
          const d = new V(); c.getWorldDirection(d);
          return {cam: [c.position.x, c.position.y, c.position.z], eye: [p.x, p.y, p.z], dir: [d.x, d.y, d.z],
                  frames: (window.__telecathFly || {}).frames || 0}; }"""
    )


@pytest.fixture
def small_page(browser: Any) -> Iterator[Any]:
    """A small page (:data:`VIEWPORT`): SwiftShader renders on the CPU, and the follower waits on animation frames."""
    context = browser.new_context(viewport=VIEWPORT)
    try:
        yield context.new_page()
    finally:
        context.close()


@pytest.mark.slow  # SwiftShader renders the 3D view on the CPU
@pytest.mark.timeout(240)
def test_scene_view_connects_shows_nodes_and_flies(
    scene: tuple[SceneServer, Any], small_page: Any, tmo: Callable[[float], float], tmp_path: Path
) -> None:
    sc, left = scene
    page = small_page
    t = int(tmo(30) * 1000)
    page.goto(sc.url)
    names = ", ".join(repr(n) for n in NODE_NAMES)
    page.wait_for_function(
        f"() => window.__viserMutable && [{names}].every(n => window.__viserMutable.nodeRefFromName[n])", timeout=t
    )
    deadline = time.monotonic() + tmo(10)
    while not sc.viewer_ids and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sc.viewer_ids, "the page never registered with the viser server (no camera message)"
    sc.on_message(LinkMsg(state="up"))
    tip = _drive(sc, left, 170)
    page.wait_for_function(
        f"""() => {{ const o = window.__viserMutable.nodeRefFromName['/catheter/tip'];
                return o.visible && Math.abs(o.position.x - {tip[0]}) < 0.01
                       && Math.abs(o.position.y - {tip[1]}) < 0.01; }}""",
        timeout=t,
    )
    # The "software WebGL" notice would cover the picture. Hidden by style, not clicked: its close button animates
    # and, under load, never became "stable" for Playwright's click (the test timed out there on a busy machine).
    page.add_style_tag(content=".mantine-Notification-root, .mantine-Notifications-root { display: none !important; }")
    page.wait_for_timeout(500)  # let the last frames render for the picture (not synchronisation)
    out = _shots(tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    shot = out / "scene_overview.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > _min_png_bytes(), "the overview screenshot looks empty"

    # Fly-through: the page's camera sits on the shared eye node (it follows every animation frame).
    (cid,) = sc.viewer_ids
    sc.set_view_mode(cid, "fly-through")
    _drive(sc, left, 215)
    # SwiftShader renders this scene at a few frames per second here, and the eye keeps gliding to its last
    # pose for a while after the last update: wait (on the condition, not a frame count) until the eye has come
    # to rest (unchanged since the previous follower frame) with the camera on it.
    page.wait_for_function("() => window.__telecathFly && window.__telecathFly.frames > 0", timeout=t)
    page.wait_for_function(
        """() => { const m = window.__viserMutable; const c = m.camera; const fly = window.__telecathFly;
          const o = m.nodeRefFromName['/flythrough/wiimote'];
          const p = new c.position.constructor(); o.updateWorldMatrix(true, false); o.getWorldPosition(p);
          const w = window.__restCheck || (window.__restCheck = {frames: -1, eye: null, still: 0});
          if (fly.frames !== w.frames) {
            w.still = w.eye && w.eye.distanceTo(p) < 1e-4 ? w.still + 1 : 0;
            w.frames = fly.frames; w.eye = p.clone();
          }
          return w.still >= 2 && c.position.distanceTo(p) < 0.05; }""",
        timeout=t,
        polling=50,
    )
    c = _camera(page)
    assert np.linalg.norm(np.subtract(c["cam"], c["eye"])) < 0.05, c
    # Turn the (simulated) Wiimote 10 degrees to the right: the page's view turns 30 (gain 3).
    before = np.asarray(c["dir"])
    wm = ManualWiimote()
    wm.buttons.add("a")
    sc.on_pose(wm.sample(time.monotonic_ns()))
    wm.buttons.clear()
    wm.yaw_deg = 10.0
    sc.on_pose(wm.sample(time.monotonic_ns()))
    page.wait_for_function(
        f"""() => {{ const c = window.__viserMutable.camera; const d = new c.position.constructor();
               c.getWorldDirection(d);
               const b = {before.tolist()}; const dot = d.x*b[0] + d.y*b[1] + d.z*b[2];
               return Math.acos(Math.min(1, dot)) * 180 / Math.PI > 25; }}""",
        timeout=t,
    )
    after = np.asarray(_camera(page)["dir"])
    ang = math.degrees(math.acos(float(np.clip(after @ before, -1, 1))))
    assert 25 < ang < 35, ang
    # Mouse fallback: a drag on the canvas turns this page's view (locally, no server round trip).
    d0 = np.asarray(_camera(page)["dir"])
    cx, cy = VIEWPORT["width"] // 2, VIEWPORT["height"] // 2
    page.mouse.move(cx - 40, cy)
    page.mouse.down()
    page.mouse.move(cx + 40, cy, steps=8)
    page.mouse.up()
    page.wait_for_function("""() => { const s = window.__telecathFly; return s.dyaw > 15; }""", timeout=t)
    f1 = page.evaluate("() => window.__telecathFly.frames")
    page.wait_for_function(f"() => window.__telecathFly.frames > {f1 + 1}", timeout=t)
    d1 = np.asarray(_camera(page)["dir"])
    assert math.degrees(math.acos(float(np.clip(d1 @ d0, -1, 1)))) > 10
    page.evaluate("() => { window.__telecathFly.dyaw = 0; window.__telecathFly.dpitch = 0; }")
    wm.yaw_deg = 4.0  # a gentler look for the picture
    sc.on_pose(wm.sample(time.monotonic_ns()))
    page.wait_for_timeout(600)
    shot = out / "scene_flythrough.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > _min_png_bytes()
