"""The paper's calibration views: a 6x8 chessboard at many poses, seen by the same cameras (seed 000, II.B).

"6x8" counts inner corners as OpenCV does: ``pattern_size = (8, 6)``, i.e. 9 x 7 squares with a white margin.
Board frame: origin at the first inner corner, x along the 8 corners, y along the 6, z = x cross y (into the
board, away from the cameras); object points are ``(i * square, j * square, 0)`` with ``i`` fastest
(the usual ``np.mgrid[0:8, 0:6].T.reshape(-1, 2)`` order).

Images are ray-cast per pixel through each camera's *distorted* model (the pixel's ray is found by inverting
the distortion), supersampled 2x2, lit unevenly, blurred slightly and with sensor noise, so corner detection
and Zhang calibration face what a real camera gives. Every pose keeps all corners inside both images
(``margin_px``) and the whole board (outer squares) in view and facing both cameras; the true poses and
corner pixels come with each view.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.errors import ConfigError
from app.sim.cameras import ARCH_TARGET_MM, CameraModel, project_points, undistort_normalized

__all__ = ["PATTERN_SIZE", "ChessboardView", "board_object_points", "chessboard_views"]

PATTERN_SIZE = (8, 6)
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class ChessboardView:
    """One pose: ``images[name]`` BGR, ``corners_px[name]`` (48, 2) true distorted pixels,
    ``T_world_board`` (4, 4) board -> world (mm); ``T_camera_board[name]`` = T_camera_world @ T_world_board."""

    images: dict[str, npt.NDArray[np.uint8]]
    corners_px: dict[str, F64]
    T_world_board: F64
    T_camera_board: dict[str, F64]


def board_object_points(square_mm: float = 25.0) -> F64:
    """(48, 3) inner corners in the board frame, ``i`` (0..7) fastest."""
    g = np.mgrid[0 : PATTERN_SIZE[0], 0 : PATTERN_SIZE[1]].T.reshape(-1, 2).astype(np.float64)
    return np.hstack([g * square_mm, np.zeros((len(g), 1))])


def _rot(rx: float, ry: float, rz: float) -> F64:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    R: F64 = Rz @ Ry @ Rx
    return R


class _Rays:
    """Per camera: unit-z rays (x/z, y/z) of the 2x2 sub-pixel samples of every distorted pixel."""

    def __init__(self, cam: CameraModel) -> None:
        w, h = cam.size
        K = cam.K
        self.rays = []
        for oy in (-0.25, 0.25):
            for ox in (-0.25, 0.25):
                v, u = np.mgrid[0:h, 0:w].astype(np.float64)
                yd = (v + oy - K[1, 2]) / K[1, 1]
                xd = (u + ox - K[0, 2] - K[0, 1] * yd) / K[0, 0]
                self.rays.append(undistort_normalized(xd, yd, cam.dist, iterations=10))


_RAYS: dict[bytes, _Rays] = {}


def _rays(cam: CameraModel) -> _Rays:
    """Cached per intrinsics (inverting the distortion for every sub-pixel takes a while)."""
    key = cam.K.tobytes() + cam.dist.tobytes() + bytes(str(cam.size), "ascii")
    if key not in _RAYS:
        _RAYS[key] = _Rays(cam)
    return _RAYS[key]


def _shade(cam: CameraModel, rays: _Rays, T_cb: F64, square: float, rng: np.random.Generator) -> npt.NDArray[np.uint8]:
    w, h = cam.size
    R, t = T_cb[:3, :3], T_cb[:3, 3]
    n = R[:, 2]
    acc = np.zeros((h, w), np.float64)
    for xn, yn in rays.rays:
        denom = n[0] * xn + n[1] * yn + n[2]
        lam = float(n @ t) / np.where(np.abs(denom) < 1e-12, 1e-12, denom)
        X = np.stack([xn * lam - t[0], yn * lam - t[1], lam - t[2]], axis=-1)
        bx = X @ R[:, 0]
        by = X @ R[:, 1]
        a = np.floor(bx / square)
        b = np.floor(by / square)
        on_squares = (a >= -1) & (a <= PATTERN_SIZE[0] - 1) & (b >= -1) & (b <= PATTERN_SIZE[1] - 1)
        on_board = (bx > -1.6 * square) & (bx < (PATTERN_SIZE[0] + 0.6) * square)
        on_board &= (by > -1.6 * square) & (by < (PATTERN_SIZE[1] + 0.6) * square) & (lam > 0)
        black = on_squares & (((a + b) % 2) == 0)
        val = np.where(on_board, np.where(black, 30.0, 225.0), 120.0)
        acc += val
    img = acc / 4.0
    yy, xx = np.mgrid[0:h, 0:w]
    light = 1.0 - 0.25 * (((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (w * w / 4 + h * h / 4)) + 0.05 * (xx / w)
    img = cv2.GaussianBlur((img * light).astype(np.float32), (0, 0), 0.5)
    img = img + rng.normal(0.0, 2.0, size=img.shape)
    grey = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), dtype=np.uint8)


def chessboard_views(
    cameras: Mapping[str, CameraModel],
    n_views: int = 20,
    square_mm: float = 25.0,
    seed: int = 0,
    margin_px: float = 25.0,
    max_tilt_deg: float = 35.0,
) -> list[ChessboardView]:
    """``n_views`` random board poses, each fully visible in every camera, rendered with truth."""
    if n_views < 1:
        raise ConfigError(f"n_views must be >= 1, got {n_views}")
    if not cameras:
        raise ConfigError("give at least one camera")
    rng = np.random.default_rng(seed)
    obj = board_object_points(square_mm)
    centre_board = np.array([(PATTERN_SIZE[0] - 1) * square_mm / 2, (PATTERN_SIZE[1] - 1) * square_mm / 2, 0.0])
    rays = {name: _rays(cam) for name, cam in cameras.items()}
    views: list[ChessboardView] = []
    tries = 0
    while len(views) < n_views:
        tries += 1
        if tries > 200 * n_views:
            raise ConfigError("could not place the chessboard fully inside every camera; use a smaller square_mm")
        tilt = math.radians(max_tilt_deg)
        R = _rot(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.35, 0.35))
        centre = np.asarray(ARCH_TARGET_MM) + rng.uniform([-40, -30, 0], [40, 30, 250])
        T_wb = np.eye(4)
        T_wb[:3, :3] = R
        T_wb[:3, 3] = centre - R @ centre_board
        world = obj @ R.T + T_wb[:3, 3]
        sx, sy = PATTERN_SIZE[0] * square_mm, PATTERN_SIZE[1] * square_mm
        edge = np.array([[x, y, 0.0] for x in np.linspace(-square_mm, sx, 5) for y in np.linspace(-square_mm, sy, 5)])
        outline = edge @ R.T + T_wb[:3, 3]
        ok = True
        corners: dict[str, F64] = {}
        T_cbs: dict[str, F64] = {}
        for name, cam in cameras.items():
            px, z = project_points(cam, world)
            opx, oz = project_points(cam, outline)
            w, h = cam.size
            T_cb = cam.T_camera_world @ T_wb
            facing = float(T_cb[:3, 2] @ (T_cb[:3, 3] / np.linalg.norm(T_cb[:3, 3])))
            if (
                np.any(z <= 0)
                or px[:, 0].min() < margin_px
                or px[:, 1].min() < margin_px
                or px[:, 0].max() > w - 1 - margin_px
                or px[:, 1].max() > h - 1 - margin_px
                or facing < 0.3
                or np.any(oz <= 0)
                or opx.min() < 4
                or np.any(opx.max(axis=0) > np.array([w - 5, h - 5]))
            ):
                ok = False
                break
            corners[name] = px
            T_cbs[name] = T_cb
        if not ok:
            continue
        images = {name: _shade(cam, rays[name], T_cbs[name], square_mm, rng) for name, cam in cameras.items()}
        views.append(ChessboardView(images, corners, T_wb, T_cbs))
    return views
