"""``telecath sim record|chessboard|snapshot``: data sets from the simulator (docs/simulator.md)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from app.errors import ConfigError

__all__ = ["register"]


def _cameras(text: str) -> tuple[str, ...]:
    from app.sim.world import CAMERA_NAMES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in CAMERA_NAMES]
    if bad or not names:
        raise ConfigError(f"--cameras: unknown camera(s) {bad or text!r}; choose from {','.join(CAMERA_NAMES)}")
    return names


def _hard(args: argparse.Namespace) -> object:
    from app.sim.render import HardCases

    return HardCases(
        bubbles=args.bubbles,
        epipolar_aligned=args.epipolar_aligned,
        timing_offset_ms=args.timing_offset_ms,
        refraction=args.refraction,
    )


def _record(args: argparse.Namespace) -> int:
    from app.sim.record import read_script, record, tour_script
    from app.sim.render import RenderSettings

    if not args.seconds > 0:
        raise ConfigError("--seconds must be > 0")
    if args.script and args.tour:
        raise ConfigError("give --script or --tour, not both")
    script = read_script(args.script) if args.script else None
    if args.tour:
        from app.sim.phantom import default_phantom

        tree = default_phantom()
        if args.tour not in tree.branch_names:
            raise ConfigError(f"--tour: unknown branch {args.tour!r}; choose from {', '.join(tree.branch_names)}")
        script = tour_script(tree, args.tour, args.initial_depth_mm)
    t0 = time.perf_counter()
    meta = record(
        args.out,
        args.seconds,
        script,
        seed=args.seed,
        cameras=_cameras(args.cameras),
        hard=_hard(args),  # type: ignore[arg-type]
        render=RenderSettings(style=args.style),
        png=args.png,
        initial_depth_mm=args.initial_depth_mm,
        progress=True if args.progress else None,
    )
    took = time.perf_counter() - t0
    frames, cams = int(meta["frames"]), list(meta["cameras"])  # type: ignore[call-overload]
    print(
        f"wrote {frames} frames x {len(cams)} cameras ({','.join(cams)}) to {args.out} in {took:.1f} s "
        f"({float(meta['seconds']) / took:.2f}x real time{', with PNGs' if args.png else ''})"  # type: ignore[arg-type]
    )
    return 0


def _chessboard(args: argparse.Namespace) -> int:
    from app.sim.record import write_chessboard

    if args.views < 1:
        raise ConfigError("--views must be >= 1")
    write_chessboard(
        args.out, args.views, args.square_mm, args.seed, _cameras(args.cameras), epipolar_aligned=args.epipolar_aligned
    )
    print(f"wrote {args.views} chessboard views (8x6 inner corners, {args.square_mm:g} mm) to {args.out}")
    return 0


def _snapshot(args: argparse.Namespace) -> int:
    import cv2

    from app.sim.catheter import rotation_for_branch
    from app.sim.render import RenderSettings
    from app.sim.world import SimWorld

    world = SimWorld(
        ("front", "left", "right"), seed=args.seed, render=RenderSettings(style=args.style), initial_depth_mm=0.0
    )
    # Steer the tip into the left common carotid, as an operator would: point away while passing the
    # left subclavian, then turn towards the carotid.
    target = rotation_for_branch(world.tree, "left_common_carotid")
    world.catheter.rotation_deg = target + 180.0
    world.catheter.advance(165.0)
    world.catheter.rotation_deg = target
    world.catheter.advance(args.depth_mm - 165.0)
    frame = world.grab(0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, img in frame.images.items():
        cv2.imwrite(str(out / f"sim_{name}.png"), img)
    print(f"wrote sim_front.png, sim_left.png, sim_right.png to {out} (tip in {frame.truth['branch']})")  # type: ignore[index]
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``telecath sim ...``."""
    p = sub.add_parser(
        "sim",
        help="simulator data sets: record, chessboard, snapshot",
        description="Data sets from the simulator (the aortic-arch phantom seen by the papers' cameras): a "
        "recording with ground truth, chessboard views for calibration, or one snapshot (docs/simulator.md).",
    )
    s = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    s.required = True

    r = s.add_parser(
        "record",
        help="record frames, videos, ground truth, calibration and phantom",
        description="Run the simulator for --seconds of simulated time under a command script and write, for "
        "each camera, an MJPG video (and PNG frames with --png), the ground truth per frame (truth.jsonl, "
        "frame_id from 1), the calibration and the phantom (layout in docs/simulator.md). Shows progress.",
    )
    r.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to record (default 10)")
    r.add_argument("--out", required=True, help="output folder (created if missing)")
    r.add_argument("--script", help="commands JSON lines {t, insert_mm_s, rotate_deg_s} (default: insert, turn, back)")
    r.add_argument(
        "--tour", metavar="BRANCH", help="drive into BRANCH (e.g. left_common_carotid); ~25 s (default: the --script)"
    )
    r.add_argument(
        "--initial-depth-mm", type=float, default=40.0, help="catheter inserted at the start in mm (default 40)"
    )
    r.add_argument(
        "--seed", type=int, default=0, help="random seed (noise, bubbles); same seed = same data (default 0)"
    )
    r.add_argument(
        "--cameras", default="front,left,right", help="comma list of front,left,right (default front,left,right)"
    )
    r.add_argument(
        "--style",
        choices=("silicone", "xray"),
        default="silicone",
        help="look: silicone phantom in colour, or an X-ray-like grey (default silicone)",
    )
    r.add_argument(
        "--png",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="also write every frame as DIR/<camera>/000001.png ... (default: off, videos and truth only; "
        "PNGs cost ~3x the rest)",
    )
    r.add_argument(
        "--progress",
        action="store_true",
        help="show the progress bar even when not a terminal (default: terminal only)",
    )
    for q in (r,):
        q.add_argument("--bubbles", type=int, default=0, help="hard case: N drifting bubbles/glints (default 0)")
        q.add_argument("--epipolar-aligned", action="store_true", help="hard case: level stereo baseline (default off)")
        q.add_argument(
            "--timing-offset-ms",
            type=float,
            default=0.0,
            help="hard case: right camera earlier by this many ms (default 0)",
        )
        q.add_argument("--refraction", action="store_true", help="hard case: refraction through the wall (default off)")
    r.set_defaults(func=_record)

    c = s.add_parser(
        "chessboard",
        help="render 8x6-corner chessboard views for calibration",
        description="Render chessboard views (8x6 inner corners) seen by the simulated cameras, with the true "
        "poses, corners and calibration, as input for telecath calibrate / calibrate-stereo.",
    )
    c.add_argument("--views", type=int, default=20, help="number of board poses (default 20)")
    c.add_argument("--out", required=True, help="output folder (created if missing)")
    c.add_argument("--square-mm", type=float, default=25.0, help="square size in mm (default 25)")
    c.add_argument("--seed", type=int, default=0, help="random seed of the poses (default 0)")
    c.add_argument("--cameras", default="left,right", help="comma list of front,left,right (default left,right)")
    c.add_argument("--epipolar-aligned", action="store_true", help="the level stereo rig of that hard case")
    c.set_defaults(func=_chessboard)

    n = s.add_parser(
        "snapshot",
        help="write one picture per camera (docs/img/sim_*.png)",
        description="Write one picture per camera (sim_front.png, sim_left.png, sim_right.png) with the catheter "
        "steered into the left common carotid.",
    )
    n.add_argument("--out", default="docs/img", help="output folder (default docs/img)")
    n.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    n.add_argument("--depth-mm", type=float, default=215.0, help="insertion depth in mm (default 215)")
    n.add_argument("--style", choices=("silicone", "xray"), default="silicone", help="look (default silicone)")
    n.set_defaults(func=_snapshot)
