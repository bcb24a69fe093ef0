"""The assembled operation site (as `telecath operation-site` and `demo` build it): components, dashboard guard."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import httpx

from app.operation_site.assemble import build_operation_app
from app.operation_site.settings import OperationSettings

KEY = "instructor-key-for-tests-0123"


def test_dashboard_data_is_for_instructors(
    surgery: Callable[..., Any], serve: Callable[..., Any], link_token: str, wait: Callable[..., Any]
) -> None:
    s = surgery()
    settings = OperationSettings(link_token=link_token, surgery_url=s.ws_url, port=0, instructor_key=KEY)
    args = argparse.Namespace(impair="china-japan", no_3d=True, scene_port=0, wiimote="none", igtl_port=None)
    o = serve(build_operation_app(settings, args))
    wait(lambda: o.site.link.up, 10, "the link through the impairment proxy")
    assert set(o.site.status()["components"]) >= {"delay", "link-impairment"}
    _, links = o.site.sessions.create("A", 0)
    tok = {role: link.split("#join=")[1] for role, link in links.items()}
    with httpx.Client(base_url=o.base_url, timeout=5) as api:
        assert api.get("/dashboard").status_code == 200  # the page itself holds no data
        assert api.get("/api/delays").status_code == 401
        assert api.get("/metrics").status_code == 401
        assert api.get("/api/delays", headers={"Authorization": f"Bearer {tok['trainee']}"}).status_code == 403
        assert api.get("/api/delays", headers={"Authorization": f"Bearer {tok['instructor']}"}).status_code == 200
        link = api.get("/api/link", headers={"Authorization": f"Bearer {KEY}"}).json()
        assert link["available"] and link["settings"]["up"]["delay_ms"] > 0
        r = api.post("/api/link", json={"preset": "nowhere"}, headers={"Authorization": f"Bearer {KEY}"})
        assert r.status_code == 400 and "unknown link preset" in r.text
        views = api.get("/api/views", headers={"Authorization": f"Bearer {tok['observer']}"})
        assert views.json() == {"dashboard": "/dashboard"}
