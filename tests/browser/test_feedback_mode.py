"""Image feedback mode in Chromium: the instructor switches to the camera's JPEG images (the paper's baseline),
the page draws them and reports them drawn, then switches back to coordinates."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

pytestmark = pytest.mark.browser


def test_switch_to_images_and_back(sites: Any, page: Any, tmo: Callable[[float], float], wait: Any) -> None:
    t = int(tmo(15) * 1000)
    page.goto(sites.operation.join_url("instructor"))
    page.wait_for_function("() => telecath.role === 'instructor' && telecath.framesReceived > 3", timeout=t)
    page.click("button[data-mode='images']")
    page.wait_for_function("() => telecath.feedbackMode === 'images' && (telecath.imagesDrawn || 0) > 3", timeout=t)
    # The drawn reports say which stream they were for.
    wait(lambda: any(d.mode == "images" for d in sites.operation.site.drawn), 10, "a drawn report for an image")
    # The canvas shows the camera image (bright over nearly all of it), not the dark chart background (only
    # its edges lit). Waited for, not sampled once: a redraw between two images must not decide the test.
    page.wait_for_function(
        """() => { const c = document.getElementById('chart'); const d = c.getContext('2d')
              .getImageData(0, 0, c.width, c.height).data; let n = 0;
              for (let i = 0; i < d.length; i += 4) if (d[i] + d[i+1] + d[i+2] > 300) n++;
              return n > c.width * c.height / 2; }""",
        timeout=t,
    )
    page.click("button[data-mode='coordinates']")
    page.wait_for_function("() => telecath.feedbackMode === 'coordinates'", timeout=t)
    n = page.evaluate("() => telecath.imagesReceived")
    page.wait_for_function(
        f"() => telecath.framesReceived > {page.evaluate('() => telecath.framesReceived')} + 10", timeout=t
    )
    assert page.evaluate("() => telecath.imagesReceived") <= n + 2  # at most the ones already in flight
