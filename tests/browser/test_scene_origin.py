"""One origin for everything a trainee sees: the chart page shows the 3D view beside the chart, loaded through
the operation site's own port (/3d/, admitted with a ticket of the trainee's session), never viser's port."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import pytest

from app.viewer.scene import SceneServer, SceneSettings
from app.viewer.scene_gui import NODE_NAMES

pytestmark = pytest.mark.browser


@pytest.mark.slow  # SwiftShader renders the 3D view on the CPU
@pytest.mark.timeout(300)
def test_page_shows_the_3d_view_through_the_sites_own_port(
    surgery: Callable[..., Any],
    operation: Callable[..., Any],
    browser: Any,
    tmo: Callable[[float], float],
    wait: Callable[..., Any],
) -> None:
    sc = SceneServer(SceneSettings(mesh_voxel_mm=2.0))  # a lighter mesh: SwiftShader renders it on the CPU
    o = operation(surgery(), components=(sc,))
    wait(lambda: sc.server is not None, 30, "the 3D view to start")
    t = int(tmo(60) * 1000)
    # (a small window: SwiftShader renders viser's canvas on the CPU, and at 1280x800 it starved the page under load)
    ctx = browser.new_context(viewport={"width": 800, "height": 500})
    try:
        page = ctx.new_page()
        sockets: list[str] = []
        requests: list[str] = []
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(o.join_url("trainee"))
        page.wait_for_function("() => telecath.scene3d && telecath.scene3d.url", timeout=t)
        assert page.is_visible("#scene3d-frame") and page.is_visible("#toggle-3d")
        deadline = time.monotonic() + tmo(60)
        while not any(f.url == f"{o.base_url}/3d/" for f in page.frames):
            if time.monotonic() > deadline:
                pytest.fail(
                    f"the 3D frame never reached {o.base_url}/3d/ (the ticket redeemed): frames "
                    f"{[f.url for f in page.frames]}, scene3d {page.evaluate('() => telecath.scene3d')}, "
                    f"requests {[u for u in requests if '/3d' in u]}"
                )
            page.wait_for_timeout(100)  # polling the frame list (Playwright has no "frame navigated to" wait)
        (scene_frame,) = [f for f in page.frames if f.url == f"{o.base_url}/3d/"]  # the ticket left the URL
        names = ", ".join(repr(n) for n in NODE_NAMES)
        scene_frame.wait_for_function(
            f"() => window.__viserMutable && [{names}].every(n => window.__viserMutable.nodeRefFromName[n])",
            timeout=t,
        )
        wait(lambda: sc.server.get_clients(), 10, "viser to count the page's 3D view as a client")
        # Every request and socket of the page went to the operation site's own origin, none to viser's port.
        assert f"{o.ws_url}/3d" in sockets and f"{o.ws_url}/ws" in sockets, sockets
        network = [u for u in requests + sockets if u.split(":", 1)[0] in ("http", "https", "ws", "wss")]
        others = [u for u in network if not u.startswith((o.base_url + "/", o.ws_url + "/"))]
        assert not others, others  # (data: and blob: URLs of viser's own workers stay in the page)
        assert not any(f":{sc.port}" in u for u in requests + sockets)
        # The chart beside it still works: frames arrive on the same page.
        page.wait_for_function("() => telecath.framesReceived > 5", timeout=t)
        # Hiding the 3D view keeps the choice.
        # (a DOM click: SwiftShader's rendering of the frame can keep Playwright's actionability checks waiting)
        page.evaluate("() => document.getElementById('toggle-3d').click()")
        page.wait_for_function("() => telecath.scene3d.shown === false", timeout=t)
        assert page.evaluate("() => telecath.scene3d.shown") is False and not page.is_visible("#scene3d-frame")
        assert page.evaluate("() => localStorage.getItem('telecath.3d')") == "off"
        # Opened again with the view hidden and no grant cookie left, no frame is loaded; "3D in its own tab"
        # still opens it (a ticket of its own), on the same origin. (A new page of the same browser profile:
        # the old one, with viser in its frame, is closed first so that SwiftShader does not starve the new one.)
        page.close()
        ctx.clear_cookies()
        page = ctx.new_page()
        page.goto(o.join_url("trainee"), wait_until="domcontentloaded", timeout=t)
        page.wait_for_function("() => telecath.scene3d && telecath.scene3d.shown === false", timeout=t)
        page.wait_for_selector("#view-3d", state="visible", timeout=t)
        assert page.evaluate("() => document.getElementById('scene3d-frame').getAttribute('src')") is None
        with ctx.expect_page(timeout=t) as popup_info:
            page.click("#view-3d", timeout=t)
        tab = popup_info.value
        # the ticket was redeemed and left the address bar ("commit": the page's loading is waited for below)
        tab.wait_for_url(f"{o.base_url}/3d/", timeout=t, wait_until="commit")
        tab.wait_for_function("() => !!window.__viserMutable", timeout=t)  # viser's client, not the 401 page
        tab.close()
    finally:
        ctx.close()
