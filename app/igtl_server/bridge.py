"""The OpenIGTLink bridge: an operation-site component that streams the live catheter to 3D Slicer, PLUS and
other image-guided-therapy tools, and takes a tracked tool back as a master handle (docs/openigtlink.md).

Per telemetry frame that carries 3D (``tip_mm`` and/or a SHAPE), every client gets, with one timestamp:

========================  ===========  ==================================================================
device                    type         content (RAS, mm; see :mod:`app.igtl.frames`)
========================  ===========  ==================================================================
``CatheterTip``           TRANSFORM    tip position + tip direction as rotation (+z = distal direction)
``CatheterTipPoint``      POINT        one point ``tip`` at the tip position
``CatheterTipPosition``   POSITION     tip position + the same rotation as a quaternion (x, y, z, w)
``CatheterShape``         POLYDATA     the centerline: N points, one LINES cell 0..N-1 (insertion -> tip)
``CatheterTracking``      TDATA        with ``tdata=True``: element ``Tip`` (6D, the CatheterTip pose) and
                                       ``Shape000`` .. (3D, one per shape point), all in one message
========================  ===========  ==================================================================

With ``header_version=2`` (OpenIGTLink v3) every message carries timing metadata: frame messages the capture
time and the measured delays of their frame (:func:`timing_metadata`), STATUS messages when they were sent.

2D-only frames (no ``tip_mm``, no shape) send none of these: pixel coordinates have no place in a RAS scene.
Instead the STATUS ``TelecathTracking`` turns to NOT_FOUND ("no 3D tip") once no frame has carried 3D for
:data:`TRACKING_LOST_S`, and back to OK with the next one: it is sent on change only. (With ``--stereo-every 2``
every other frame is 2D-only; a per-frame status flipped 30 times a second.)
Link state (``LinkMsg``) goes out as STATUS ``TelecathLink`` (up = OK, connecting = NOT_READY, down =
TIMEOUT; also sent to clients that connect later), events (``EventMsg``: stops, re-arms) as STATUS
``TelecathEvent`` (:func:`event_code`: stops = PANIC, failures = UNKNOWN_ERROR, others OK).

Timestamps: the frame's capture time ``t_capture_ns`` (surgery-site monotonic clock) plus the RELAY
section's ``offset_ns`` gives the capture instant on the operation site's monotonic clock; adding the
operation site's current ``time_ns() - monotonic_ns()`` turns it into wall-clock UNIX time, which is what
OpenIGTLink timestamps are (seconds since 1970, fixed point). A frame without RELAY (not relayed by an
operation site) is stamped with its arrival time. So Slicer/PLUS see when the image was captured, to within
the clock sync's ``offset_error_ns``, provided the operation site's wall clock is NTP-synchronised.

Receiving: TRANSFORM or POSITION from the handle device (``HandleMapping.device_name``, default
``TelecathHandle``) drives insert/rotate speed commands through ``ctx.send_command(..., origin="igtl:<peer>")``
(:mod:`app.igtl.handle`: rate control, deadbands, limits, dead-man timeout -> zero-speed command). Any other
TRANSFORM/POSITION is handed to the ``on_pose(device_name, T_world_tool)`` hook (a fly-through camera, for
example), converted from RAS to telecath's world frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import logging
import math
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from app.errors import ProtocolError, SafetyError
from app.igtl import frames
from app.igtl.handle import HandleMapper, HandleMapping
from app.igtl.header import RawMessage, timestamp_from_unix_ns
from app.igtl.messages import (
    IgtlMessage,
    PointItem,
    Points,
    PolyData,
    Position,
    Status,
    StatusCode,
    TrackingData,
    TrackingElement,
    TrackingType,
    Transform,
    encode_message,
)
from app.igtl_server.server import ClientInfo, IgtlServer
from app.net.delay_stats import telemetry_stage_delays_ms
from app.ports import SiteContext
from app.protocol.messages import CommandMsg, EventMsg, HelloMsg, LinkMsg
from app.protocol.telemetry import Telemetry

__all__ = [
    "DEFAULT_PORT",
    "DEVICE_LINK",
    "DEVICE_POINT",
    "DEVICE_POSITION",
    "DEVICE_SHAPE",
    "DEVICE_TDATA",
    "DEVICE_TIP",
    "DEVICE_TRACKING",
    "IgtlBridge",
    "PoseHook",
    "capture_unix_ns",
    "event_code",
    "frame_messages",
    "status_metadata",
    "timing_metadata",
]

log = logging.getLogger("telecath.igtl")

DEFAULT_PORT = 18944  # the OpenIGTLink port Slicer and PLUS default to
DEVICE_TIP = "CatheterTip"
DEVICE_POINT = "CatheterTipPoint"
DEVICE_POSITION = "CatheterTipPosition"
DEVICE_SHAPE = "CatheterShape"
DEVICE_TDATA = "CatheterTracking"
MAX_TDATA_POINTS = 999  # element names Shape000 .. Shape998 (longer shapes are subsampled evenly)
DEVICE_LINK = "TelecathLink"
DEVICE_EVENT = "TelecathEvent"
DEVICE_TRACKING = "TelecathTracking"

PoseHook = Callable[[str, npt.NDArray[np.float64]], None]

_LINK_CODES = {"up": StatusCode.OK, "connecting": StatusCode.NOT_READY, "down": StatusCode.TIMEOUT}


def event_code(kind: str) -> StatusCode:
    """STATUS code of an event: stops (``stop``, ``watchdog_stop``) are PANIC (emergency), failures
    (``source_failed``) UNKNOWN_ERROR, anything else (re-arm, hand-off) OK."""
    k = kind.lower()
    if "stop" in k:
        return StatusCode.PANIC
    if "fail" in k or "error" in k:
        return StatusCode.UNKNOWN_ERROR
    return StatusCode.OK


def capture_unix_ns(frame: Telemetry, arrival_mono_ns: int, wall_minus_mono_ns: int) -> int:
    """Wall-clock UNIX ns of the frame's capture (see the module docstring); arrival time without RELAY."""
    if frame.relay is not None:
        return frame.t_capture_ns + frame.relay.offset_ns + wall_minus_mono_ns
    return arrival_mono_ns + wall_minus_mono_ns


