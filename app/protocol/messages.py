"""JSON messages: commands, clock sync, and rare control/status (docs/protocol.md, "JSON messages").

Every message is one JSON object in a WebSocket text frame with a ``type`` tag and the protocol version
``v``. :func:`parse_message` validates with pydantic and raises :class:`ProtocolError` whose text names the
field that was wrong; callers answer with an :class:`ErrorMsg` and keep the connection.
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Final, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
)

from app.errors import ProtocolError

__all__ = [
    "MAX_MESSAGE_BYTES",
    "MAX_NESTING_DEPTH",
    "PROTOCOL_VERSION",
    "ChartMsg",
    "CommandMsg",
    "ControlMsg",
    "DrawnMsg",
    "ErrorMsg",
    "EventMsg",
    "FeedbackModeMsg",
    "HelloMsg",
    "JoinMsg",
    "LinkMsg",
    "Message",
    "PingMsg",
    "PlainText",
    "PongMsg",
    "SessionStateMsg",
    "StatusMsg",
    "StopMsg",
    "SurgeryStatus",
    "WelcomeMsg",
    "check_plain_text",
    "dump_message",
    "parse_message",
]

PROTOCOL_VERSION: Final = 1  # Final: mypy reads it as Literal[1]
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: a chart PNG fits; anything larger is refused before parsing
# Nesting of arrays/objects a message may have (the deepest real one, a hello's camera model, has 3); bounded
# before parsing, so ``"[" * 20000`` is an ``invalid`` error instead of a RecursionError that kills the socket.
MAX_NESTING_DEPTH = 16

Int64 = Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]
Seq = Annotated[int, Field(ge=0, le=2**32 - 1)]
# Structural bounds only: the manipulator's own limits (ManipulatorLimits) are checked at the surgery site.
Speed = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]

# Control characters (C0, DEL, C1) and the Unicode line/paragraph separators: a name or reason holding them
# could forge a log line or a line of the page (issue 15, item 7). Refused at the boundary.
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def check_plain_text(value: str) -> str:
    """Return ``value`` unless it holds a control character (newline, tab, escape...); raise ValueError naming it."""
    m = _CONTROL.search(value)
    if m is not None:
        raise ValueError(
            f"control character U+{ord(m.group()):04X} at position {m.start()} is not allowed; send one line of text"
        )
    return value


PlainText = Annotated[str, AfterValidator(check_plain_text)]

STOP_REASON_MAX = 200


def one_line_reason(value: object) -> object:
    """A stop's reason as one line: control characters escaped (``\\n``), cut to :data:`STOP_REASON_MAX`.
    Stopping always wins: a stop is never refused for its text, where a name is (:func:`check_plain_text`)."""
    if isinstance(value, str):
        value = _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), value)[:STOP_REASON_MAX]
    return value


StopReason = Annotated[str, BeforeValidator(one_line_reason)]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    v: Literal[1] = PROTOCOL_VERSION

    @field_validator("v", mode="before")
    @classmethod
    def _version_is_an_integer(cls, v: object) -> object:
        # Literal[1] compares by equality, and True == 1: strict mode alone lets {"v": true} through.
        if type(v) is not int:
            raise ValueError(f"the protocol version must be the integer {PROTOCOL_VERSION}, got {v!r}")
        return v


class CommandMsg(_Msg):
    """Master handle -> slave: target speeds. Sent at the handle's rate (and at least every heartbeat)."""

    type: Literal["command"] = "command"
    seq: Seq
    insert_mm_s: Speed
    rotate_deg_s: Speed
    t_client_ns: Int64
    t_relayed_ns: Int64 | None = None  # set by the operation site when it forwards the command
    # Set by the operation site when it forwards the command: that moment on the *surgery site's* clock (its
    # synced estimate), None until its clock is synced. The surgery site drops late moving commands by it.
    t_forwarded_ns: Int64 | None = None
    source: PlainText = Field(default="keyboard", max_length=32)
    # Dead-man: True only while the operator's input is held (key down, Wiimote B). False -> zero speed.
    deadman: bool = True


class StopMsg(_Msg):
    """Stop both axes now (emergency stop from any master)."""

    type: Literal["stop"] = "stop"
    seq: Seq
    reason: StopReason = Field(default="operator stop", max_length=STOP_REASON_MAX)  # escaped, never refused
    t_client_ns: Int64 = 0


class PingMsg(_Msg):
    """Clock sync request: ``t0_ns`` is the sender's clock when sent."""

    type: Literal["ping"] = "ping"
    id: Seq
    t0_ns: Int64


class PongMsg(_Msg):
    """Clock sync answer: ``t1_ns`` when the ping was received, ``t2_ns`` when the pong was sent
    (answerer's clock). offset = ((t1 - t0) + (t2 - t3)) / 2, delay = (t3 - t0) - (t2 - t1)."""

    type: Literal["pong"] = "pong"
    id: Seq
    t0_ns: Int64
    t1_ns: Int64
    t2_ns: Int64


