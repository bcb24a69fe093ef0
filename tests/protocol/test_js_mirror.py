"""Python and JS protocol cannot drift: golden frames encoded in Python are decoded by app/static/protocol.js
under node (every section, exact integers), re-encoded by JS byte-identically, and JS-made JSON messages
are accepted by the Python parser; both sides agree on message types, required fields and error codes."""

from __future__ import annotations

import json
import math
import random
import shutil
import subprocess
import typing
from pathlib import Path
from typing import Any

import numpy as np

from app.protocol import messages as m
from app.protocol.image_frame import ImageFrame, encode_image_frame
from app.protocol.telemetry import (
    Manip,
    Relay,
    Stages,
    Telemetry,
    capture_on_operation_clock,
    decode_telemetry,
    encode_telemetry,
    quantise_shape,
)

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL_JS = ROOT / "app" / "static" / "protocol.js"
MIRROR_JS = Path(__file__).with_name("mirror.js")
NODE = shutil.which("node") or "/usr/bin/node"

GOLDEN = [
    Telemetry(1, 10, 20, 30, (320.5, 240.25), 12.5, True),
    Telemetry(2**32 - 1, -(2**63), 2**63 - 1, 2**53 + 1, None, -0.5, False),
    Telemetry(
        frame_id=77,
        t_capture_ns=1_700_000_000_123_456_789,
        t_processed_ns=1_700_000_000_124_000_000,
        t_sent_ns=1_700_000_000_125_000_001,
        tip_px=(101.125, 99.5),
        speed_px_s=40.0,
        moving=True,
        velocity_px_s=(30.0, -4.5),
        speed_mm_s=7.25,
        force_n=0.375,
        tip_mm=(1.5, -2.25, 310.0),
        shape=quantise_shape(np.column_stack([np.linspace(0, 50, 30), np.sin(np.arange(30)), np.full(30, 300.0)])),
        stages=Stages(t_3d_done_ns=1_700_000_000_124_500_000),
        manip=Manip(depth_mm=55.5, rotation_deg=-90.0, last_command_seq=4242, t_last_command_applied_ns=123),
        relay=Relay(t_received_ns=5, t_relayed_ns=6, offset_ns=-(2**62), offset_error_ns=150_000),
    ),
    Telemetry(3, 1, 2, 3, (1.0, 2.0), 0.0, False, velocity_px_s=(1.0, 2.0), speed_mm_s=None),
]


