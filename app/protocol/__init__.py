"""The telecath wire protocol, shared by both sites and mirrored by ``app/static/protocol.js``.

Binary telemetry frames (:mod:`app.protocol.telemetry`) carry the live catheter; JSON messages
(:mod:`app.protocol.messages`) carry commands, clock sync and rare control/status. The normative description
is ``docs/protocol.md``. Pure code: no I/O, no clocks.
"""

from app.protocol.messages import (
    PROTOCOL_VERSION,
    ChartMsg,
    CommandMsg,
    ErrorMsg,
    EventMsg,
    HelloMsg,
    LinkMsg,
    PingMsg,
    PongMsg,
    StatusMsg,
    StopMsg,
    dump_message,
    parse_message,
)
from app.protocol.telemetry import (
    TELEMETRY_VERSION,
    Relay,
    Shape,
    Telemetry,
    decode_telemetry,
    encode_telemetry,
)

__all__ = [
    "PROTOCOL_VERSION",
    "TELEMETRY_VERSION",
    "ChartMsg",
    "CommandMsg",
    "ErrorMsg",
    "EventMsg",
    "HelloMsg",
    "LinkMsg",
    "PingMsg",
    "PongMsg",
    "Relay",
    "Shape",
    "StatusMsg",
    "StopMsg",
    "Telemetry",
    "decode_telemetry",
    "dump_message",
    "encode_telemetry",
    "parse_message",
]
