"""A recorded session as typed MCAP channels for Foxglove (docs/foxglove.md): the pure mapping of recording rows
to protobuf messages. :mod:`app.sessions.mcap_writer` writes them; :func:`app.recording.export.session_rows`
reads the rows from SQLite (which stays the crash-safe store: MCAP is an export, never the recording).

Channels (topic: schema; one message per ...):

===================  ==========================  ==========================================================
``/chart``           foxglove.CompressedImage    recorded navigation chart (PNG of the Canny edges)
``/tip/2d``          foxglove.ImageAnnotations   telemetry frame: a circle at the tracked tip (none when lost)
``/tip/3d``          foxglove.PoseInFrame        frame with a 3D tip (TIP3D, else the SHAPE's last point)
``/catheter/shape``  foxglove.SceneUpdate        frame with a SHAPE: the centerline as a line strip
``/phantom``         foxglove.SceneUpdate        once: the phantom mesh as a triangle list (scene entity)
``/tf``              foxglove.FrameTransform     once: ``world`` -> ``left_camera`` (when the hello has it)
``/force``           telecath.Force              frame with a recorded force
``/manipulator``     telecath.ManipulatorState   frame with a recorded manipulator state (depth, rotation)
``/commands``        telecath.Command            recorded command or stop (accepted or refused, and why)
``/events``          foxglove.Log                recorded event (stops, control changes, ...), except the
                                                 ``hello``/``targets``/``chart`` records, which become
                                                 metadata and ``/chart``
``/delays``          telecath.Delays             telemetry frame: recorded delay and the site-side stages
                                                 (``track``, ``reconstruct``, ``send``, ``net_so``, ``relay``:
                                                 :func:`app.net.delay_stats.stage_delays_ms`)
===================  ==========================  ==========================================================

**Clock.** Every ``log_time`` (and every message's ``timestamp``) is on the *capture clock*: the surgery site's
monotonic clock, on which ``t_capture_ns`` is taken. A telemetry frame is logged at its capture instant; its
``publish_time`` is when the operation site received it, mapped onto the capture clock. Times recorded on the
operation site (frame receipt, commands, control events) are mapped with the clock-sync offset each relayed
frame carries (``RELAY.offset_ns``: ``t_operation = t_surgery + offset``), the last synchronised one at or
before that time (the first one before it). Surgery-site events (``surgery.*``) are already on the capture
clock. Without any synchronised frame the offset is taken as 0 and the metadata says ``clock_sync: none``.
Monotonic clocks start at boot: Foxglove shows these times as dates in early 1970, with correct spacing.

**Units.** 3D channels are in metres (Foxglove's unit) in the phantom's ``world`` frame when the recorded hello
carries the left camera's ``T_world_camera``, else in the ``left_camera`` frame. 2D channels are chart pixels;
``telecath.*`` fields name their units.

Pure: no I/O; numpy and protobuf objects only.
"""

from __future__ import annotations

import base64
import bisect
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive

from app.errors import ProtocolError
from app.igtl.frames import quaternion_xyzw_from_matrix, rotation_z_to, t_world_camera_from_hello, tip_direction
from app.net.delay_stats import telemetry_stage_delays_ms
from app.protocol.telemetry import Telemetry, decode_telemetry
from app.sessions.mcap_schemas import Command, Delays, Force, ManipulatorState

__all__ = [
    "TOPICS",
    "CommandRow",
    "EventRow",
    "McapExport",
    "McapMessage",
    "SessionRows",
    "TelemetryRow",
    "map_session",
]

TOPICS = (
    "/chart",
    "/tip/2d",
    "/tip/3d",
    "/catheter/shape",
    "/phantom",
    "/tf",
    "/force",
    "/manipulator",
    "/commands",
    "/events",
    "/delays",
)
META_EVENTS = ("hello", "targets", "chart")  # recorded as events, exported as metadata (and /chart)
_NAN = float("nan")
_MM = 1e-3  # mm -> m
# Rotation taking +x (the axis Foxglove draws a pose's arrow along) onto +z: then rotation_z_to(d) onto d.
_X_TO_Z = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True, slots=True)
class TelemetryRow:
    """One recorded frame: ``t_ns`` = operation-site receipt, the recorder's columns and the relayed bytes."""

    t_ns: int
    frame_id: int
    tip_x: float | None
    tip_y: float | None
    speed_px_s: float | None
    moving: bool
    force_n: float | None
    depth_mm: float | None
    rotation_deg: float | None
    delay_ms: float | None
    raw: bytes


