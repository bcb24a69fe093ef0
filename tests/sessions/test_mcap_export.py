"""`telecath sessions export ID --format mcap`: the file opens in the `mcap` reader with every channel, and each
channel's count, times and values agree with the SQLite recording it came from."""

from __future__ import annotations

import base64
import json
import math
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from app.cli import main
from app.protocol.messages import HelloMsg
from app.protocol.telemetry import Manip, Relay, Stages, Telemetry, decode_telemetry, encode_telemetry, quantise_shape
from app.recording.export import export_mcap, session_metrics, session_rows
from app.recording.recorder import Recorder, open_recording
from app.sessions.mcap_export import TOPICS, map_session

S = 1_000_000_000
MS = 1_000_000
SID = "s1"
OFFSET = 7 * S  # operation clock = surgery clock + 7 s
# left camera -> world: a quarter turn about z and a shift (mm)
T_WORLD_LEFT = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, -20.0], [0.0, 0.0, 1.0, 300.0], [0, 0, 0, 1.0]])
PNG_1x1 = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNgAAAAAgABc3UBGAAAAABJRU5ErkJggg=="
)

SCHEMAS = {
    "/chart": "foxglove.CompressedImage",
    "/tip/2d": "foxglove.ImageAnnotations",
    "/tip/3d": "foxglove.PoseInFrame",
    "/catheter/shape": "foxglove.SceneUpdate",
    "/phantom": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
    "/force": "telecath.Force",
    "/manipulator": "telecath.ManipulatorState",
    "/commands": "telecath.Command",
    "/events": "foxglove.Log",
    "/delays": "telecath.Delays",
}


def _hello() -> HelloMsg:
    return HelloMsg(
        site="surgery",
        image_size=(640, 480),
        fps=30.0,
        cameras=("front", "left", "right"),
        limits={"max_force_n": 2.0},
        camera_models={"left": {"T_world_camera": T_WORLD_LEFT.reshape(-1).tolist()}},
        phantom="eve_arch",
    )


