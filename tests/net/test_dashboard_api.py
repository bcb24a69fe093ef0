"""The dashboard routes against a real uvicorn server on loopback fed by the stand-in site: delays JSON,
CSV export, link presets and settings (bad ones refused, old kept), feedback mode, Prometheus text."""

from __future__ import annotations

import contextlib
import csv
import io
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import httpx
import pydantic
import pytest
from fastapi import FastAPI
from prometheus_client.parser import text_string_to_metric_families

from app.net.presets import preset
from app.netlab.dashboard import DelayMonitor, ImpairmentComponent, dashboard_router
from app.netlab.fake_site import FakeSite
from app.netlab.impairment import ImpairmentProxy
from app.protocol.messages import EventMsg, FeedbackModeMsg, StatusMsg


def _app(with_proxy: bool) -> tuple[FastAPI, DelayMonitor, FakeSite]:
    site = FakeSite(fps=200.0, trainees=("ann", "bob"))
    sent: list[FeedbackModeMsg] = []

    async def forward(msg: FeedbackModeMsg) -> None:
        sent.append(msg)

    monitor = DelayMonitor(send_feedback_mode=forward)
    monitor.sent = sent  # type: ignore[attr-defined]

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        comp = None
        if with_proxy:
            monitor.proxy = ImpairmentProxy("127.0.0.1", 9, preset("inter-city"))
            comp = ImpairmentComponent(monitor.proxy)
            await comp.start(site)
        await monitor.start(site)
        for i in range(60):  # 60 frames at once: deterministic content
            site.step(i, monitor.clock_ns())
        yield
        await monitor.stop()
        if comp is not None:
            await comp.stop()

    app = FastAPI(lifespan=lifespan)
    app.include_router(dashboard_router(monitor))
    return app, monitor, site


@pytest.fixture
def client(serve: Callable[..., Any]) -> Iterator[tuple[httpx.Client, DelayMonitor]]:
    app, monitor, _ = _app(with_proxy=True)
    served = serve(app)
    with httpx.Client(base_url=served.base_url, timeout=10) as c:
        yield c, monitor