def frame_messages(
    frame: Telemetry, t_ras_camera: npt.NDArray[np.float64], *, tdata: bool = False
) -> list[tuple[str, IgtlMessage]]:
    """The 3D messages of one frame as ``(device name, message)``; empty for 2D-only frames. ``tdata`` adds
    the TDATA ``CatheterTracking`` (tip pose + shape points) last. Pure."""
    shape = frame.shape.points_mm if frame.shape is not None and len(frame.shape.q) else None
    if frame.tip_mm is not None and all(math.isfinite(v) for v in frame.tip_mm):
        tip_cam: npt.NDArray[np.float64] | None = np.asarray(frame.tip_mm, dtype=np.float64)
    elif shape is not None:
        tip_cam = shape[-1]
    else:
        tip_cam = None
    if tip_cam is None:
        return []
    tip = frames.apply(t_ras_camera, tip_cam)
    shape_ras = frames.apply(t_ras_camera, shape) if shape is not None else None
    pose, _ = frames.tip_pose(tip, shape_ras)
    p = (float(tip[0]), float(tip[1]), float(tip[2]))
    out: list[tuple[str, IgtlMessage]] = [
        (DEVICE_TIP, Transform(pose)),
        (DEVICE_POINT, Points((PointItem("tip", p, group="Catheter", rgba=(255, 64, 0, 255)),))),
        (DEVICE_POSITION, Position(p, frames.quaternion_xyzw_from_matrix(pose[:3, :3]))),
    ]
    if shape_ras is not None and len(shape_ras) >= 2:
        out.append((DEVICE_SHAPE, PolyData(shape_ras, (tuple(range(len(shape_ras))),))))
    if tdata:
        elements = [TrackingElement("Tip", pose, TrackingType.SIX_D)]
        if shape_ras is not None:
            pts = shape_ras
            if len(pts) > MAX_TDATA_POINTS:
                pts = pts[np.linspace(0, len(pts) - 1, MAX_TDATA_POINTS).round().astype(int)]
            for i, q in enumerate(pts):
                m = np.eye(4)
                m[:3, 3] = q
                elements.append(TrackingElement(f"Shape{i:03d}", m, TrackingType.THREE_D))
        out.append((DEVICE_TDATA, TrackingData(tuple(elements))))
    return out