@dataclass(frozen=True, slots=True)
class CommandRow:
    t_ns: int  # operation-site clock
    participant: str
    kind: str
    insert_mm_s: float | None
    rotate_deg_s: float | None
    seq: int | None
    accepted: bool
    reason: str


@dataclass(frozen=True, slots=True)
class EventRow:
    t_ns: int  # operation-site clock, except ``surgery.*`` events (surgery-site clock)
    kind: str
    detail: str  # as recorded: JSON or plain text


@dataclass(frozen=True, slots=True)
class SessionRows:
    session_id: str
    name: str
    created_ns: int
    ended_ns: int | None
    telemetry: Sequence[TelemetryRow]
    commands: Sequence[CommandRow] = ()
    events: Sequence[EventRow] = ()


@dataclass(frozen=True, slots=True)
class McapMessage:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: Any  # a protobuf message


@dataclass(frozen=True, slots=True)
class McapExport:
    """Messages in ``log_time`` order, metadata records (name -> str map) and the message count per topic."""

    messages: list[McapMessage]
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int] = field(default_factory=dict)


class _Clock:
    """Operation-site times -> capture (surgery-site) clock, from the offsets the relayed frames carry."""

    def __init__(self, frames: Sequence[tuple[int, Telemetry | None]]) -> None:
        pts = [
            (t, f.relay.offset_ns)
            for t, f in frames
            if f is not None and f.relay is not None and f.relay.offset_error_ns >= 0
        ]
        pts.sort()
        self._t = [t for t, _ in pts]
        self._off = [o for _, o in pts]
        self.synced = bool(pts)
        self.clamped = 0

    def offset_at(self, t_operation_ns: int) -> int:
        if not self._t:
            return 0
        i = bisect.bisect_right(self._t, t_operation_ns) - 1
        return self._off[max(i, 0)]

    def capture(self, t_operation_ns: int) -> int:
        return self.nonneg(t_operation_ns - self.offset_at(t_operation_ns))

    def nonneg(self, t: int) -> int:
        if t < 0:  # MCAP times are unsigned: a time before the capture clock's zero is clamped (and counted)
            self.clamped += 1
            return 0
        return t


def _color(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


def _stamp(msg: Any, t_ns: int) -> Any:
    msg.timestamp.FromNanoseconds(t_ns)
    return msg


def _opt(v: float | None) -> float:
    return _NAN if v is None else float(v)


def _points(p: npt.NDArray[np.float64]) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in p]


def _force_color(force_n: float | None, max_force_n: float) -> Color:
    """Green -> yellow -> red with the contact force over the limit, as the 3D view colours its tip."""
    if force_n is None or not math.isfinite(force_n):
        return _color(0.2, 0.8, 0.2)
    s = min(max(force_n / max_force_n, 0.0), 1.0) if max_force_n > 0 else 0.0
    return _color(min(1.0, 2 * s), min(1.0, 2 * (1 - s)), 0.1)


def _level(kind: str) -> int:
    k = kind.lower()
    if "emergency" in k or "fail" in k or "error" in k:
        return int(Log.Level.ERROR)
    if "stop" in k or "refus" in k or "limit" in k:
        return int(Log.Level.WARNING)
    return int(Log.Level.INFO)