class HelloMsg(_Msg):
    """First message on every stream, from the server: who it is and what the stream carries."""

    type: Literal["hello"] = "hello"
    site: Literal["surgery", "operation"]
    image_size: tuple[int, int]  # (width, height) px of the tracked camera
    fps: float
    cameras: tuple[str, ...] = ()
    limits: dict[str, float] = Field(default_factory=dict)
    # Per camera name: {"K": 9 floats row-major, "dist": [k1, k2, p1, p2, k3], "size": [w, h],
    # "T_world_camera": 16 floats row-major (camera -> world, mm)}. Lets the operation site map 2D and
    # left-camera 3D coordinates into the phantom's world frame (docs/protocol.md).
    camera_models: dict[str, dict[str, Any]] = Field(default_factory=dict)
    phantom: str = ""  # name of the phantom both sites load (the operation site rebuilds the same model)


class ChartMsg(_Msg):
    """The navigation chart (Canny edges of a reference image, paper II.A), sent once per session."""

    type: Literal["chart"] = "chart"
    width: int = Field(ge=1, le=8192)
    height: int = Field(ge=1, le=8192)
    png_b64: str
    camera: str = "front"


class SurgeryStatus(BaseModel):
    """The surgery site's slow-rate state (``StatusMsg.state``), mirrored as ``STATUS_FIELDS`` in
    ``app/static/protocol.js`` (tests/protocol/test_js_mirror.py). A field a sender leaves out reads as its
    default; a field of the wrong type or an unknown one is refused."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    # the manipulator (app.interfaces.ManipulatorState)
    depth_mm: float = 0.0
    rotation_deg: float = 0.0
    insert_mm_s: float = 0.0
    rotate_deg_s: float = 0.0
    commanded_insert_mm_s: float = 0.0
    commanded_rotate_deg_s: float = 0.0
    stopped_reason: str | None = None
    force_n: float | None = None
    # arming and the force limit (app.safety.supervisor)
    armed: bool = False
    disarm_reason: str = ""
    force_limited: bool = False
    force_limit_n: float = 0.0
    feedback_mode: str = "coordinates"
    # counters
    frames: int = 0
    images_sent: int = 0
    stereo: bool = False
    stereo_every: int = 1
    stereo_failures: int = 0
    subscribers: int = 0
    control_clients: int = 0
    commands: int = 0
    refused_commands: int = 0
    superseded_commands: int = 0
    bad_messages: int = 0
    # the watchdog and holds (docs/security.md, "Hold or disarm")
    watchdog_fired: int = 0
    watchdog_ms: int = 0
    holding: bool = False
    hold_ms: float = 0.0
    holds: int = 0
    holds_last_minute: int = 0
    hold_limit_ms: int = 0
    late_commands: int = 0
    late_dropped: int = 0
    last_command_age_ms: float | None = None
    last_command_late_ms: float | None = None
    usual_command_age_ms: float | None = None
    last_command_seq: int = 0
    capture_error: str | None = None


class StatusMsg(_Msg):
    """Slow-rate state: manipulator, watchdog, counters (about 2 Hz)."""

    type: Literal["status"] = "status"
    t_ns: Int64
    state: SurgeryStatus


class EventMsg(_Msg):
    """Something happened that every participant must see (a stop and its reason, a re-arm, a hand-off)."""

    type: Literal["event"] = "event"
    kind: str = Field(max_length=64)
    detail: str = Field(default="", max_length=500)
    t_ns: Int64 = 0


class ErrorMsg(_Msg):
    """Answer to a bad inbound message. The connection stays open."""

    type: Literal["error"] = "error"
    code: str
    detail: str
    count: int = Field(ge=0)  # bad messages on this connection so far


class DrawnMsg(_Msg):
    """Browser -> operation site: when a frame (telemetry or image, ``mode``) was received and drawn.

    Times are the browser's clock (``performance.timeOrigin + performance.now()`` in ns); ``offset_ns`` is the
    browser's current estimate of operation-site clock minus browser clock, within ``offset_error_ns``
    (-1: no estimate yet; such a report is counted, not measured).
    """

    type: Literal["drawn"] = "drawn"
    frame_id: Seq
    t_received_ns: Int64
    t_drawn_ns: Int64
    offset_ns: Int64 = 0
    offset_error_ns: Int64 = 0
    mode: Literal["coordinates", "images"] = "coordinates"  # which stream the drawn frame came from


class FeedbackModeMsg(_Msg):
    """Choose the visual feedback: coordinates (default) or JPEG images (the paper's baseline)."""

    type: Literal["feedback_mode"] = "feedback_mode"
    mode: Literal["coordinates", "images", "both"]


class JoinMsg(_Msg):
    """Browser -> operation site, the first message on ``/ws``: the invitation token and a display name.

    The token travels in the message body (never in a URL, so it never reaches an access log)."""

    type: Literal["join"] = "join"
    token: str = Field(min_length=16, max_length=256)
    name: PlainText = Field(default="", max_length=40)


class WelcomeMsg(_Msg):
    """Operation site -> browser after a successful join: who you are in which session."""

    type: Literal["welcome"] = "welcome"
    participant_id: str
    role: Literal["instructor", "trainee", "observer"]
    session: dict[str, Any]


class ControlMsg(_Msg):
    """Browser -> operation site: session and safety actions (checked against the role matrix)."""

    type: Literal["control"] = "control"
    action: Literal["grant", "revoke", "take", "arm", "emergency_stop"]
    target: PlainText | None = Field(default=None, max_length=64)  # participant id, for grant
    # Who acts, set by the operation site when it forwards arm / emergency_stop (the surgery site logs it); what a
    # browser puts here is overwritten.
    by: str | None = Field(default=None, max_length=160)


class SessionStateMsg(_Msg):
    """Operation site -> browsers of a session: who is connected, who holds control, armed or not."""

    type: Literal["session"] = "session"
    state: dict[str, Any]


class LinkMsg(_Msg):
    """Operation site -> browsers: the state of the link to the surgery site."""

    type: Literal["link"] = "link"
    state: Literal["connecting", "up", "down"]
    detail: str = ""
    surgery: str = ""


Message = Annotated[
    CommandMsg
    | StopMsg
    | PingMsg
    | PongMsg
    | HelloMsg
    | ChartMsg
    | StatusMsg
    | EventMsg
    | ErrorMsg
    | LinkMsg
    | DrawnMsg
    | FeedbackModeMsg
    | JoinMsg
    | WelcomeMsg
    | ControlMsg
    | SessionStateMsg,
    Field(discriminator="type"),
]
_ADAPTER: TypeAdapter[Message] = TypeAdapter(Message)
_TYPES = (
    "command",
    "stop",
    "ping",
    "pong",
    "hello",
    "chart",
    "status",
    "event",
    "error",
    "link",
    "drawn",
    "feedback_mode",
    "join",
    "welcome",
    "control",
    "session",
)


_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"')  # a JSON string literal (unrolled: linear time)
_BRACKET = re.compile(r"[\[\]{}]")


def _check_nesting(text: str) -> None:
    """Raise ``invalid`` when arrays/objects nest deeper than :data:`MAX_NESTING_DEPTH` (strings skipped).
    Hand-written: the standard ``json`` module has no depth limit short of the interpreter's recursion limit."""
    depth = 0
    for m in _BRACKET.finditer(_STRING.sub("", text)):
        if m.group() in "[{":
            depth += 1
            if depth > MAX_NESTING_DEPTH:
                raise ProtocolError(
                    f"arrays/objects nested deeper than {MAX_NESTING_DEPTH} levels; no message needs that", "invalid"
                )
        else:
            depth -= 1


def parse_message(text: str | bytes, allowed: tuple[type[BaseModel], ...] | None = None) -> Message:
    """Parse and validate one JSON message.

    ``allowed`` restricts the accepted types (e.g. the control socket takes commands, stops and pings only).
    Raises :class:`ProtocolError` with a code (``too_large``, ``bad_json``, ``unknown_type``, ``bad_version``,
    ``invalid``, ``not_allowed``) and a sentence naming what was wrong; never anything else, whatever the input
    (nesting beyond :data:`MAX_NESTING_DEPTH` is ``invalid``, checked before parsing).
    """
    if len(text) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(text)} bytes exceeds {MAX_MESSAGE_BYTES}", "too_large")
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        _check_nesting(text)
        raw = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"not JSON: {exc}", "bad_json") from exc
    except RecursionError as exc:  # belt and braces: the depth check above should make this unreachable
        raise ProtocolError("message nested too deeply to parse", "invalid") from exc
    if not isinstance(raw, dict):
        raise ProtocolError(f"a message must be a JSON object, got {type(raw).__name__}", "bad_json")
    kind = raw.get("type")
    if kind not in _TYPES:
        raise ProtocolError(f"unknown message type {kind!r}; expected one of {', '.join(_TYPES)}", "unknown_type")
    version = raw.get("v", PROTOCOL_VERSION)
    if type(version) is not int or version != PROTOCOL_VERSION:  # True == 1 in Python: booleans are refused
        raise ProtocolError(
            f"protocol version {raw.get('v')!r} is not supported (this build speaks {PROTOCOL_VERSION})", "bad_version"
        )
    if "image_size" in raw and isinstance(raw["image_size"], list):
        raw["image_size"] = tuple(raw["image_size"])  # JSON has no tuples; strict mode wants one
    if "cameras" in raw and isinstance(raw["cameras"], list):
        raw["cameras"] = tuple(raw["cameras"])
    try:
        msg = _ADAPTER.validate_python(raw)
    except RecursionError as exc:
        raise ProtocolError(f"{kind}: nested too deeply to validate", "invalid") from exc
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or "message"
        raise ProtocolError(f"{kind}: field '{where}': {first['msg']} (got {first.get('input')!r})", "invalid") from exc
    if allowed is not None and not isinstance(msg, allowed):
        names = ", ".join(sorted(t.model_fields["type"].default for t in allowed))
        raise ProtocolError(f"message type {kind!r} is not accepted here; this socket takes {names}", "not_allowed")
    return msg


def dump_message(msg: BaseModel) -> str:
    """Serialise a message to its JSON text."""
    return msg.model_dump_json()
