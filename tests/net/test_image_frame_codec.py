"""Image frames (binary kind 2) round-trip, reject malformed input with a ProtocolError, and JPEG encodes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import ConfigError, ProtocolError
from app.net.jpeg_feedback import decode_jpeg, encode_jpeg, image_frame_for
from app.protocol.image_frame import (
    IMAGE_HEAD_SIZE,
    ImageFrame,
    add_relay,
    decode_image_frame,
    encode_image_frame,
    peek_kind,
)
from app.protocol.telemetry import Relay

i64 = st.integers(-(2**63), 2**63 - 1)
relays = st.none() | st.builds(Relay, i64, i64, i64, i64)
frames = st.builds(
    ImageFrame,
    frame_id=st.integers(0, 2**32 - 1),
    t_capture_ns=i64,
    t_encoded_ns=i64,
    t_sent_ns=i64,
    width=st.integers(1, 65535),
    height=st.integers(1, 65535),
    camera=st.text("abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=32),
    jpeg=st.binary(max_size=200).map(lambda b: b"\xff\xd8" + b),
    relay=relays,
)


@settings(deadline=None)  # a loaded 2-core CI must not turn slowness into failures
@given(frames)
def test_round_trip(f: ImageFrame) -> None:
    data = encode_image_frame(f)
    assert peek_kind(data) == 2
    assert decode_image_frame(data) == f


@settings(deadline=None)  # a loaded 2-core CI must not turn slowness into failures
@given(frames, st.builds(Relay, i64, i64, i64, i64))
def test_add_relay_sets_or_replaces_the_block(f: ImageFrame, r: Relay) -> None:
    out = decode_image_frame(add_relay(encode_image_frame(f), r))
    assert out.relay == r and out.jpeg == f.jpeg and out.frame_id == f.frame_id


def _good() -> bytes:
    return encode_image_frame(ImageFrame(7, 1, 2, 3, 640, 480, "front", b"\xff\xd8abc"))


@pytest.mark.parametrize(
    ("data", "code"),
    [
        (b"", "truncated"),
        (_good()[:20], "truncated"),
        (b"\x02" + _good()[1:], "bad_version"),
        (_good()[:1] + b"\x01" + _good()[2:], "unknown_type"),
        (_good()[: IMAGE_HEAD_SIZE + 5] + b"not a jpeg", "bad_jpeg"),
        (_good()[:36] + b"\x00" + _good()[37:], "out_of_range"),
        (_good()[:36] + b"\x28" + _good()[37:], "out_of_range"),
    ],
)
def test_malformed_frames_are_refused_with_a_code(data: bytes, code: str) -> None:
    with pytest.raises(ProtocolError) as err:
        decode_image_frame(data)
    assert err.value.code == code


def test_encode_refuses_out_of_range_values() -> None:
    with pytest.raises(ProtocolError, match="frame_id"):
        encode_image_frame(ImageFrame(-1, 0, 0, 0, 1, 1, "front", b"\xff\xd8"))
    with pytest.raises(ProtocolError, match="camera name"):
        encode_image_frame(ImageFrame(0, 0, 0, 0, 1, 1, "x" * 33, b"\xff\xd8"))
    with pytest.raises(ProtocolError, match="JPEG"):
        encode_image_frame(ImageFrame(0, 0, 0, 0, 1, 1, "front", b"png"))


def test_jpeg_encode_decode_and_quality() -> None:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    grey = 80 + 0.2 * xx + 0.1 * yy + rng.normal(0, 3, (480, 640))
    img = np.repeat(grey[..., None], 3, axis=2).clip(0, 255).astype(np.uint8)
    hi, lo = encode_jpeg(img, 95), encode_jpeg(img, 30)
    assert len(lo) < len(hi)
    back = decode_jpeg(hi)
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 8
    f = decode_image_frame(image_frame_for(img, frame_id=3, camera="front", t_capture_ns=10, quality=50))
    assert (f.width, f.height, f.camera, f.t_encoded_ns) == (640, 480, "front", 10)
    with pytest.raises(ConfigError, match="quality"):
        encode_jpeg(img, 0)
    with pytest.raises(ProtocolError):
        decode_jpeg(b"\xff\xd8garbage")


def test_site_hooks_build_and_relay_image_frames() -> None:
    from app.interfaces import Frame
    from app.net.jpeg_feedback import image_frames_for_capture, relay_image_frame, wants_images
    from app.protocol.telemetry import stamp_sent

    img = np.full((48, 64, 3), 120, np.uint8)
    frame = Frame(frame_id=5, t_capture_ns=1000, images={"front": img, "left": img})
    raws = image_frames_for_capture(frame, clock_ns=lambda: 2000, cameras=("front", "right"))
    assert len(raws) == 1  # "right" is not in the frame
    sent = stamp_sent(raws[0], 3000)  # the fan-out's stamp works on image frames too (t_sent_ns at byte 24)
    f, out = relay_image_frame(sent, Relay(4000, 4100, 7, 8))
    assert (f.frame_id, f.t_capture_ns, f.t_encoded_ns, f.t_sent_ns) == (5, 1000, 2000, 3000)
    assert f.relay == Relay(4000, 4100, 7, 8) and decode_image_frame(out) == f
    assert wants_images("both") and wants_images("images") and not wants_images("coordinates")
    with pytest.raises(ProtocolError):
        relay_image_frame(b"\x01\x01" + bytes(60), Relay(0, 0, 0, 0))