def _run_node(payload: dict[str, Any]) -> dict[str, Any]:
    proc = subprocess.run(
        [NODE, str(MIRROR_JS), str(PROTOCOL_JS)],
        input=json.dumps(payload),
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _expected(t: Telemetry) -> dict[str, Any]:
    def s(v: int) -> str:
        return str(v)

    return {
        "frame_id": t.frame_id,
        "t_capture_ns": s(t.t_capture_ns),
        "t_processed_ns": s(t.t_processed_ns),
        "t_sent_ns": s(t.t_sent_ns),
        "tip_px": list(t.tip_px) if t.tip_px else None,
        "speed_px_s": t.speed_px_s,
        "moving": t.moving,
        "velocity_px_s": list(t.velocity_px_s) if t.velocity_px_s else None,
        "speed_mm_s": t.speed_mm_s,
        "force_n": t.force_n,
        "tip_mm": list(t.tip_mm) if t.tip_mm else None,
        "stages": {"t_3d_done_ns": s(t.stages.t_3d_done_ns)} if t.stages else None,
        "manip": (
            {
                "depth_mm": t.manip.depth_mm,
                "rotation_deg": t.manip.rotation_deg,
                "last_command_seq": t.manip.last_command_seq,
                "t_last_command_applied_ns": s(t.manip.t_last_command_applied_ns),
            }
            if t.manip
            else None
        ),
        "relay": (
            {k: s(getattr(t.relay, k)) for k in ("t_received_ns", "t_relayed_ns", "offset_ns", "offset_error_ns")}
            if t.relay
            else None
        ),
        "unknown_sections": list(t.unknown_sections),
    }


def test_js_decodes_python_frames_and_reencodes_them_identically() -> None:
    raws = [encode_telemetry(t) for t in GOLDEN]
    raws.append(raws[0] + bytes([0x7E, 2, 0, 0xAA, 0xBB]))  # an unknown section: skipped by both
    bad = [raws[2][:43], raws[2][:50], b"\x02" + raws[0][1:], raws[0][:1] + b"\x09" + raws[0][2:]]
    bad.append(raws[0] + bytes([0x01, 8, 0]) + bytes(8))
    jpeg = b"\xff\xd8\xff\xe0" + bytes(range(40)) + b"\xff\xd9"
    image = encode_image_frame(ImageFrame(5, 6, 7, 8, 640, 480, "front", jpeg, Relay(1, 2, 3, 4)))
    out = _run_node({"frames": [r.hex() for r in raws], "bad": [b.hex() for b in bad], "images": [image.hex()]})

    for raw, js, js_num, re in zip(raws, out["decoded"], out["decodedNumber"], out["reencoded"], strict=True):
        py = decode_telemetry(raw)
        exp = _expected(py)
        got = {k: js[k] for k in exp}
        assert got == exp
        assert js["size"] == len(raw)
        assert js_num["t_capture_ns"] == float(py.t_capture_ns) or math.isclose(js_num["t_capture_ns"], py.t_capture_ns)
        if py.shape is not None:
            assert js["shape"]["n"] == len(py.shape.q)
            assert js["shape"]["q"] == py.shape.q.reshape(-1).tolist()
            assert np.array_equal(np.array(js["shape"]["points_mm"]), py.shape.points_mm)
        if py.unknown_sections:
            assert re == raw[: len(raw) - 5].hex()  # JS drops what it does not know, like Python would
        else:
            assert re == raw.hex(), "JS re-encoding differs from the Python bytes"

    assert out["badCodes"] == ["truncated", "truncated", "bad_version", "unknown_type", "bad_section"]
    img = out["images"][0]
    assert img["kind"] == 2 and img["camera"] == "front" and img["width"] == 640 and img["jpeg"] == jpeg.hex()
    assert img["relay"] == {"t_received_ns": "1", "t_relayed_ns": "2", "offset_ns": "3", "offset_error_ns": "4"}


def test_js_and_python_agree_on_the_capture_time_on_the_operation_clock() -> None:
    """``captureOnOperationClock`` (protocol.js, the page's delay readout) and ``capture_on_operation_clock``
    (the operation site, the delay statistics, the 3D scene) give the same time, or both none, for 300 seeded
    frames: relayed with a synchronised offset, relayed before sync (offset error -1), not relayed, extremes."""
    rng = random.Random(18)
    i64 = (-(2**63), 2**63 - 1)
    frames = []
    for k in range(300):
        t_cap = rng.choice([rng.randint(0, 2**53), rng.randint(*i64), 0])
        relay = None
        if k % 3:
            err = rng.choice([-1, 0, rng.randint(1, 10**7)])
            relay = Relay(rng.randint(*i64), rng.randint(*i64), rng.randint(*i64), err)
        frames.append(Telemetry(k, t_cap, 0, 0, None, 0.0, False, relay=relay))
    out = _run_node({"frames": [encode_telemetry(f).hex() for f in frames], "bad": [], "images": []})
    want = [capture_on_operation_clock(f) for f in frames]
    assert out["captures"] == [None if w is None else str(w) for w in want]
    assert [c is None for c in out["capturesNumber"]] == [w is None for w in want]
    assert sum(w is None for w in want) > 50 and sum(w is not None for w in want) > 50


def _json_type(annotation: Any) -> str:
    args = typing.get_args(annotation)
    if args:
        return "|".join("null" if a is type(None) else _json_type(a) for a in args)
    return {float: "number", int: "number", bool: "boolean", str: "string"}[annotation]


def test_js_status_fields_match_the_typed_status() -> None:
    """The page's list of the status fields (protocol.js STATUS_FIELDS) is the typed StatusMsg.state, name for
    name and JSON type for type; and a status the surgery site sends parses back to the same model."""
    out = _run_node({"frames": [], "bad": [], "images": []})
    expected = {n: _json_type(f.annotation) for n, f in m.SurgeryStatus.model_fields.items()}
    assert out["statusFields"] == expected
    sent = m.StatusMsg(t_ns=5, state=m.SurgeryStatus(armed=True, holding=True, hold_ms=12.5, last_command_seq=7))
    assert m.parse_message(m.dump_message(sent)) == sent


def test_js_messages_types_and_required_fields_match_python() -> None:
    out = _run_node({"frames": [], "bad": [], "images": []})
    assert out["types"] == list(m._TYPES)
    union = m.Message.__origin__.__args__  # type: ignore[attr-defined]
    for cls in union:
        kind = cls.model_fields["type"].default
        required = sorted(n for n, f in cls.model_fields.items() if f.is_required())
        assert sorted(out["required"][kind]) == required, kind
    parsed = [m.parse_message(t) for t in out["made"]]
    assert [type(p).__name__ for p in parsed] == [
        "CommandMsg",
        "StopMsg",
        "PingMsg",
        "DrawnMsg",
        "FeedbackModeMsg",
        "JoinMsg",
        "ControlMsg",
    ]
    cmd = parsed[0]
    assert isinstance(cmd, m.CommandMsg)
    assert (cmd.seq, cmd.insert_mm_s, cmd.rotate_deg_s, cmd.source, cmd.deadman) == (7, 2.5, -30.0, "gamepad", False)
    assert out["parseCodes"] == ["bad_json", "bad_json", "unknown_type", "bad_version", "invalid"]