def record(path: Path, n: int = 40) -> None:
    """A session as the operation site records it: hello, targets and chart events, relayed frames (2 before
    the clock sync, 2D-only ones, lost tips, one corrupt), commands (accepted, refused, stop), events on both
    clocks."""
    rec = Recorder(path)
    rec.start_session(SID, "Class A, trainee 3", OFFSET + 1 * S)
    rec.event(SID, OFFSET + 1 * S, "hello", _hello().model_dump(mode="json"))
    rec.event(SID, OFFSET + 1 * S, "targets", {"left_subclavian": [[10.0, 20.0], [12.0, 24.0]]})
    rec.event(SID, OFFSET + 1 * S, "chart", {"width": 1, "height": 1, "png_b64": base64.b64encode(PNG_1x1).decode()})
    for k in range(n):
        t_cap = 2 * S + k * 33 * MS
        t_recv = t_cap + OFFSET + 20 * MS
        lost = k % 10 == 3
        three_d = k % 4 != 1
        pts = np.stack([np.linspace(0, 30, 12), np.full(12, 5.0), 200 + np.linspace(0, 4, 12) + k], axis=1)
        f = Telemetry(
            frame_id=k,
            t_capture_ns=t_cap,
            t_processed_ns=t_cap + 4 * MS,
            t_sent_ns=t_cap + 9 * MS,
            tip_px=None if lost else (100.0 + k, 50.0),
            speed_px_s=3.0,
            moving=True,
            force_n=0.05 * k,
            tip_mm=tuple(float(x) for x in pts[-1]) if three_d else None,
            shape=quantise_shape(pts) if three_d and k % 8 != 0 else None,
            stages=Stages(t_cap + 7 * MS),
            manip=Manip(depth_mm=k * 0.5, rotation_deg=2.0 * k, last_command_seq=k // 5, t_last_command_applied_ns=0),
            relay=Relay(t_recv, t_recv + MS, OFFSET, 500_000 if k >= 2 else -1),
        )
        raw = b"\x01\x01junk" if k == 17 else encode_telemetry(f)
        rec.telemetry(
            SID,
            t_recv,
            k,
            f.tip_px,
            f.speed_px_s,
            True,
            raw,
            force_n=f.force_n,
            depth_mm=f.manip.depth_mm if k % 6 else None,  # some frames without a manipulator state
            rotation_deg=f.manip.rotation_deg,
            delay_ms=20.0 + 9 if k >= 2 else None,
        )
        if k % 7 == 0:
            rec.command(SID, t_recv + 5 * MS, "p1", "command", 1.5, -3.0, k, True)
    rec.command(SID, OFFSET + 2 * S + 100 * MS, "p2", "command", 9.0, 0.0, 99, False, "not the controller")
    rec.command(SID, OFFSET + 2 * S + 200 * MS, "p1", "stop", None, None, 100, True, "operator stop")
    rec.event(SID, OFFSET + 2 * S + 300 * MS, "control.take", {"by": "p1", "target": None})
    rec.event(SID, 2 * S + 400 * MS, "surgery.stop", "force limit")  # surgery-site clock
    rec.event(SID, OFFSET + 2 * S + 500 * MS, "chart", {"png_b64": "@@not base64@@"})  # corrupt: skipped
    rec.close()


def read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, int, Any]]], dict[str, dict[str, str]]]:
    """(schema name per topic, [(log_time, publish_time, decoded)] per topic, metadata) via the mcap reader."""
    schemas: dict[str, str] = {}
    msgs: dict[str, list[tuple[int, int, Any]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            schemas[channel.topic] = schema.name
            msgs.setdefault(channel.topic, []).append((message.log_time, message.publish_time, decoded))
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts == {t: len(v) for t, v in msgs.items()}  # the index agrees with the messages
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return schemas, msgs, meta


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Any]:
    d = tmp_path_factory.mktemp("mcap")
    db = d / "rec.sqlite"
    record(db)
    out = d / "s1.mcap"
    assert main(["sessions", "export", SID, "--db", str(db), "--format", "mcap", "--out", str(out)]) == 0
    return db, out, read_mcap(out)


def _one(db: sqlite3.Connection, sql: str) -> int:
    return int(db.execute(sql, (SID,)).fetchone()[0])


def test_every_channel_with_foxglove_schemas_and_counts_from_sqlite(exported: Any) -> None:
    db_path, out, (schemas, msgs, meta) = exported
    assert set(schemas) == set(TOPICS) and schemas == SCHEMAS
    db = open_recording(db_path)
    frames = _one(db, "SELECT COUNT(*) FROM telemetry WHERE session_id = ?")
    decoded = [decode_telemetry(bytes(r[1])) for r in db.execute("SELECT frame_id, raw FROM telemetry") if r[0] != 17]
    want = {
        "/tip/2d": frames,
        "/delays": frames,
        "/force": _one(db, "SELECT COUNT(*) FROM telemetry WHERE session_id = ? AND force_n IS NOT NULL"),
        "/manipulator": _one(db, "SELECT COUNT(*) FROM telemetry WHERE session_id = ? AND depth_mm IS NOT NULL"),
        "/tip/3d": sum(1 for f in decoded if f.tip_mm is not None or f.shape is not None),
        "/catheter/shape": sum(1 for f in decoded if f.shape is not None),
        "/commands": _one(db, "SELECT COUNT(*) FROM commands WHERE session_id = ?"),
        "/events": _one(
            db, "SELECT COUNT(*) FROM events WHERE session_id = ? AND kind NOT IN ('hello', 'targets', 'chart')"
        ),
        "/chart": 1,  # the corrupt chart record is skipped
        "/phantom": 1,
        "/tf": 1,
    }
    assert {t: len(v) for t, v in msgs.items()} == want
    assert len(decoded) == frames - 1 and meta["telecath.session"]["frames_undecodable"] == "1"
    assert meta["telecath.counts"] == {t: str(n) for t, n in want.items()}
    assert json.loads(meta["telecath.metrics"]["json"]) == json.loads(json.dumps(session_metrics(db, SID).as_dict()))
    assert json.loads(meta["telecath.hello"]["json"])["phantom"] == "eve_arch"
    assert "left_subclavian" in meta["telecath.targets"]["json"]
    assert meta["telecath.session"]["clock_sync"] == "relay offsets"
    db.close()
    assert not out.with_name(out.name + ".partial").exists()


def test_times_are_on_the_capture_clock(exported: Any) -> None:
    db_path, _, (_, msgs, _) = exported
    db = open_recording(db_path)
    recorded = {
        r[0]: (r[1], decode_telemetry(bytes(r[2])) if r[0] != 17 else None)
        for r in db.execute("SELECT frame_id, t_ns, raw FROM telemetry")
    }
    for log_time, publish_time, m in msgs["/delays"]:
        t_recv, f = recorded[m.frame_id]
        assert publish_time == t_recv - OFFSET  # received, mapped onto the capture clock
        assert log_time == (f.t_capture_ns if f is not None else t_recv - OFFSET)
        assert m.timestamp.ToNanoseconds() == log_time
    # commands (operation clock) move by the offset; surgery events keep their time
    cmd_times = sorted(t for t, _, _ in msgs["/commands"])
    assert cmd_times == sorted(int(r[0]) - OFFSET for r in db.execute("SELECT t_ns FROM commands"))
    events = {m.name: t for t, _, m in msgs["/events"]}
    assert events == {"control.take": 2 * S + 300 * MS, "surgery.stop": 2 * S + 400 * MS}
    # everything in log-time order, the chart no later than the first frame
    all_times = [t for v in msgs.values() for t, _, _ in v]
    assert msgs["/chart"][0][0] <= min(all_times)
    db.close()


def test_values_match_the_recording(exported: Any) -> None:
    db_path, _, (_, msgs, _) = exported
    db = open_recording(db_path)
    rows = {int(r["frame_id"]): r for r in db.execute("SELECT * FROM telemetry")}
    for _, _, m in msgs["/force"]:
        assert m.force_n == pytest.approx(rows[m.frame_id]["force_n"])
    for _, _, m in msgs["/manipulator"]:
        r = rows[m.frame_id]
        seq = -1 if m.frame_id == 17 else m.frame_id // 5  # the corrupt frame: the recorder's columns only
        assert (m.depth_mm, m.rotation_deg, m.last_command_seq) == (r["depth_mm"], r["rotation_deg"], seq)
    lost = [m for _, _, m in msgs["/tip/2d"] if not m.circles]
    assert len(lost) == sum(1 for r in rows.values() if r["tip_x"] is None)
    for _, _, m in msgs["/tip/2d"]:
        for c in m.circles:
            assert c.position.y == 50.0
    d = {m.frame_id: m for _, _, m in msgs["/delays"]}
    assert (d[5].track_ms, d[5].reconstruct_ms, d[5].send_ms) == pytest.approx((4.0, 3.0, 2.0))
    assert (d[5].net_so_ms, d[5].relay_ms) == pytest.approx((11.0, 1.0))
    assert d[5].capture_to_operation_ms == pytest.approx(29.0) and d[5].clock_offset_error_ms == 0.5
    assert math.isnan(d[0].net_so_ms) and math.isnan(d[0].capture_to_operation_ms)  # before the clock sync
    assert d[0].track_ms == pytest.approx(4.0) and d[0].relay_ms == pytest.approx(
        1.0
    )  # surgery/relay stages: no sync needed
    assert math.isnan(d[17].track_ms)  # the corrupt frame: only the recorder's columns
    # 3D: metres, world frame, the pose's x axis along the catheter's last segment
    raw = {int(r["frame_id"]): bytes(r["raw"]) for r in rows.values() if r["frame_id"] != 17}
    for _, _, pose in msgs["/tip/3d"]:
        assert pose.frame_id == "world"
    shapes = [m.entities[0] for _, _, m in msgs["/catheter/shape"]]
    assert all(e.id == "catheter" and e.frame_id == "world" for e in shapes)
    t_by_frame = {int(r[0]): int(r[1]) for r in db.execute("SELECT frame_id, t_ns FROM telemetry")}
    k = next(k for k in sorted(raw) if decode_telemetry(raw[k]).shape is not None)
    f = decode_telemetry(raw[k])
    tip_world = T_WORLD_LEFT[:3, :3] @ np.asarray(f.tip_mm) + T_WORLD_LEFT[:3, 3]
    pose = next(p for t, _, p in msgs["/tip/3d"] if t == f.t_capture_ns)
    p = pose.pose.position
    assert (p.x, p.y, p.z) == pytest.approx(tuple(tip_world / 1000), abs=1e-6)
    o = pose.pose.orientation
    x_axis = np.array([1 - 2 * (o.y**2 + o.z**2), 2 * (o.x * o.y + o.z * o.w), 2 * (o.x * o.z - o.y * o.w)])
    sh = f.shape.points_mm @ T_WORLD_LEFT[:3, :3].T  # type: ignore[union-attr]
    seg = sh[-1] - sh[-2]
    assert x_axis == pytest.approx(seg / np.linalg.norm(seg), abs=1e-6)
    line = next(e for e in shapes if e.timestamp.ToNanoseconds() == f.t_capture_ns).lines[0]
    assert len(line.points) == 12
    assert t_by_frame[k] - OFFSET > f.t_capture_ns
    # the phantom mesh as a scene entity in world metres
    phantom = msgs["/phantom"][0][2].entities[0]
    assert phantom.id == "phantom" and phantom.frame_id == "world"
    tri = phantom.triangles[0]
    assert len(tri.indices) % 3 == 0 and max(tri.indices) < len(tri.points) > 1000
    chart = msgs["/chart"][0][2]
    assert chart.format == "png" and bytes(chart.data) == PNG_1x1
    db.close()


def test_without_hello_or_clock_sync(tmp_path: Path) -> None:
    """A recording without a hello (no camera pose, no phantom) and never synchronised still exports: 3D in the
    left camera's frame, no /phantom or /tf, operation-site times taken as they are (and said so)."""
    db = tmp_path / "bare.sqlite"
    rec = Recorder(db)
    rec.start_session("b", "bare", 0)
    for k in range(5):
        f = Telemetry(k, 10 * S + k * MS, 10 * S + k * MS, 10 * S + k * MS, (1.0, 2.0), 0.0, False, tip_mm=(1, 2, 3))
        rec.telemetry("b", 20 * S + k * MS, k, f.tip_px, 0.0, False, encode_telemetry(f))
    rec.close()
    conn = open_recording(db)
    exp = map_session(session_rows(conn, "b"))
    conn.close()
    assert exp.counts == {"/tip/2d": 5, "/tip/3d": 5, "/delays": 5}
    assert exp.metadata["telecath.session"]["clock_sync"].startswith("none")
    pose = next(m.message for m in exp.messages if m.topic == "/tip/3d")
    assert pose.frame_id == "left_camera" and pose.pose.position.z == pytest.approx(0.003)
    assert [m.publish_time_ns for m in exp.messages if m.topic == "/delays"] == [20 * S + k * MS for k in range(5)]


def test_cli_errors_and_no_mesh(exported: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db_path, _, _ = exported
    assert main(["sessions", "export", SID, "--db", str(db_path), "--format", "mcap"]) == 2
    assert "--out FILE" in capsys.readouterr().err
    assert main(["sessions", "export", "nope", "--db", str(db_path), "--format", "mcap", "--out", "x.mcap"]) == 2
    assert "no session 'nope'" in capsys.readouterr().err
    out = tmp_path / "small.mcap"
    conn = open_recording(db_path)
    exp = export_mcap(conn, SID, out, mesh=False)
    conn.close()
    assert "/phantom" not in exp.counts
    assert set(read_mcap(out)[1]) == set(TOPICS) - {"/phantom"}


def test_bad_hello_and_unknown_phantom_still_export(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A recorded hello whose camera pose is not rigid and whose phantom file is not on this machine: the
    export keeps the frames (3D in the left camera's frame), leaves the mesh out and says why."""
    db = tmp_path / "odd.sqlite"
    rec = Recorder(db)
    rec.start_session("o", "odd", 0)
    hello = _hello().model_dump(mode="json")
    hello["camera_models"] = {"left": {"T_world_camera": [2.0] * 16}}
    hello["phantom"] = str(tmp_path / "missing_phantom.json")
    rec.event("o", 0, "hello", hello)
    f = Telemetry(1, S, S, S, (1.0, 2.0), 0.0, False, tip_mm=(1.0, 2.0, 3.0))
    rec.telemetry("o", 2 * S, 1, f.tip_px, 0.0, False, encode_telemetry(f))
    rec.close()
    out = tmp_path / "odd.mcap"
    with caplog.at_level("WARNING", logger="telecath.sessions.export"):
        assert main(["sessions", "export", "o", "--db", str(db), "--format", "mcap", "--out", str(out)]) == 0
    assert "missing_phantom" in caplog.text
    _, msgs, meta = read_mcap(out)
    assert set(msgs) == {"/tip/2d", "/tip/3d", "/delays"}
    assert msgs["/tip/3d"][0][2].frame_id == "left_camera" and meta["telecath.session"]["frame_3d"] == "left_camera"


def test_unwritable_out_is_a_clear_error(exported: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db_path, _, _ = exported
    for fmt in ("mcap", "parquet"):
        bad = tmp_path / "no" / "such" / f"dir.{fmt}"
        args = ["sessions", "export", SID, "--db", str(db_path), "--format", fmt, "--out", str(bad), "--no-mesh"]
        assert main(args if fmt == "mcap" else args[:-1]) == 2
        err = capsys.readouterr().err
        assert f"cannot write {bad}" in err and "choose another --out" in err
        assert not bad.parent.exists()
