"""Issue 16: image mode through a link too slow for the image stream keeps the link up.

Before the fix the surgery site's telemetry socket took every JPEG into its kernel send buffer (megabytes, seconds
of a slow link), where newest-wins could not drop them; the operation site's keepalive pong waited behind them,
timed out, and the link went down, which disarms the surgery site (bench/drive.py, poor-link, image mode). Now an
image leaves only while the connection has (almost) nothing unsent (app/fanout.py, paced streams;
app/serving.py, ``bounded_send_queue``). Real servers on loopback, the impairment proxy at 1 Mbit/s towards the
operation site; what is checked is what happened (states, events, counts, bytes queued), not how long it took."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import pytest

from app.net.link_settings import DirectionSettings, LinkSettings
from app.netlab.dashboard import ImpairmentComponent
from app.netlab.impairment import ImpairmentProxy
from app.netlab.netns import kernel_link, unavailable_reason
from app.protocol.messages import FeedbackModeMsg, StopMsg
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_tracker
from tests.net.netns_site import surgery_site_in_a

IMAGES = 15  # images the operation site must receive through the slow link (about 4 s of it; made inert, the
# socket held megabytes within the first second)


class OnTheLoop:
    """A component that keeps the operation site's context and loop, to send through its link from the test."""

    name = "on-the-loop"

    async def start(self, ctx: Any) -> None:
        self.ctx = ctx
        self.loop = asyncio.get_running_loop()

    async def stop(self) -> None:
        pass

    def run(self, coro: Any, timeout_s: float) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)


def _stream_images_and_stop(o: Any, surgery_site: Any, wait: Callable[..., Any], tmo: Callable[[float], float]) -> None:
    """Switch to images, take ``IMAGES`` through the slow link, check what happened, then send a stop."""
    here = next(c for c in o.site.components if isinstance(c, OnTheLoop))
    link = o.site.link
    report = link.on_state
    states: list[str] = []

    def record(msg: Any) -> None:
        states.append(f"{msg.state}: {msg.detail}")
        report(msg)

    link.on_state = record  # observes the real link's state changes; the site still gets every one
    here.run(link.send(FeedbackModeMsg(mode="images")), tmo(5))
    wait(lambda: surgery_site.feedback_mode == "images", 10, "the surgery site to switch to images")
    client = next(c for c in surgery_site.fanout.clients if c.name == "telemetry")
    assert client.unsent_bytes() is not None  # the endpoint can see its socket's queue (make_config's protocol)
    n0, dropped0 = o.site.images_relayed, client.dropped_frames
    most = [0]

    def enough_images() -> bool:
        most[0] = max(most[0], client.unsent_bytes() or 0)  # sampled while the images stream
        return bool(o.site.images_relayed >= n0 + IMAGES)

    wait(enough_images, 60, f"{IMAGES} images through the slow link")
    assert link.up and not states, states  # the link never went down (nor reconnected)
    assert not [e for e in surgery_site.stops if e.disarmed or e.kind == "link_stop"], surgery_site.stops
    # The images did not queue in the socket (made inert: 4 MB through the proxy, 600 kB over tbf; now at most
    # about one image and a few control messages beyond the kernel's TCP_NOTSENT_LOWAT) ...
    assert most[0] < 128 * 1024, most[0]
    # ... although the link was too slow for the stream: newest-wins dropped images in their slot instead
    assert client.dropped_frames > dropped0 and client.paced_waits > 0
    before = len(surgery_site.stops)
    here.run(here.ctx.send_command(StopMsg(seq=1, reason="stop behind the image stream"), origin="test"), tmo(5))
    wait(
        lambda: any(e.kind == "stop" and "behind the image stream" in e.reason for e in surgery_site.stops[before:]),
        15,
        "the stop to reach the surgery site through the congested link",
    )
    assert link.up and not states, states


def test_image_stream_through_a_too_slow_link_keeps_the_link_up_and_stops_still_apply(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    s = surgery()
    slow = LinkSettings(name="1 Mbit/s down", down=DirectionSettings(bandwidth_kbit_s=1000.0, delay_ms=20.0))
    proxy = ImpairmentProxy("127.0.0.1", s.port, slow, seed=1)
    o = operation(f"ws://{proxy.url_host_port}", components=(ImpairmentComponent(proxy), OnTheLoop()))
    wait(lambda: o.site.link.up, 10, "the link through the slow proxy")
    _stream_images_and_stop(o, s.site, wait, tmo)


@pytest.mark.slow
@pytest.mark.skipif(unavailable_reason() is not None, reason=unavailable_reason() or "")
def test_paced_images_over_the_kernel_link(
    operation: Callable[..., Any], link_token: str, wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    """The same over the kernel's own TCP (app/netlab/netns.py): the surgery site in namespace A, 1 Mbit/s of tbf
    and 1 % real packet loss each way on the veth, no proxy."""
    with kernel_link(loss_pct=1.0, rate_kbit=1000.0) as klink:
        settings = SurgerySettings(link_token=link_token, port=0, watchdog_ms=500, start_armed=True)
        world = SimpleWorld(limits=settings.limits, fps=settings.fps, now_ns=time.monotonic_ns())
        app = create_surgery_app(settings, world, make_tracker(settings, world), reconstructor=None)
        with surgery_site_in_a(klink, app, operation, wait, tmo) as dial:
            o = dial(components=(OnTheLoop(),))
            wait(lambda: o.site.link.up, 15, "the link through the namespaces")
            _stream_images_and_stop(o, app.state.site, wait, tmo)
