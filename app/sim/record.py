"""Recorded data sets from the simulator: frames, videos, ground truth, calibration, phantom (adapter: file I/O).

Layout of ``telecath sim record --out DIR``::

    DIR/meta.json                 seed, fps, cameras, frame count, hard cases, render settings
    DIR/commands.jsonl            the command script that was played (reproducible with the same seed)
    DIR/truth.jsonl               one ground-truth object per frame (keys: app/sim/truth.py), frame order
    DIR/<camera>/000001.png ...   every frame of every camera (BGR PNG; only with ``png=True`` / ``--png``)
    DIR/<camera>.avi              the same frames as an MJPG video at the camera's fps
    DIR/calib/<camera>.yaml       OpenCV FileStorage: camera_matrix, distortion_coefficients, image_width,
                                  image_height, T_camera_world (4x4 mm, world -> camera), fps
    DIR/phantom.json, phantom.stl the vessel tree and its watertight surface mesh

Commands script: JSON lines ``{"t": 1.5, "insert_mm_s": 5, "rotate_deg_s": 0}`` or ``{"t": 9, "stop": "why"}``,
applied at time ``t`` (seconds from the start) in order.
"""

from __future__ import annotations

import itertools
import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from app.errors import InputFileError, SafetyError
from app.interfaces import ManipulatorLimits
from app.sim.cameras import CameraModel
from app.sim.catheter import rotation_for_branch
from app.sim.chessboard import chessboard_views
from app.sim.mesh import export_mesh, phantom_mesh, save_phantom
from app.sim.phantom import VesselTree
from app.sim.render import HardCases, RenderSettings
from app.sim.truth import truth_to_json
from app.sim.world import SimWorld

__all__ = [
    "Command",
    "default_script",
    "read_script",
    "record",
    "tour_script",
    "write_calibration",
    "write_chessboard",
]


@dataclass(frozen=True, slots=True)
class Command:
    t_s: float
    insert_mm_s: float = 0.0
    rotate_deg_s: float = 0.0
    stop: str | None = None


