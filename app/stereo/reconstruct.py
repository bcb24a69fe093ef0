"""The stereo shape reconstructor (paper II.B, Fig. 4): distorted left/right images in, 3D catheter out.

:class:`StereoReconstructor` implements :class:`app.interfaces.ShapeReconstructor`. Two methods:

- ``"sparse"`` (default, chosen by ``bench/stereo.py``: more accurate and several times faster): trace the
  catheter's centerline in both views and match it along rectified rows (:mod:`app.stereo.sparse`);
- ``"bm"``: the paper's block matching on the rectified pair (:mod:`app.stereo.block_matching`).

The result is in the left camera frame (OpenCV axes: x right, y down, z forward), mm, ordered from the
insertion end to the tip. To place it in a world frame, apply the left camera's ``T_world_camera``
(:func:`to_world`).

Usage (the surgery site)::

    rec = StereoReconstructor(read_stereo("calibration/sim_stereo.yaml"))
    shape = rec.reconstruct(frame.images["left"], frame.images["right"])   # Shape3D | None
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import ConfigError, TrackingError
from app.interfaces import Shape3D
from app.stereo.block_matching import BlockMatcher, BMParams
from app.stereo.calib_io import read_stereo
from app.stereo.model import StereoCalibration
from app.stereo.sparse import SparseParams, sparse_reconstruct
from app.stereo.stereo_calibration import rectify_maps

__all__ = ["METHODS", "SIM_STEREO_YAML", "StereoReconstructor", "check_pair", "sim_reconstructor", "to_world"]

METHODS = ("sparse", "bm")
#: The simulator's stereo pair, calibrated from its rendered chessboard views (``python -m app.sim.simcal``).
SIM_STEREO_YAML = Path(__file__).resolve().parents[2] / "calibration" / "sim_stereo.yaml"
U8 = npt.NDArray[np.uint8]


def check_pair(left: object, right: object, size: tuple[int, int] | None = None) -> None:
    """Raise :class:`TrackingError` unless both are uint8 images of one size (and of ``size`` (w, h) if given)."""
    for name, im in (("left", left), ("right", right)):
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim not in (2, 3):
            raise TrackingError(f"the {name} image must be a uint8 (H, W) or (H, W, 3) array, got {type(im).__name__}")
    assert isinstance(left, np.ndarray) and isinstance(right, np.ndarray)
    if left.shape[:2] != right.shape[:2]:
        raise TrackingError(
            f"left and right images differ in size ({left.shape[1]}x{left.shape[0]} vs "
            f"{right.shape[1]}x{right.shape[0]}); both cameras must deliver the calibrated size"
        )
    if size is not None and (left.shape[1], left.shape[0]) != tuple(size):
        raise TrackingError(
            f"images are {left.shape[1]}x{left.shape[0]} but the stereo calibration is for {size[0]}x{size[1]}; "
            "calibrate at this resolution or set the cameras to the calibrated one"
        )


class StereoReconstructor:
    """Stereo 3D catheter shape for one calibrated pair (see the module docstring).

    ``stereo`` is a :class:`StereoCalibration` or a path to a file :func:`app.stereo.calib_io.read_stereo`
    reads. Not thread-safe (the block matcher keeps state); use one per thread.
    """

    def __init__(
        self,
        stereo: StereoCalibration | str | Path,
        method: Literal["sparse", "bm"] = "sparse",
        *,
        sparse: SparseParams | None = None,
        bm: BMParams | None = None,
    ) -> None:
        if method not in METHODS:
            raise ConfigError(f"stereo method must be one of {', '.join(METHODS)}, got {method!r}")
        self.stereo = stereo if isinstance(stereo, StereoCalibration) else read_stereo(stereo)
        self.method = method
        self._sparse = sparse or SparseParams()
        self._bm = BlockMatcher(self.stereo, rectify_maps(self.stereo), bm) if method == "bm" else None

    def reconstruct(self, left: U8, right: U8) -> Shape3D | None:
        """3D centerline and tip (mm, left camera frame) from distorted images, or ``None`` if not found.

        Raises :class:`TrackingError` for images that are not uint8, differ in size, or do not match the
        calibration's size.
        """
        check_pair(left, right, self.stereo.size)
        if self._bm is not None:
            return self._bm.reconstruct(left, right)
        return sparse_reconstruct(self.stereo, left, right, self._sparse)


def sim_reconstructor(method: Literal["sparse", "bm"] = "sparse") -> StereoReconstructor:
    """The reconstructor for the simulator's live stereo pair (``SimWorld`` cameras ``"left"``/``"right"``).

    Its shapes are in the sim's left camera frame; the world pose of that camera is
    ``app.sim.cameras.paper_stereo_pair()[0].T_world_camera`` (also sent in the hello's
    ``camera_models["left"]["T_world_camera"]``), see :func:`to_world`.
    """
    return StereoReconstructor(SIM_STEREO_YAML, method=method)


def to_world(shape: Shape3D, T_world_left: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(points_world_mm (N, 3), tip_world_mm (3,))`` given the left camera's ``T_world_camera`` (4x4)."""
    T = np.asarray(T_world_left, np.float64).reshape(4, 4)
    pts = shape.points_mm @ T[:3, :3].T + T[:3, 3]
    tip = T[:3, :3] @ np.asarray(shape.tip_mm) + T[:3, 3]
    return pts, tip