def test_delays_json_has_every_trainee_and_stage(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, _ = client
    d = c.get("/api/delays").json()
    assert set(d["trainees"]) == {"ann", "bob"}
    m = d["trainees"]["ann"]["metrics"]
    assert m["track"]["median"] == pytest.approx(4.0) and m["draw"]["median"] == pytest.approx(8.0)
    assert m["feedback"]["count"] == 60 and m["command"]["count"] > 0 and m["loop"]["count"] > 0
    assert len(d["series"]["ann"]["frames"]["feedback"]) == 60
    assert d["mode"] == "coordinates" and d["link"]["settings"]["name"] == "inter-city"


def test_csv_export(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, _ = client
    r = c.get("/api/delays.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert sum(1 for x in rows if x["kind"] == "frame" and x["trainee"] == "ann") == 60


def test_link_presets_and_bad_settings_keep_the_old(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, monitor = client
    assert "poor-link" in c.get("/api/link").json()["presets"]
    r = c.post("/api/link", json={"preset": "china-japan"})
    assert r.status_code == 200 and r.json()["settings"]["name"] == "china-japan"
    assert monitor.proxy is not None and monitor.proxy.settings.down.delay_ms == 30.0
    for bad in ({"down": {"delay_ms": -1}}, {"up": {"bandwidth_kbit_s": 0}}, {"both": {"loss_pct": 120}}):
        r = c.post("/api/link", json=bad)
        assert r.status_code == 400 and r.json()["error"]
        assert monitor.proxy.settings.name == "china-japan"
    assert c.post("/api/link", json={"preset": "mars"}).status_code == 400
    assert c.post("/api/link", content=b"{not json", headers={"content-type": "application/json"}).status_code == 400
    r = c.post("/api/link", json={"down": {"delay_ms": 12}})
    assert r.status_code == 200
    assert monitor.proxy.settings.down.delay_ms == 12 and monitor.proxy.settings.up.delay_ms == 30


def test_feedback_mode_switch(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, monitor = client
    assert c.post("/api/feedback_mode", json={"mode": "images"}).json() == {"mode": "images"}
    assert monitor.sent[-1].mode == "images"  # type: ignore[attr-defined]
    r = c.post("/api/feedback_mode", json={"mode": "video"})
    assert r.status_code == 400 and "coordinates" in r.json()["error"]
    assert c.get("/api/feedback_mode").json() == {"mode": "images"}


def test_metrics_prometheus_text(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, _ = client
    r = c.get("/metrics")
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    text = r.text
    assert "# TYPE telecath_delay_ms summary" in text
    assert 'telecath_delay_ms{quantile="0.99",scope="trainee",stage="feedback",trainee="ann"}' in text
    assert 'telecath_link_delay_ms{direction="down"} 5.0' in text
    for line in text.splitlines():  # every sample line is "name{labels} value"
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            float(value)
            assert name.startswith("telecath_")
    # Prometheus's own parser reads it back: the families and their types
    families = {f.name: f for f in text_string_to_metric_families(text)}
    assert families["telecath_delay_ms"].type == "summary"
    assert families["telecath_frames"].type == "counter"
    assert families["telecath_link_delay_ms"].type == "gauge"
    p99 = [
        s.value
        for s in families["telecath_delay_ms"].samples
        if s.labels.get("trainee") == "ann" and s.labels.get("quantile") == "0.99"
    ]
    assert len(p99) >= 1 and all(v >= 0 for v in p99)


def test_dashboard_page_and_vendor_served(client: tuple[httpx.Client, DelayMonitor]) -> None:
    c, _ = client
    assert "uPlot.iife.min.js" in c.get("/dashboard").text
    assert c.get("/vendor/uPlot.iife.min.js").status_code == 200
    assert c.get("/vendor/../dashboard.py").status_code == 404
    assert "requestAnimationFrame" in c.get("/dashboard.js").text


def test_without_a_proxy_link_post_is_refused(serve: Callable[..., Any]) -> None:
    app, _, _ = _app(with_proxy=False)
    with httpx.Client(base_url=serve(app).base_url, timeout=10) as c:
        r = c.post("/api/link", json={"preset": "poor-link"})
        assert r.status_code == 409 and "--impair" in r.json()["error"]
        assert c.get("/api/link").json()["available"] is False


def test_monitor_handles_site_messages_without_client_names(arun: Callable[..., Any]) -> None:
    async def run() -> int:
        site = FakeSite()
        monitor = DelayMonitor()
        await monitor.start(site)

        class Plain:  # a subscriber view without on_browser_message: drawn reports come via on_message
            def __init__(self, m: DelayMonitor) -> None:
                self.m = m

            def on_telemetry(self, frame, raw):  # type: ignore[no-untyped-def]
                self.m.on_telemetry(frame, raw)

            def on_message(self, msg):  # type: ignore[no-untyped-def]
                self.m.on_message(msg)

        site.unsubscribe(monitor)
        site.subscribe(Plain(monitor))
        site.step(0, monitor.clock_ns())
        await monitor.stop()
        return monitor.tracker.snapshot(monitor.clock_ns())["trainees"]["browser"]["metrics"]["feedback"]["count"]

    assert arun(run()) == 1


def test_routes_can_be_guarded(serve: Callable[..., Any]) -> None:
    from fastapi import Depends, Header, HTTPException

    from app.netlab.dashboard import install_dashboard

    def instructor(x_key: str = Header(default="")) -> None:
        if x_key != "sesame":
            raise HTTPException(status_code=403, detail="instructors only")

    monitor = DelayMonitor()
    app = FastAPI()
    install_dashboard(app, monitor, dependencies=[Depends(instructor)])
    with httpx.Client(base_url=serve(app).base_url, timeout=10) as c:
        assert c.get("/api/delays").status_code == 403
        assert c.get("/api/delays", headers={"x-key": "sesame"}).status_code == 200


def test_dashboard_shows_holds_not_disarms(client: tuple[httpx.Client, DelayMonitor]) -> None:
    """The surgery site's hold and resume (events) and its status reach /api/delays as ``control``: a hold is
    counted as a hold, and only an armed -> disarmed status counts as a disarm."""
    c, monitor = client
    assert c.get("/api/delays").json()["control"]["holds"] == 0
    monitor.on_message(StatusMsg(t_ns=1, state={"armed": True, "holding": False}))
    monitor.on_message(EventMsg(kind="hold", detail="holding: link stalled 112 ms", t_ns=2))
    monitor.on_message(
        StatusMsg(t_ns=3, state={"armed": True, "holding": True, "hold_ms": 180.0, "holds_last_minute": 1})
    )
    ctl = c.get("/api/delays").json()["control"]
    assert ctl == ctl | {"armed": True, "holding": True, "hold_ms": 180.0, "holds": 1, "holds_last_minute": 1}
    assert ctl["disarms"] == 0 and ctl["last"] == "holding: link stalled 112 ms"
    monitor.on_message(EventMsg(kind="resume", detail="resumed after the link stalled 190 ms", t_ns=4))
    monitor.on_message(StatusMsg(t_ns=5, state={"armed": False, "holding": False, "disarm_reason": "link lost"}))
    ctl = c.get("/api/delays").json()["control"]
    assert not ctl["holding"] and ctl["hold_ms"] == 0.0 and ctl["disarms"] == 1 and not ctl["armed"]
    with pytest.raises(pydantic.ValidationError):  # junk never reaches the monitor: the typed status refuses it
        StatusMsg(t_ns=6, state={"armed": "yes", "holding": 3, "hold_ms": "x"})
    assert c.get("/api/delays").json()["control"]["disarms"] == 1