def read_script(path: str | Path) -> list[Command]:
    """Parse a commands JSON-lines file; raises :class:`InputFileError` naming the bad line."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"cannot read command script {str(p)!r}: {exc}") from exc
    out: list[Command] = []
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            raw = json.loads(line)
            if not isinstance(raw, dict):
                raise ValueError("not an object")
            cmd = Command(
                float(raw["t"]),
                float(raw.get("insert_mm_s", 0.0)),
                float(raw.get("rotate_deg_s", 0.0)),
                str(raw["stop"]) if "stop" in raw else None,
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise InputFileError(
                f'{p}:{n}: expected {{"t": seconds, "insert_mm_s": .., "rotate_deg_s": ..}}, got {line!r} ({exc})'
            ) from exc
        if not np.isfinite(cmd.t_s) or cmd.t_s < 0:
            raise InputFileError(f"{p}:{n}: t must be a time >= 0 s")
        out.append(cmd)
    return sorted(out, key=lambda c: c.t_s)


def default_script() -> list[Command]:
    """Insert, turn the tip, go on and come back: shows every motion in ten seconds."""
    return [
        Command(0.0, 10.0, 0.0),
        Command(3.0, 10.0, 60.0),
        Command(6.0, 0.0, -90.0),
        Command(7.0, -8.0, 0.0),
        Command(9.0, 0.0, 0.0),
    ]


def tour_script(
    tree: VesselTree,
    branch: str,
    start_depth_mm: float = 40.0,
    insert_mm_s: float = 10.0,
    limits: ManipulatorLimits | None = None,
) -> list[Command]:
    """Commands (insert + rotate only) that drive the catheter from ``start_depth_mm`` into ``branch``, as an
    operator would: turn the tip away from the side branches, insert to a few mm before the target's ostium,
    turn towards the target while creeping, insert into it, stop at its end. Starts at rotation 0.

    ``branch`` may be any branch of ``tree``; for the parent vessel's own continuation (e.g. the aortic arch)
    the tip stays turned away from the side branches.
    """
    lim = limits or ManipulatorLimits()
    target_rot = rotation_for_branch(tree, branch)
    chain = [tree.branch(branch)]
    while chain[-1].parent is not None:
        chain.append(tree.branch(chain[-1].parent))
    chain.reverse()
    s_j = 0.0
    for parent, child in itertools.pairwise(chain):
        s_j += float(parent.arclength_mm[child.parent_index])
    last = chain[-1]
    side_branch = last.parent is not None and last.parent_index < len(tree.branch(last.parent).points_mm) - 1
    w = min(90.0, lim.max_rotate_deg_s)
    away = (target_rot + 180.0) % 360.0
    if not side_branch:  # a continuation (or the root): point away from the side branches on the way
        on_path = {b.name for b in chain}
        kids = [c for b in chain for c in tree.children(b.name) if c.name not in on_path]
        away = (rotation_for_branch(tree, kids[0].name) + 180.0) % 360.0 if kids else 0.0
    cmds = [Command(0.0, 0.0, w)]
    t = away / w
    cmds.append(Command(t, insert_mm_s, 0.0))
    end = s_j + float(chain[-1].arclength_mm[-1]) + 5.0
    if side_branch:
        creep = 0.3 * insert_mm_s
        turn_s = 180.0 / min(150.0, lim.max_rotate_deg_s)
        lead = 3.0 + creep * turn_s  # start turning this far before the ostium
        t += max(0.0, (s_j - lead - start_depth_mm) / insert_mm_s)
        cmds.append(Command(t, creep, -min(150.0, lim.max_rotate_deg_s)))
        t += turn_s
        cmds.append(Command(t, insert_mm_s, 0.0))
        start_depth_mm = s_j - lead + creep * turn_s
    t += max(0.0, (end - start_depth_mm) / insert_mm_s)
    cmds.append(Command(t, 0.0, 0.0))
    return cmds


def write_calibration(cam: CameraModel, path: Path) -> None:
    """One camera as OpenCV FileStorage YAML (the names OpenCV's calibration samples use)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("camera_name", cam.name)
        fs.write("image_width", int(cam.size[0]))
        fs.write("image_height", int(cam.size[1]))
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
        fs.write("T_camera_world", cam.T_camera_world)
        fs.write("fps", float(cam.fps))
    finally:
        fs.release()


def record(
    out_dir: str | Path,
    seconds: float,
    script: Sequence[Command] | None = None,
    *,
    seed: int = 0,
    cameras: Iterable[str] = ("front", "left", "right"),
    hard: HardCases | None = None,
    render: RenderSettings | None = None,
    png: bool = False,
    video: bool = True,
    initial_depth_mm: float = 40.0,
    progress: bool | None = False,
) -> dict[str, object]:
    """Run the simulator for ``seconds`` of simulated time and write the data set; returns the meta dict.

    ``progress``: a tqdm bar on stderr (True), none (False), or only when stderr is a terminal (None).
    PNGs are off by default: at ~5 ms of CPU each they cost more than rendering and the MJPG videos together
    (three cameras: ~18 ms per frame with them, ~6 without; ``bench/sim_record.py``)."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = SimWorld(cameras, seed=seed, hard=hard, render=render, initial_depth_mm=initial_depth_mm)
    cmds = list(script) if script is not None else default_script()
    fps = world.fps
    n_frames = max(1, round(seconds * fps))
    (out / "calib").mkdir(exist_ok=True)
    for name, cam in world.camera_models().items():
        write_calibration(cam, out / "calib" / f"{name}.yaml")
    save_phantom(world.tree, out / "phantom.json")
    export_mesh(phantom_mesh(world.tree), out / "phantom.stl")
    with (out / "commands.jsonl").open("w", encoding="utf-8") as f:
        for c in cmds:
            d: dict[str, object] = {"t": c.t_s, "insert_mm_s": c.insert_mm_s, "rotate_deg_s": c.rotate_deg_s}
            if c.stop is not None:
                d = {"t": c.t_s, "stop": c.stop}
            f.write(json.dumps(d) + "\n")
    writers: dict[str, cv2.VideoWriter] = {}
    if png:
        for name in world.camera_names:
            (out / name).mkdir(exist_ok=True)
    if video:
        for name in world.camera_names:
            w, h = world.camera_models()[name].size
            vw = cv2.VideoWriter(str(out / f"{name}.avi"), cv2.VideoWriter.fourcc(*"MJPG"), fps, (w, h), True)
            if not vw.isOpened():
                raise InputFileError(f"cannot open an MJPG video writer for {out / f'{name}.avi'}")
            writers[name] = vw
    refused = 0
    pending = list(cmds)
    try:
        bar = tqdm(
            total=n_frames,
            desc="sim record",
            unit="frame",
            file=sys.stderr,
            disable=None if progress is None else not progress,
            leave=False,
        )
        with bar, (out / "truth.jsonl").open("w", encoding="utf-8") as tf:
            for k in range(n_frames):
                t_ns = round(k * 1e9 / fps)
                while pending and pending[0].t_s * 1e9 <= t_ns:
                    c = pending.pop(0)
                    c_ns = round(c.t_s * 1e9)
                    if c.stop is not None:
                        world.stop(c.stop, c_ns)
                        continue
                    try:
                        world.command(c.insert_mm_s, c.rotate_deg_s, c_ns)
                    except SafetyError:
                        refused += 1
                frame = world.grab(t_ns)
                assert frame.truth is not None
                tf.write(json.dumps(truth_to_json(frame.truth)) + "\n")
                for name, img in frame.images.items():
                    bgr = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
                    if png:
                        cv2.imwrite(str(out / name / f"{k + 1:06d}.png"), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    if name in writers:
                        writers[name].write(bgr)
                bar.update(1)
            bar.refresh()  # the last count is shown even when tqdm's rate limit skipped drawing it
    finally:
        for vw in writers.values():
            vw.release()
    meta: dict[str, object] = {
        "seed": seed,
        "fps": fps,
        "frames": n_frames,
        "seconds": n_frames / fps,
        "cameras": list(world.camera_names),
        "phantom": world.phantom_name,
        "hard_cases": asdict(world.hard),
        "render": asdict(world.settings),
        "refused_commands": refused,
        "camera_models": world.hello_camera_models(),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    return meta


def write_chessboard(
    out_dir: str | Path,
    views: int = 20,
    square_mm: float = 25.0,
    seed: int = 0,
    cameras: Sequence[str] = ("left", "right"),
    epipolar_aligned: bool = False,
) -> dict[str, object]:
    """Write ``DIR/<camera>/view_NN.png`` chessboard images, ``DIR/truth.json`` (poses and corners) and the
    true calibration ``DIR/calib/<camera>.yaml``."""
    from app.sim.world import default_cameras

    out = Path(out_dir)
    models = {n: m for n, m in default_cameras(epipolar_aligned=epipolar_aligned).items() if n in cameras}
    vs = chessboard_views(models, views, square_mm, seed)
    (out / "calib").mkdir(parents=True, exist_ok=True)
    for name, cam in models.items():
        (out / name).mkdir(exist_ok=True)
        write_calibration(cam, out / "calib" / f"{name}.yaml")
    truth = []
    for i, v in enumerate(vs):
        for name, img in v.images.items():
            cv2.imwrite(str(out / name / f"view_{i:02d}.png"), img)
        truth.append(
            {
                "view": i,
                "T_world_board": v.T_world_board.tolist(),
                "T_camera_board": {n: T.tolist() for n, T in v.T_camera_board.items()},
                "corners_px": {n: np.round(c, 4).tolist() for n, c in v.corners_px.items()},
            }
        )
    meta = {"pattern_size": [8, 6], "square_mm": square_mm, "views": truth, "cameras": list(models)}
    (out / "truth.json").write_text(json.dumps(meta), encoding="utf-8")
    return meta
