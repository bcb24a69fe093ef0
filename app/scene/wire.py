"""A minimal viser 1.1.1 wire client codec, for tests and the benchmark (real WebSocket clients on loopback).

Server -> client: one WebSocket binary message per window::

    [u64 LE msgpack size][u64 LE compressed size][zstd(msgpack{"messages": [...], "timestampSec",
    "binaryBufferLengths"})][8-byte aligned raw binary buffers]

Each message is a dict with ``"type"`` (the Python class name) and its fields; numpy arrays are replaced by
``{"__binary_index", "dtype", ...}`` placeholders pointing into the trailing buffers (read from viser's
``infra/_infra.py:_message_producer``). Client -> server: plain msgpack of one message dict.
A client only counts as connected (``on_client_connect``) once it has sent a ``ViewerCameraMessage``.
"""

from __future__ import annotations

from typing import Any

import msgspec
import zstandard

__all__ = ["SUBPROTOCOL", "camera_message", "decode_window"]

SUBPROTOCOL = "viser-v1.1.1"
_dctx = zstandard.ZstdDecompressor()


def decode_window(data: bytes) -> list[dict[str, Any]]:
    """The messages of one server window (binary payloads left as placeholders)."""
    n_inner = int.from_bytes(data[0:8], "little")
    n_comp = int.from_bytes(data[8:16], "little")
    inner = _dctx.decompress(data[16 : 16 + n_comp], max_output_size=n_inner)
    body = msgspec.msgpack.decode(inner)
    return list(body["messages"])


def camera_message(
    position: tuple[float, float, float] = (0.0, 0.0, -500.0),
    look_at: tuple[float, float, float] = (0.0, 0.0, 0.0),
    up: tuple[float, float, float] = (0.0, -1.0, 0.0),
) -> bytes:
    """A ``ViewerCameraMessage`` as a browser sends it (makes the server register the client)."""
    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": position,
            "fov": 1.2,
            "near": 0.5,
            "far": 5000.0,
            "image_height": 480,
            "image_width": 640,
            "look_at": look_at,
            "up_direction": up,
        }
    )