TRACKING_LOST_S = 0.5  # no 3D for this long (operation-site arrival time) -> TelecathTracking NOT_FOUND


def _utc(unix_ns: int) -> str:
    sec, ns = divmod(unix_ns, 1_000_000_000)
    t = datetime.datetime.fromtimestamp(sec, datetime.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns // 1000:06d}Z"


def timing_metadata(frame: Telemetry, capture_ns: int, sent_ns: int) -> dict[str, str]:
    """OpenIGTLink v3 metadata of a frame's messages: when it was captured and where its delay went. Pure.

    ``capture_ns`` is :func:`capture_unix_ns`, ``sent_ns`` the bridge's wall clock as it encodes (UNIX ns).
    Keys (values are decimal text; delays in ms with 3 decimals, absent when not measurable):

    - ``frame_id``; ``capture_unix_ns`` (exact, where the header's timestamp is fixed point) and
      ``capture_time_utc`` (ISO 8601, µs); ``capture_time_source``: ``capture`` (relayed and clock-synced),
      ``capture_unsynced`` (relayed before the clock sync: offset unknown) or ``arrival`` (no RELAY);
    - ``delay_capture_to_operation_ms``: capture -> received by the operation site (what the browsers'
      delay readout starts from); ``delay_capture_to_igtl_ms``: capture -> this message encoded;
    - ``delay_track_ms``, ``delay_reconstruct_ms``, ``delay_send_ms``, ``delay_net_so_ms``,
      ``delay_relay_ms``: the site-side stages of docs/delay.md (:func:`app.net.delay_stats.stage_delays_ms`);
    - ``clock_offset_error_ms``: the clock sync's error bound behind the cross-site figures.
    """
    r = frame.relay
    synced = r is not None and r.offset_error_ns >= 0
    source = "capture" if synced else ("capture_unsynced" if r is not None else "arrival")
    meta = {
        "frame_id": str(frame.frame_id),
        "capture_unix_ns": str(capture_ns),
        "capture_time_utc": _utc(capture_ns),
        "capture_time_source": source,
    }
    if synced and r is not None:
        meta["delay_capture_to_operation_ms"] = f"{(r.t_received_ns - frame.t_capture_ns - r.offset_ns) / 1e6:.3f}"
    if source != "capture_unsynced":
        meta["delay_capture_to_igtl_ms"] = f"{(sent_ns - capture_ns) / 1e6:.3f}"
    for stage, v in telemetry_stage_delays_ms(frame).items():
        meta[f"delay_{stage}_ms"] = f"{v:.3f}"
    if synced and r is not None:
        meta["clock_offset_error_ms"] = f"{r.offset_error_ns / 1e6:.3f}"
    return meta


def status_metadata(sent_ns: int) -> dict[str, str]:
    """OpenIGTLink v3 metadata of a STATUS message: when it was sent (UNIX ns and ISO 8601 UTC)."""
    return {"sent_unix_ns": str(sent_ns), "sent_time_utc": _utc(sent_ns)}


class IgtlBridge:
    """Operation-site component (``Component`` + ``TelemetrySubscriber``) serving OpenIGTLink on
    ``host:port`` (127.0.0.1 unless told otherwise; port 0 = ephemeral, read :attr:`port` after start)."""

    name = "igtl"

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "127.0.0.1",
        *,
        t_ras_world: npt.ArrayLike = frames.RAS_FROM_LPS,
        header_version: int = 1,
        tdata: bool = False,
        handle: HandleMapping | None = None,
        on_pose: PoseHook | None = None,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.t_ras_world = np.asarray(t_ras_world, dtype=np.float64).reshape(4, 4)
        self.t_world_camera = np.eye(4)
        self.header_version = header_version
        self.tdata = tdata
        self.handle = handle or HandleMapping()
        self.on_pose = on_pose
        self._mono_ns, self._wall_ns = mono_ns, wall_ns
        self._server = IgtlServer(port, host, on_message=self._inbound, on_disconnect=self._gone)
        self._ctx: SiteContext | None = None
        self._pending: tuple[Telemetry, int] | None = None
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._mappers: dict[str, HandleMapper] = {}
        self._seq = 0
        self._has_3d: bool | None = None
        self._last_3d_ns: int | None = None  # arrival of the last frame with 3D (or of the first frame)
        self._limits: dict[str, float] = {}
        self.frames_sent = 0

    # ---- lifetime -------------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self._server.port

    @property
    def server(self) -> IgtlServer:
        return self._server

    async def start(self, ctx: SiteContext) -> None:
        self._ctx = ctx
        hello = ctx.latest_hello()
        if hello is not None:
            self.on_message(hello)
        await self._server.start()
        self._tasks = [asyncio.create_task(self._encode_loop()), asyncio.create_task(self._deadman_loop())]
        ctx.subscribe(self)

    async def stop(self) -> None:
        if self._ctx is not None:
            self._ctx.unsubscribe(self)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for peer, m in list(self._mappers.items()):
            if m.release():
                await self._command(peer, 0.0, 0.0)
        await self._server.stop()

    @property
    def t_ras_camera(self) -> npt.NDArray[np.float64]:
        return self.t_ras_world @ self.t_world_camera

    # ---- TelemetrySubscriber -----------------------------------------------------------------------
    def on_telemetry(self, frame: Telemetry, raw: bytes) -> None:
        """Keep the newest frame and wake the encoder; returns at once."""
        self._pending = (frame, self._mono_ns())
        self._wake.set()

    def on_message(self, msg: BaseModel) -> None:
        if isinstance(msg, HelloMsg):
            self._limits = dict(msg.limits)
            try:
                t = frames.t_world_camera_from_hello(msg.camera_models)
            except ProtocolError as exc:
                log.warning("ignoring the hello's left camera pose: %s", exc)
                t = None
            self.t_world_camera = t if t is not None else np.eye(4)
            log.info("left camera pose %s", "from hello" if t is not None else "unknown: streaming camera frame")
        elif isinstance(msg, LinkMsg):
            code = _LINK_CODES.get(msg.state, StatusCode.UNKNOWN_ERROR)
            text = msg.detail or msg.surgery
            self._status(DEVICE_LINK, Status(int(code), 0, msg.state, text), sticky=True)
        elif isinstance(msg, EventMsg):
            self._status(DEVICE_EVENT, Status(int(event_code(msg.kind)), 0, msg.kind[:20], msg.detail))

    def _status(self, device: str, status: Status, *, sticky: bool = False) -> None:
        now = self._wall_ns()
        meta = status_metadata(now) if self.header_version == 2 else None
        data = encode_message(
            status, device, timestamp=timestamp_from_unix_ns(now), version=self.header_version, metadata=meta
        )
        self._server.publish(("STATUS", device), data, sticky=sticky)

    # ---- sending ------------------------------------------------------------------------------------
    async def _encode_loop(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            pending, self._pending = self._pending, None
            if pending is None:
                continue
            try:
                self._send_frame(*pending)
            except (ProtocolError, ValueError) as exc:
                log.warning("frame %d not sent over OpenIGTLink: %s", pending[0].frame_id, exc)

    def _send_frame(self, frame: Telemetry, arrival_mono_ns: int) -> None:
        msgs = frame_messages(frame, self.t_ras_camera, tdata=self.tdata)
        # OK as soon as 3D arrives; NOT_FOUND only after TRACKING_LOST_S without it (frames in between may be
        # 2D-only by design: the stereo step runs on every Nth frame).
        has_3d: bool | None
        if msgs:
            self._last_3d_ns, has_3d = arrival_mono_ns, True
        else:
            if self._last_3d_ns is None:
                self._last_3d_ns = arrival_mono_ns  # the first frame starts the clock
            lost = arrival_mono_ns - self._last_3d_ns >= TRACKING_LOST_S * 1e9
            has_3d = False if lost else self._has_3d
        if has_3d is not None and has_3d != self._has_3d:
            self._has_3d = has_3d
            st = (
                Status(int(StatusCode.OK), 0, "tracking", "3D tip tracked")
                if has_3d
                else Status(int(StatusCode.NOT_FOUND), 0, "no_3d", "no 3D tip in telemetry (2D-only or tip lost)")
            )
            self._status(DEVICE_TRACKING, st, sticky=True)
        if not msgs:
            return
        wall = self._wall_ns()
        unix_ns = capture_unix_ns(frame, arrival_mono_ns, wall - self._mono_ns())
        ts = timestamp_from_unix_ns(unix_ns)
        meta = timing_metadata(frame, unix_ns, wall) if self.header_version == 2 else None
        bundle = b"".join(
            encode_message(m, dev, timestamp=ts, version=self.header_version, metadata=meta) for dev, m in msgs
        )
        self._server.publish("frame", bundle)
        self.frames_sent += 1

    # ---- receiving ----------------------------------------------------------------------------------
    async def _inbound(self, client: ClientInfo, raw: RawMessage, msg: IgtlMessage) -> Status | None:
        device = raw.header.device_name
        if isinstance(msg, Position):
            m = np.eye(4)
            try:
                m[:3, :3] = frames.matrix_from_quaternion_xyzw(msg.quaternion_xyzw)
            except ProtocolError as exc:
                return Status(int(StatusCode.UNKNOWN_ERROR), 0, exc.code, f"POSITION {device!r}: {exc}")
            m[:3, 3] = msg.position_mm
            msg = Transform(m)
        if isinstance(msg, Status):
            log.info("STATUS from %s %r: code %d %s %s", client.peer, device, msg.code, msg.error_name, msg.text)
            return None
        if not isinstance(msg, Transform):
            log.debug("ignoring %s %r from %s", raw.header.type, device, client.peer)
            return None
        if not np.all(np.isfinite(msg.matrix)):
            log.warning("non-finite %s %r from %s refused", raw.header.type, device, client.peer)
            return Status(int(StatusCode.UNKNOWN_ERROR), 0, "bad_value", f"{device!r}: matrix is not finite")
        if device == self.handle.device_name:
            mapper = self._mappers.setdefault(client.peer, HandleMapper(self.handle))
            speeds = mapper.update(msg.matrix, self._mono_ns())
            if speeds is None:
                return None
            return await self._command(client.peer, *speeds)
        if self.on_pose is not None:
            t_world_tool = np.linalg.inv(self.t_ras_world) @ msg.matrix
            try:
                self.on_pose(device, t_world_tool)
            except Exception:
                log.exception("on_pose hook failed for %r", device)
        return None

    async def _command(self, peer: str, insert_mm_s: float, rotate_deg_s: float) -> Status | None:
        if self._ctx is None:
            return None
        insert_mm_s = _clamp(insert_mm_s, self._limits.get("max_insert_mm_s", math.inf))
        rotate_deg_s = _clamp(rotate_deg_s, self._limits.get("max_rotate_deg_s", math.inf))
        self._seq = (self._seq + 1) % 2**32
        cmd = CommandMsg(
            seq=self._seq,
            insert_mm_s=float(insert_mm_s),
            rotate_deg_s=float(rotate_deg_s),
            t_client_ns=self._mono_ns(),
            source="igtl",
        )
        try:
            await self._ctx.send_command(cmd, origin=f"igtl:{peer}")
        except SafetyError as exc:
            log.warning("command from igtl:%s refused: %s", peer, exc)
            return Status(int(StatusCode.ACCESS_DENIED), self._seq, "refused", str(exc)[:500])
        return None

    async def _gone(self, client: ClientInfo) -> None:
        m = self._mappers.pop(client.peer, None)
        if m is not None and m.release():
            log.info("handle client %s left: stopping", client.peer)
            await self._command(client.peer, 0.0, 0.0)

    async def _deadman_loop(self) -> None:
        period = max(self.handle.timeout_ns / 4e9, 0.005)
        while True:
            await asyncio.sleep(period)
            now = self._mono_ns()
            for peer, m in list(self._mappers.items()):
                if m.poll(now):
                    log.info("handle %s from %s stopped arriving: stopping", self.handle.device_name, peer)
                    await self._command(peer, 0.0, 0.0)


def _clamp(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))
