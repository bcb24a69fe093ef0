"""Target branches projected into the chart, recorded per session, and used by the metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.interfaces import ManipulatorLimits
from app.protocol.messages import HelloMsg
from app.recording.export import session_metrics, session_targets
from app.recording.recorder import Recorder, open_recording
from app.sessions.registry import SessionRegistry
from app.sessions.service import SessionService
from app.sessions.targets import branch_targets_px
from app.sim.world import SimWorld


def test_branches_project_into_the_chart_where_the_simulator_draws_them(tmp_path: Path) -> None:
    world = SimWorld(cameras=("front",))
    models = world.hello_camera_models()
    targets = branch_targets_px(world.phantom_name, models["front"])
    assert {"left_subclavian", "left_common_carotid", "brachiocephalic"} <= set(targets)
    w, h = models["front"]["size"]
    for line in targets.values():
        p = np.asarray(line)
        assert (p[:, 0] >= 0).all() and (p[:, 0] < w).all() and (p[:, 1] >= 0).all() and (p[:, 1] < h).all()
    # Unknown phantom or camera: no targets (the metric stays empty), no error.
    assert branch_targets_px("no-such-phantom", models["front"]) == {}
    assert branch_targets_px(world.phantom_name, {}) == {}


def test_service_records_targets_and_metrics_use_them(tmp_path: Path) -> None:
    world = SimWorld(cameras=("front",))
    rec = Recorder(tmp_path / "r.sqlite")
    svc = SessionService(SessionRegistry(), ManipulatorLimits(), "http://x", recorder=rec)
    s, _ = svc.create("A", 0)
    hello = HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=30.0,
        camera_models=world.hello_camera_models(),
        phantom=world.phantom_name,
    )
    svc.on_hello(hello, 1)
    goal = svc.targets["left_subclavian"][-1]
    rec.telemetry(s.session_id, 0, 0, (10.0, 10.0), 0.0, False, b"")
    rec.telemetry(s.session_id, 2_000_000_000, 1, goal, 0.0, False, b"")
    rec.close()
    db = open_recording(tmp_path / "r.sqlite")
    assert set(session_targets(db, s.session_id)) == set(svc.targets)
    m = session_metrics(db, s.session_id)
    db.close()
    assert m.time_to_branch_s["left_subclavian"] == 2.0
    assert m.time_to_branch_s["brachiocephalic"] is None
