"""``telecath wiimote list|watch|decode|simulate`` and ``telecath pose`` (offline pose of recorded IR frames)."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from app.errors import ConfigError, InputFileError, ProtocolError
from app.wiimote import reports as rp

__all__ = ["decode_to_json", "iter_ir_frames", "register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``wiimote`` and ``pose`` to ``telecath``."""
    w = sub.add_parser(
        "wiimote",
        help="Wiimote over HID: list, watch live, decode a report, simulate IR frames",
        description="A Nintendo Wiimote over HID (hidapi) or simulated: list the ones paired, watch one live, "
        "decode an input report, or write simulated IR frames for telecath pose (docs/wiimote.md).",
    )
    wsub = w.add_subparsers(dest="wiimote_command", metavar="ACTION", required=True)
    p = wsub.add_parser(
        "list",
        help="list the Wiimotes hidapi can see",
        description="List the Wiimotes hidapi can see (vendor 0x057e): path, product and serial.",
    )
    p.set_defaults(func=_cmd_list)
    p = wsub.add_parser(
        "watch",
        help="live buttons, accelerometer and IR points in the terminal",
        description="Show a Wiimote's buttons, accelerometer and IR points live in the terminal (a real one, or "
        "the simulator with --sim).",
    )
    p.add_argument("--sim", action="store_true", help="use the simulated Wiimote instead of a real one")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--rate", type=float, default=10.0, help="terminal refresh rate in Hz (default 10)")
    p.set_defaults(func=_cmd_watch)
    p = wsub.add_parser(
        "decode",
        help="decode one input report given as hex bytes, report id first; prints JSON",
        description="Decode one Wiimote input report given as hex bytes (report id first) and print it as JSON.",
    )
    p.add_argument("hex", nargs="+", help='e.g. "33 00 00 80 80 9a ff ff ff ..." or 3300008080...')
    p.add_argument(
        "--calibration",
        help="the 10-byte accelerometer calibration block as hex (default: a real Wiimote's, xwiimote doc/eeprom.dump)",
    )
    p.set_defaults(func=_cmd_decode)
    p = wsub.add_parser(
        "simulate",
        help="write simulated IR frames (robot sweep) as JSON lines for telecath pose",
        description="Write the simulated Wiimote's IR frames of a robot sweep past the 4-LED beacon as JSON lines "
        "(input of telecath pose), optionally with the true poses.",
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of the sweep in seconds (default 5)")
    p.add_argument("--noise-px", type=float, default=0.5, help="IR point noise, σ in pixels (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")
    p.add_argument("--beacon", help="beacon JSON (default: the recommended non-coplanar beacon)")
    p.add_argument("--out", required=True, help="frames .jsonl to write")
    p.add_argument(
        "--truth", help="also write the true poses as CSV (same columns as telecath pose; default: not written)"
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser(
        "pose",
        help="6-DoF pose of recorded Wiimote IR frames (JSON lines) against a 4-LED beacon",
        description="Estimate the 6-DoF pose of recorded Wiimote IR frames (JSON lines) against a 4-LED beacon "
        "(paper 001) and write one CSV row per frame.",
    )
    p.add_argument("--ir", required=True, help='frames, one JSON object a line: {"t": s, "points": [[u, v], ...]}')
    p.add_argument("--beacon", required=True, help='beacon JSON: {"leds_mm": [[x, y, z] x 4]}')
    p.add_argument(
        "--method",
        choices=["calibrated", "dual-quaternion", "sqpnp", "ippe"],
        default="calibrated",
        help="pose solver (default calibrated)",
    )
    p.add_argument(
        "--filter",
        choices=["imm", "kalman", "none"],
        default="imm",
        help="smoothing: imm = two-model still/moving filter, kalman = one constant-velocity model (default imm)",
    )
    p.add_argument("--sigma-px", type=float, default=0.58, help="pixel noise the Kalman filter assumes (default 0.58)")
    p.add_argument("--out", required=True, help="poses CSV: t,tx_mm,ty_mm,tz_mm,rx_deg,ry_deg,rz_deg")
    p.set_defaults(func=_cmd_pose)


# --- list / watch -----------------------------------------------------------------------------------------
def _cmd_list(args: argparse.Namespace) -> int:
    from app.wiimote.device import list_wiimotes

    found = list_wiimotes()
    if not found:
        print(
            "no Wiimote found (vendor 0x057e, product 0x0306/0x0330); pair it first, see docs/wiimote.md",
            file=sys.stderr,
        )
        return 1
    for d in found:
        print(f"{d.path.decode(errors='replace')}\t0x057e:0x{d.product_id:04x}\t{d.product}\t{d.serial}")
    return 0


def _cmd_watch(args: argparse.Namespace) -> int:
    from app.wiimote.device import WiimoteReader, hid_opener
    from app.wiimote.simulated import SimulatedWiimote, robot_sweep

    if args.sim:
        sim = SimulatedWiimote(trajectory=robot_sweep)
        reader = WiimoteReader(sim.open)
    else:
        from app.errors import DeviceError
        from app.wiimote.device import list_wiimotes

        if not list_wiimotes():  # fail fast instead of retrying forever
            raise DeviceError(
                "no Wiimote found (vendor 0x057e, product 0x0306/0x0330): pair it first (docs/wiimote.md) or use --sim"
            )
        reader = WiimoteReader(hid_opener())
    latest: dict[str, Any] = {}
    lock = threading.Lock()

    def on_report(t_ns: int, rep: rp.InputReport) -> None:
        with lock:
            latest["report"] = rep

    def on_state(state: str, detail: str) -> None:
        print(f"[{state}] {detail}", file=sys.stderr)

    reader.start(on_report, on_state)
    end = time.monotonic() + args.seconds if args.seconds > 0 else math.inf
    try:
        while time.monotonic() < end:
            time.sleep(1.0 / max(args.rate, 0.1))
            with lock:
                rep = latest.pop("report", None)
            if isinstance(rep, rp.DataReport):
                print(_watch_line(rep, reader.calibration), flush=True)
    finally:
        reader.stop()
    return 0


def _watch_line(rep: rp.DataReport, cal: rp.AccelCalibration | None) -> str:
    parts = [f"0x{rep.report_id:02x}", "buttons=" + (",".join(sorted(rep.buttons)) or "-")]
    if rep.accel is not None:
        g = cal.calibrate(rep.accel) if cal else None
        parts.append(f"accel={rep.accel.as_tuple()}" + (f" g=({g[0]:+.2f},{g[1]:+.2f},{g[2]:+.2f})" if g else ""))
    pts = " ".join(f"({p.u},{p.v})" for p in rep.ir_points)
    parts.append(f"ir[{len(rep.ir_points)}]={pts or '-'}")
    return "  ".join(parts)


# --- decode -----------------------------------------------------------------------------------------------
def _parse_hex(words: list[str]) -> bytes:
    text = "".join(words).replace("0x", "").replace("0X", "").replace(":", "").replace(",", "").replace(" ", "")
    try:
        return bytes.fromhex(text)
    except ValueError as exc:
        raise ProtocolError(
            f"not hex bytes: {' '.join(words)!r} ({exc}); give e.g. 33 00 00 80 80 9a ...", "bad_hex"
        ) from exc


def decode_to_json(data: bytes, calibration: rp.AccelCalibration | None = None) -> dict[str, Any]:
    """The JSON-ready view of one input report (what ``telecath wiimote decode`` prints)."""
    from app.wiimote.simulated import SIM_CALIBRATION

    rep = rp.decode_input(data)
    cal = calibration or rp.AccelCalibration.from_bytes(SIM_CALIBRATION)
    out: dict[str, Any] = {"report_id": f"0x{rep.report_id:02x}", "buttons": sorted(rep.buttons)}
    if isinstance(rep, rp.StatusReport):
        out.update(
            type="status",
            battery=rep.battery,
            battery_low=rep.battery_low,
            extension=rep.extension,
            speaker=rep.speaker,
            ir=rep.ir,
            leds=list(rep.leds),
        )
    elif isinstance(rep, rp.ReadReply):
        out.update(
            type="read_reply",
            size=rep.size,
            error=rep.error,
            address=f"0x{rep.address_low:04x}",
            data=rep.data.hex(" "),
        )
    elif isinstance(rep, rp.Ack):
        out.update(type="ack", acked=f"0x{rep.acked_id:02x}", error=rep.error)
    else:
        out["type"] = "data"
        if rep.accel is not None:
            out["accel"] = {"raw": list(rep.accel.as_tuple()), "g": [round(v, 4) for v in cal.calibrate(rep.accel)]}
        if rep.interleaved is not None:
            out["interleaved_accel"] = {"byte": rep.interleaved[0], "z_bits": rep.interleaved[1]}
        if rep.ir is not None:
            out["ir_format"] = rep.ir_format
            out["ir"] = [
                {
                    "slot": i,
                    "x": p.x,
                    "y": p.y,
                    "u": p.u,
                    "v": p.v,
                    "size": p.size,
                    **({"bbox": list(p.bbox), "intensity": p.intensity} if p.bbox is not None else {}),
                }
                for i, p in enumerate(rep.ir)
                if p is not None
            ]
    return out


def _cmd_decode(args: argparse.Namespace) -> int:
    cal = rp.AccelCalibration.from_bytes(_parse_hex([args.calibration])) if args.calibration else None
    print(json.dumps(decode_to_json(_parse_hex(args.hex), cal), indent=1))
    return 0


# --- simulate / pose --------------------------------------------------------------------------------------
def _cmd_simulate(args: argparse.Namespace) -> int:
    from app.wiimote.beacon import DEFAULT_BEACON, load_beacon
    from app.wiimote.simulated import SimulatedWiimote, robot_sweep

    beacon = load_beacon(args.beacon) if args.beacon else DEFAULT_BEACON
    sim = SimulatedWiimote(beacon, noise_px=args.noise_px, seed=args.seed, trajectory=robot_sweep)
    for out in [*rp.ir_init_sequence(rp.IR_MODE_EXTENDED), rp.encode_report_mode(0x33)]:
        sim.handle_output(out)
    truth_f = open(args.truth, "w", newline="") if args.truth else None  # noqa: SIM115 - closed below
    tw = csv.writer(truth_f) if truth_f else None
    if tw:
        tw.writerow(CSV_HEADER)
    with open(args.out, "w") as f:
        for k in range(int(args.seconds * 100)):
            t_ns = k * 10_000_000
            (data,) = sim.tick(t_ns)
            rep = rp.decode_input(data)
            assert isinstance(rep, rp.DataReport)
            pts = [[p.u, p.v] for p in rep.ir_points]
            f.write(json.dumps({"t": round(t_ns * 1e-9, 3), "points": pts}) + "\n")
            if tw and sim.last_truth is not None:
                tw.writerow(_row(round(t_ns * 1e-9, 3), sim.last_truth.inverse()))
    if truth_f:
        truth_f.close()
    return 0


CSV_HEADER = ["t", "tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"]


def _row(t: float, pose: Any) -> list[str]:
    if pose is None:
        return [repr(t), "", "", "", "", "", ""]
    rv = np.degrees(pose.rvec)
    return [repr(t), *(f"{v:.4f}" for v in pose.t), *(f"{v:.5f}" for v in rv)]


def iter_ir_frames(lines: TextIO) -> Iterator[tuple[int, float, np.ndarray] | tuple[int, InputFileError]]:
    """(line_no, t_s, points (k, 2)) per good line, (line_no, error) per bad one; blank lines are skipped."""
    last_t = -math.inf
    for no, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
            if not isinstance(doc, dict) or "t" not in doc or "points" not in doc:
                raise ValueError('expected an object {"t": seconds, "points": [[x, y], ...]}')
            t = float(doc["t"])
            pts = np.asarray(doc["points"], dtype=float)
            if pts.size == 0:
                pts = pts.reshape(0, 2)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) > 4:
                raise ValueError(f"points must be 0-4 pairs [x, y], got shape {list(pts.shape)}")
            if not (math.isfinite(t) and np.isfinite(pts).all()):
                raise ValueError("t and points must be finite numbers")
            if t < last_t:
                raise ValueError(f"t = {t} goes back in time (previous frame t = {last_t})")
        except (ValueError, TypeError) as exc:
            yield no, InputFileError(f"line {no}: {exc}")
            continue
        last_t = t
        yield no, t, pts


def _cmd_pose(args: argparse.Namespace) -> int:
    from app.wiimote.beacon import load_beacon
    from app.wiimote.imm import PoseIMM
    from app.wiimote.kalman import PoseKalman
    from app.wiimote.pipeline import PosePipeline, make_solver

    beacon = load_beacon(args.beacon)
    if args.method == "ippe" and not beacon.planar:
        raise ConfigError("--method ippe needs a planar beacon (all 4 LEDs in one plane); use sqpnp or calibrated")
    kf = {"imm": PoseIMM, "kalman": PoseKalman}.get(args.filter)
    pipe = PosePipeline(beacon, make_solver(args.method), kf() if kf else None, sigma_px=args.sigma_px)
    try:
        src = open(args.ir)  # noqa: SIM115 - closed below
    except OSError as exc:
        raise InputFileError(f"cannot read IR frames {args.ir}: {exc}") from exc
    bad = frames = posed = 0
    with src, open(Path(args.out), "w", newline="") as out:
        w = csv.writer(out)
        w.writerow(CSV_HEADER)
        for item in iter_ir_frames(src):
            if len(item) == 2:
                bad += 1
                print(f"telecath pose: {args.ir}: {item[1]} (skipped)", file=sys.stderr)
                continue
            _, t, pts = item
            res = pipe.process(round(t * 1e9), pts)
            frames += 1
            posed += res.filtered is not None
            w.writerow(_row(t, res.filtered))
    print(f"telecath pose: {frames} frames, {posed} with a pose, {bad} bad lines -> {args.out}", file=sys.stderr)
    return 1 if bad else 0