def _detail(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def _hello(events: Sequence[EventRow]) -> dict[str, Any] | None:
    for e in reversed(events):
        if e.kind == "hello":
            d = _detail(e.detail)
            return d if isinstance(d, dict) else None
    return None


def map_session(
    rows: SessionRows,
    mesh: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    metrics: dict[str, Any] | None = None,
) -> McapExport:
    """Map one session's rows to MCAP messages. ``mesh`` = (vertices (V, 3) mm world, faces (F, 3)) of the
    phantom, ``metrics`` = the trainee metrics (stored as metadata)."""
    decoded: list[Telemetry | None] = []
    undecodable = 0
    for r in rows.telemetry:
        try:
            decoded.append(decode_telemetry(r.raw))
        except ProtocolError:
            decoded.append(None)
            undecodable += 1
    clock = _Clock([(r.t_ns, f) for r, f in zip(rows.telemetry, decoded, strict=True)])

    hello = _hello(rows.events)
    t_world_left = None
    if hello is not None:
        try:
            t_world_left = t_world_camera_from_hello(hello.get("camera_models") or {})
        except ProtocolError:
            t_world_left = None
    frame3d = "world" if t_world_left is not None else "left_camera"
    max_force = float((hello or {}).get("limits", {}).get("max_force_n", 2.0) or 2.0)  # ManipulatorLimits default

    out: list[McapMessage] = []

    def add(topic: str, t_log: int, msg: Any, t_pub: int | None = None) -> None:
        out.append(McapMessage(topic, t_log, t_log if t_pub is None else t_pub, msg))

    t_first = (
        min(
            (clock.nonneg(f.t_capture_ns) if f is not None else clock.capture(r.t_ns))
            for r, f in zip(rows.telemetry, decoded, strict=True)
        )
        if rows.telemetry
        else clock.capture(rows.created_ns)
    )

    # once: the phantom and the camera's place in the world
    if mesh is not None:
        v = np.asarray(mesh[0], dtype=np.float64) * _MM
        faces = np.asarray(mesh[1], dtype=np.int64)
        tri = TriangleListPrimitive(color=_color(0.85, 0.3, 0.3, 0.3))
        tri.pose.orientation.w = 1.0
        tri.points.extend(_points(v))
        tri.indices.extend(faces.reshape(-1).tolist())
        ent = _stamp(SceneEntity(frame_id="world", id="phantom"), t_first)
        ent.triangles.append(tri)
        ent.metadata.add(key="phantom", value=str((hello or {}).get("phantom", "")) or "eve_arch")
        add("/phantom", t_first, SceneUpdate(entities=[ent]))
    if t_world_left is not None:
        tf = _stamp(FrameTransform(parent_frame_id="world", child_frame_id="left_camera"), t_first)
        tx, ty, tz = (t_world_left[:3, 3] * _MM).tolist()
        tf.translation.x, tf.translation.y, tf.translation.z = tx, ty, tz
        qx, qy, qz, qw = quaternion_xyzw_from_matrix(t_world_left[:3, :3])
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = qx, qy, qz, qw
        add("/tf", t_first, tf)

    # telemetry
    for r, f in zip(rows.telemetry, decoded, strict=True):
        t_pub = clock.capture(r.t_ns)
        t = clock.nonneg(f.t_capture_ns) if f is not None else t_pub
        ann = _stamp(ImageAnnotations(), t)
        if r.tip_x is not None and r.tip_y is not None:
            c = _stamp(CircleAnnotation(diameter=12.0, thickness=2.0), t)
            c.position.x, c.position.y = float(r.tip_x), float(r.tip_y)
            c.outline_color.CopyFrom(_color(1.0, 0.3, 0.0))
            ann.circles.append(c)
        add("/tip/2d", t, ann, t_pub)

        shape_cam = f.shape.points_mm if f is not None and f.shape is not None and len(f.shape.q) else None
        tip_cam: npt.NDArray[np.float64] | None = None
        if f is not None and f.tip_mm is not None and all(math.isfinite(x) for x in f.tip_mm):
            tip_cam = np.asarray(f.tip_mm, dtype=np.float64)
        elif shape_cam is not None:
            tip_cam = shape_cam[-1]
        to_out = t_world_left if t_world_left is not None else np.eye(4)
        shape = None if shape_cam is None else shape_cam @ to_out[:3, :3].T + to_out[:3, 3]
        if tip_cam is not None:
            tip = to_out[:3, :3] @ tip_cam + to_out[:3, 3]
            pose = _stamp(PoseInFrame(frame_id=frame3d), t)
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (tip * _MM).tolist()
            d = tip_direction(shape) if shape is not None else None
            rot = rotation_z_to(d) @ _X_TO_Z if d is not None else np.eye(3)
            q = quaternion_xyzw_from_matrix(rot)
            o = pose.pose.orientation
            o.x, o.y, o.z, o.w = q
            add("/tip/3d", t, pose, t_pub)
        if shape is not None:
            ent = _stamp(SceneEntity(frame_id=frame3d, id="catheter"), t)
            line = LinePrimitive(type=LinePrimitive.Type.LINE_STRIP, thickness=2.0, scale_invariant=True)
            line.pose.orientation.w = 1.0
            line.color.CopyFrom(_color(1.0, 0.55, 0.0))
            line.points.extend(_points(shape * _MM))
            ent.lines.append(line)
            sphere = SpherePrimitive(color=_force_color(r.force_n, max_force))
            sphere.pose.orientation.w = 1.0
            px, py, pz = (shape[-1] * _MM).tolist()
            sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = px, py, pz
            sphere.size.x = sphere.size.y = sphere.size.z = 0.002
            ent.spheres.append(sphere)
            add("/catheter/shape", t, SceneUpdate(entities=[ent]), t_pub)

        if r.force_n is not None:
            add("/force", t, _stamp(Force(frame_id=r.frame_id, force_n=float(r.force_n)), t), t_pub)
        if r.depth_mm is not None:
            m = f.manip if f is not None else None
            add(
                "/manipulator",
                t,
                _stamp(
                    ManipulatorState(
                        frame_id=r.frame_id,
                        depth_mm=float(r.depth_mm),
                        rotation_deg=_opt(r.rotation_deg),
                        last_command_seq=m.last_command_seq if m is not None else -1,
                        speed_px_s=_opt(r.speed_px_s),
                        moving=bool(r.moving),
                    ),
                    t,
                ),
                t_pub,
            )
        rel = f.relay if f is not None else None
        stages = telemetry_stage_delays_ms(f) if f is not None else {}
        dl = Delays(
            frame_id=r.frame_id,
            capture_to_operation_ms=_opt(r.delay_ms),
            track_ms=stages.get("track", _NAN),
            reconstruct_ms=stages.get("reconstruct", _NAN),
            send_ms=stages.get("send", _NAN),
            net_so_ms=stages.get("net_so", _NAN),
            relay_ms=stages.get("relay", _NAN),
            clock_offset_error_ms=rel.offset_error_ns / 1e6 if rel is not None and rel.offset_error_ns >= 0 else _NAN,
        )
        add("/delays", t, _stamp(dl, t), t_pub)

    # commands and events
    for c in rows.commands:
        t = clock.capture(c.t_ns)
        cmd = Command(
            participant=c.participant,
            kind=c.kind,
            insert_mm_s=_opt(c.insert_mm_s) if c.kind != "stop" else 0.0,
            rotate_deg_s=_opt(c.rotate_deg_s) if c.kind != "stop" else 0.0,
            seq=-1 if c.seq is None else int(c.seq),
            accepted=bool(c.accepted),
            reason=c.reason or "",
        )
        add("/commands", t, _stamp(cmd, t))
    chart_seen = False
    for e in rows.events:
        surgery = e.kind.startswith("surgery.")
        t = clock.nonneg(e.t_ns) if surgery else clock.capture(e.t_ns)
        if e.kind == "chart":
            d = _detail(e.detail)
            if isinstance(d, dict) and isinstance(d.get("png_b64"), str):
                img = CompressedImage(frame_id=str(d.get("camera", "front")), format="png")
                try:
                    img.data = base64.b64decode(d["png_b64"], validate=True)
                except ValueError:
                    continue
                # the chart is the backdrop of the whole session: logged no later than the first frame
                t_chart = min(t, t_first) if not chart_seen else t
                add("/chart", t_chart, _stamp(img, t_chart))
                chart_seen = True
            continue
        if e.kind in META_EVENTS:
            continue
        log = Log(level=_level(e.kind), name=e.kind, message=e.detail)  # type: ignore[arg-type]
        add("/events", t, _stamp(log, t))

    out.sort(key=lambda m: m.log_time_ns)  # stable: same-time messages keep their order
    counts = dict(Counter(m.topic for m in out))
    meta: dict[str, dict[str, str]] = {
        "telecath.session": {
            "session_id": rows.session_id,
            "name": rows.name,
            "created_ns": str(rows.created_ns),
            "ended_ns": "" if rows.ended_ns is None else str(rows.ended_ns),
            "clock": "capture clock: surgery-site monotonic ns (t_capture_ns)",
            "clock_sync": "relay offsets" if clock.synced else "none (operation-site times taken as capture times)",
            "frames": str(len(rows.telemetry)),
            "frames_undecodable": str(undecodable),
            "times_clamped_to_zero": str(clock.clamped),
            "frame_3d": frame3d,
            "units_3d": "m",
        },
        "telecath.counts": {k: str(v) for k, v in sorted(counts.items())},
    }
    if hello is not None:
        meta["telecath.hello"] = {"json": json.dumps(hello, sort_keys=True)}
    targets = [e for e in rows.events if e.kind == "targets"]
    if targets:
        meta["telecath.targets"] = {"json": targets[-1].detail}
    if metrics is not None:
        meta["telecath.metrics"] = {"json": json.dumps(metrics, sort_keys=True)}
    return McapExport(out, meta, counts)
