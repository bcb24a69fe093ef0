"""Calibrate the simulator's stereo pair from its rendered chessboard views (how ``calibration/sim_stereo.yaml``
is made), and the true extrinsics to compare with.

Regenerate the file (about 20 s)::

    .venv/bin/python -m app.sim.simcal --views 40 --seed 0 --out calibration/sim_stereo.yaml

which is the same as rendering the views to disk and calibrating them as a user would::

    telecath sim chessboard --views 40 --out /tmp/cb
    telecath calibrate-stereo --left /tmp/cb/left --right /tmp/cb/right --inner 8x6 --square-mm 25 \\
        --out calibration/sim_stereo.yaml

Only the benchmark and tests compare the result with :func:`true_extrinsics` (the simulator's own cameras); the
reconstruction never sees them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.stereo.calibration import Detection, detect_corners
from app.stereo.stereo_calibration import StereoResult, calibrate_stereo

__all__ = ["SQUARE_MM", "sim_detections", "sim_stereo_calibration", "true_extrinsics"]

SQUARE_MM = 25.0
INNER = (8, 6)


def sim_detections(n_views: int = 20, seed: int = 0) -> tuple[list[Detection], list[Detection], object]:
    """Render ``n_views`` chessboard poses in the simulator's left/right cameras and detect their corners.

    Returns ``(left, right, views)``; ``views`` are the simulator's :class:`ChessboardView` (with truth).
    """
    from app.sim.cameras import paper_stereo_pair
    from app.sim.chessboard import chessboard_views

    left, right = paper_stereo_pair()
    views = chessboard_views({"left": left, "right": right}, n_views=n_views, square_mm=SQUARE_MM, seed=seed)
    dl = [Detection(f"left_{i:03d}", detect_corners(v.images["left"], INNER)) for i, v in enumerate(views)]
    dr = [Detection(f"right_{i:03d}", detect_corners(v.images["right"], INNER)) for i, v in enumerate(views)]
    return dl, dr, views


def sim_stereo_calibration(n_views: int = 20, seed: int = 0) -> StereoResult:
    """Calibrate the simulator's stereo pair from ``n_views`` rendered chessboard views (Zhang + stereo)."""
    dl, dr, _ = sim_detections(n_views, seed)
    return calibrate_stereo(dl, dr, INNER, SQUARE_MM, (640, 480))


def true_extrinsics() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(R, T, T_world_left)`` of the simulator's pair: ``x_right = R x_left + T``; the left camera's
    ``T_world_camera`` (4x4), which places left-camera shapes in the simulator's world frame."""
    from app.sim.cameras import paper_stereo_pair

    left, right = paper_stereo_pair()
    T_rl = right.T_camera_world @ left.T_world_camera
    return T_rl[:3, :3].copy(), T_rl[:3, 3].reshape(3, 1).copy(), left.T_world_camera.copy()


def main(argv: Sequence[str] | None = None) -> int:
    from app.stereo.calib_io import write_stereo

    ap = argparse.ArgumentParser(description="calibrate the simulator's stereo pair from its chessboard views")
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="calibration/sim_stereo.yaml")
    args = ap.parse_args(argv)
    res = sim_stereo_calibration(args.views, args.seed)
    st = res.stereo
    write_stereo(
        args.out,
        st,
        comment=(
            f"simulator stereo pair (app.sim.cameras.paper_stereo_pair), calibrated from {len(res.used)} rendered "
            f"chessboard views (seed {args.seed}); regenerate: python -m app.sim.simcal --out {args.out}"
        ),
    )
    print(
        f"wrote {args.out}: left RMS {res.left.rms_px:.4f} px, right RMS {res.right.rms_px:.4f} px, "
        f"stereo RMS {st.rms:.4f} px, baseline {st.baseline_mm:.2f} mm, rejected {len(res.rejected)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
