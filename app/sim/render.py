"""What the paper's camera sees of a transparent silicone phantom (seed 000, II.A and III.B).

Per camera, once: a bright, unevenly lit background (a light box with vignetting and soft hot spots) seen
through the phantom, whose vessel walls show as faint dark silhouette lines with a fainter inner-wall line;
everything is drawn directly in *distorted* pixels (each point goes through the camera's own distortion model,
:func:`app.sim.cameras.project_points`), so the lens distortion is exact and no per-frame remap is needed.

Per frame, only the catheter is drawn: a dark tube of the projected catheter diameter, far segments first so
nearer parts occlude farther ones (each chunk has a lighter rim and a darker core, so crossings show), drawn
``supersample`` times larger in the catheter's bounding box and averaged down (sub-pixel accurate edges), then
multiplied onto the background. The round tip cap ends exactly at the tip apex, where the ground truth puts
the tip. Motion blur averages the tube at the start and end of the exposure. Sensor noise comes from a
pre-drawn bank of Gaussian noise, shifted at random each frame.

Hard cases (:class:`HardCases`): drifting bubbles with a dark rim and a glint (tip-sized distractors),
refraction through the wall (lateral offsets inside a vessel magnified as by a cylindrical lens; the ground
truth stays the true position), the stereo camera timing offset (handled by :mod:`app.sim.world`) and a stereo
rig whose epipolar lines run along the arch (:func:`app.sim.cameras.paper_stereo_pair`).

The renderer knows nothing of the vision code; the vision code must not use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from app.sim.cameras import CameraModel, project_points
from app.sim.phantom import VesselTree

__all__ = ["CameraRenderer", "HardCases", "RenderSettings"]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class HardCases:
    """Switches for the cases that break trackers. All off by default."""

    bubbles: int = 0  # number of drifting bubbles/glints that look like a catheter tip
    epipolar_aligned: bool = False  # stereo rig with a level baseline: the arch top lies on epipolar lines
    timing_offset_ms: float = 0.0  # the right camera captures this much *earlier* than the left
    refraction: bool = False  # lateral magnification through the silicone wall (apparent != true position)
    refraction_magnification: float = 1.25


@dataclass(frozen=True, slots=True)
class RenderSettings:
    """How frames look and how much work they cost."""

    style: Literal["silicone", "xray"] = "silicone"
    supersample: int = 3  # catheter drawn at this factor and averaged down (1 = anti-aliased lines only)
    noise_sigma: float = 2.0  # grey levels
    motion_blur: bool = True
    exposure_ms: float = 12.0
    color: bool = True  # BGR (H, W, 3); False gives grey (H, W)
    cache_background: bool = True  # False re-renders the static background every frame (bench baseline)
    # Appearance variations (issue 17's matrix; the defaults are the look above). ``catheter_contrast``: how
    # much darker than the background the tube's core is (0..1; None = the dark tube, core 0.85, rim 0.76; a
    # value keeps the same core/rim ratio). ``catheter_width_px``: draw the tube this wide in the image
    # (None = projected from the catheter's diameter, ~4 px on the front camera). ``light_gradient``: a linear
    # ramp of this many grey levels across the image (left darker). ``wall_texture``: relative amplitude of a
    # smooth random texture on the phantom (0.1 = +-10 % light). ``shake_px``: the camera vibrates by up to
    # this many px (two sines at ``shake_hz`` and 1.27x it; the truth moves with the image).
    catheter_contrast: float | None = None
    catheter_width_px: float | None = None
    light_gradient: float = 0.0
    wall_texture: float = 0.0
    shake_px: float = 0.0
    shake_hz: float = 3.5

    def shake_offset(self, t_s: float, seed: int = 0) -> tuple[float, float]:
        """The image shift (px) of the camera shake at ``t_s`` (0, 0 without shake)."""
        if self.shake_px <= 0:
            return 0.0, 0.0
        ph = 0.37 * (seed % 17)
        f = 2 * np.pi * self.shake_hz
        return (
            float(self.shake_px * np.sin(f * t_s + ph)),
            float(self.shake_px * np.sin(1.27 * f * t_s + 1.1 + ph)),
        )


_SHIFT = 4  # cv2 drawing: 4 fractional bits (1/16 px)


def _perp_radius_px(cam: CameraModel, pts: F64, radius_mm: F64 | float) -> tuple[F64, F64, F64]:
    """Project ``pts`` and estimate the projected radius of a tube of ``radius_mm`` around them."""
    px, z = project_points(cam, pts)
    tan = np.gradient(pts, axis=0) if len(pts) > 1 else np.array([[0.0, 0.0, 1.0]])
    ray = pts - cam.center_world_mm
    perp = np.cross(tan, ray)
    n = np.linalg.norm(perp, axis=1, keepdims=True)
    fallback = np.cross(ray, np.array([0.0, 1.0, 0.0]))
    perp = np.where(n > 1e-9, perp / np.maximum(n, 1e-12), fallback / np.linalg.norm(fallback, axis=1, keepdims=True))
    off, _ = project_points(cam, pts + perp * np.asarray(radius_mm).reshape(-1, 1))
    return px, z, np.linalg.norm(off - px, axis=1)


class CameraRenderer:
    """Renders one camera. Build once per camera (the background is cached); call :meth:`render` per frame."""

    def __init__(self, cam: CameraModel, tree: VesselTree, settings: RenderSettings, seed: int = 0) -> None:
        self.cam = cam
        self.tree = tree
        self.settings = settings
        self._seed = seed
        w, h = cam.size
        self.size = (w, h)
        self._bg_f = self._background()
        self._bg_u8 = np.clip(self._bg_f + 0.5, 0, 255).astype(np.uint8)
        rng = np.random.default_rng(seed + 7919)
        pad = 32
        sigma = settings.noise_sigma * (3.0 if settings.style == "xray" else 1.0)  # quantum noise of X-ray
        bank = rng.normal(0.0, sigma, size=(3, h + pad, w + pad))
        self._noise_pos = np.clip(bank, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-bank, 0, 255).astype(np.uint8)
        self._pad = pad
        c = settings.catheter_contrast
        if c is not None and not 0.0 <= c <= 1.0:
            raise ValueError(f"RenderSettings.catheter_contrast must be in 0..1, got {c}")
        self._core = 38 if c is None else round(255 * (1.0 - c))
        self._rim = 62 if c is None else round(255 * (1.0 - c * (193.0 / 217.0)))

    # ------------------------------------------------------------------------------------------ background
    def _background(self) -> npt.NDArray[np.float32]:
        w, h = self.size
        st = self.settings
        rng = np.random.default_rng(self._seed + 101)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = w / 2.0, h / 2.0
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx * cx + cy * cy)
        if st.style == "xray":
            light = 150.0 - 35.0 * r2 + 6.0 * (xx / w - 0.5)
        else:
            light = 212.0 - 45.0 * r2 + 18.0 * (xx / w - 0.5) - 8.0 * (yy / h - 0.5)
            for _ in range(3):  # soft hot spots of an uneven light box
                bx, by = rng.uniform(0, w), rng.uniform(0, h)
                s = rng.uniform(80, 200)
                light += rng.uniform(4, 12) * np.exp(-((xx - bx) ** 2 + (yy - by) ** 2) / (2 * s * s))
        ss = 2
        mask = np.zeros((h * ss, w * ss), np.uint8)
        for b in self.tree.branches:
            px, z, rpx = _perp_radius_px(self.cam, b.points_mm, b.radii_mm)
            for (u, v), zz, r in zip(px, z, rpx, strict=True):
                if zz <= 0:
                    continue
                c = (round(((u + 0.5) * ss - 0.5) * 16), round(((v + 0.5) * ss - 0.5) * 16))
                cv2.circle(mask, c, round(r * ss * 16), 255, -1, cv2.LINE_8, _SHIFT)
        inside = cv2.distanceTransform(mask, cv2.DIST_L2, 5) / ss
        outside = cv2.distanceTransform(255 - mask, cv2.DIST_L2, 5) / ss
        inside = np.asarray(cv2.resize(inside, (w, h), interpolation=cv2.INTER_AREA), dtype=np.float64)
        outside = np.asarray(cv2.resize(outside, (w, h), interpolation=cv2.INTER_AREA), dtype=np.float64)
        lumen = cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        if st.style == "xray":
            trans = 1.0 - 0.22 * lumen - 0.10 * np.exp(-((inside - 1.5) ** 2) / 4.0) * lumen
        else:
            wall_px = 3.0
            trans = (
                1.0
                - 0.05 * lumen
                - 0.30 * np.exp(-(inside**2) / 1.5) * lumen
                - 0.15 * np.exp(-(outside**2) / 0.8) * (1.0 - lumen)
                - 0.10 * np.exp(-((inside - wall_px) ** 2) / 1.0) * lumen
                + 0.04 * np.exp(-((inside - wall_px - 1.5) ** 2) / 1.5) * lumen
            )
        if st.light_gradient:
            light = light + st.light_gradient * (xx / w - 0.5)
        if st.wall_texture > 0:
            tex = np.random.default_rng(self._seed + 202).normal(0.0, 1.0, (h // 4 + 1, w // 4 + 1))
            # bilinear: what this line always did (an INTER_CUBIC passed where cv2.resize takes ``dst`` was ignored);
            # cubic would change every textured scene
            blurred = cv2.GaussianBlur(tex.astype(np.float32), (0, 0), 1.5)
            tex = np.asarray(cv2.resize(blurred, (w, h), interpolation=cv2.INTER_LINEAR), np.float32)
            tex = tex / max(float(np.std(tex)), 1e-6)
            light = light * (1.0 + st.wall_texture * np.clip(tex, -2.5, 2.5) / 2.5)
        bg = light * trans
        bg = cv2.GaussianBlur(bg.astype(np.float32), (0, 0), 1.2 if st.style == "xray" else 0.6)
        return np.asarray(bg, dtype=np.float32)

    def background(self) -> npt.NDArray[np.float32]:
        """(H, W) float32 grey levels of the phantom without catheter, before noise."""
        return self._bg_f

    # ------------------------------------------------------------------------------------------ per frame
    def render(
        self,
        tubes: list[tuple[F64, float]],
        radius_mm: float,
        rng: np.random.Generator,
        bubbles_world: F64 | None = None,
        bubble_radius_mm: float = 1.2,
        axes: list[F64 | None] | None = None,
        refraction_m: float = 1.0,
        shift_px: tuple[float, float] = (0.0, 0.0),
    ) -> U8:
        """Render one frame.

        ``tubes`` is a list of ``(shape_world (N, 3), weight)``; weights sum to 1 (two entries for motion blur:
        the shapes at the start and the end of the exposure). ``axes`` optionally gives, per tube, the vessel
        centerline points for the refraction hard case (``refraction_m`` > 1). ``shift_px`` moves the whole
        view (camera shake), sub-pixel, before the sensor noise.
        """
        st = self.settings
        w, h = self.size
        if st.cache_background:
            bg_f, img = self._bg_f, self._bg_u8.copy()
        else:
            bg_f = self._background()
            img = np.clip(bg_f + 0.5, 0, 255).astype(np.uint8)
        projected = []
        for k, (shape, weight) in enumerate(tubes):
            px, z, rpx = _perp_radius_px(self.cam, shape, radius_mm)
            ax = axes[k] if axes else None
            if ax is not None and refraction_m != 1.0:
                apx, _ = project_points(self.cam, ax)
                px = apx + (px - apx) * refraction_m
            projected.append((px, z, rpx, weight))
        if projected:
            allpx = np.concatenate([p[0] for p in projected])
            rmax = max(float(p[2].max()) for p in projected)
            x0 = int(max(0, np.floor(allpx[:, 0].min() - rmax - 3)))
            y0 = int(max(0, np.floor(allpx[:, 1].min() - rmax - 3)))
            x1 = int(min(w, np.ceil(allpx[:, 0].max() + rmax + 4)))
            y1 = int(min(h, np.ceil(allpx[:, 1].max() + rmax + 4)))
            if x1 > x0 and y1 > y0:
                factor = np.zeros((y1 - y0, x1 - x0), np.float32)
                for px, z, rpx, weight in projected:
                    factor += weight * self._tube_factor(px, z, rpx, (x0, y0, x1, y1))
                roi = (slice(y0, y1), slice(x0, x1))
                img[roi] = np.clip(bg_f[roi] * factor + 0.5, 0, 255).astype(np.uint8)
        if bubbles_world is not None and len(bubbles_world):
            self._draw_bubbles(img, bg_f, bubbles_world, bubble_radius_mm)
        if shift_px != (0.0, 0.0):
            m = np.array([[1.0, 0.0, shift_px[0]], [0.0, 1.0, shift_px[1]]])
            img = np.asarray(cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        if st.noise_sigma > 0:
            k = int(rng.integers(0, 3))
            ox, oy = (int(v) for v in rng.integers(0, self._pad, size=2))
            cv2.add(img, self._noise_pos[k, oy : oy + h, ox : ox + w], dst=img)
            cv2.subtract(img, self._noise_neg[(k + 1) % 3, oy : oy + h, ox : ox + w], dst=img)
        if st.color:
            return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        return np.asarray(img, dtype=np.uint8)

    def _tube_factor(self, px: F64, z: F64, rpx: F64, roi: tuple[int, int, int, int]) -> npt.NDArray[np.float32]:
        """Transmission factor (0..1) of the tube in the ROI, painter-ordered, supersampled."""
        x0, y0, x1, y1 = roi
        ss = max(1, int(self.settings.supersample))
        canvas = np.full(((y1 - y0) * ss, (x1 - x0) * ss), 255, np.uint8)
        pts, z = px.copy(), z.copy()
        r_end = float(rpx[-1]) if self.settings.catheter_width_px is None else self.settings.catheter_width_px / 2
        # End the polyline one radius before the apex so the round cap ends at the apex (the true tip):
        # drop the points closer than a radius to the apex and put the last one a radius back.
        if len(pts) >= 2:
            k = len(pts) - 2
            while k > 0 and np.linalg.norm(pts[-1] - pts[k]) < r_end:
                k -= 1
            d = pts[-1] - pts[k]
            n = float(np.linalg.norm(d))
            if n > 1e-9:
                end = pts[-1] - d / n * min(r_end, n)
                pts = np.vstack([pts[: k + 1], end])
                z = np.append(z[: k + 1], z[-1])
        c = np.round(((pts - np.array([x0, y0]) + 0.5) * ss - 0.5) * (1 << _SHIFT)).astype(np.int32)
        chunk = 6
        order = []
        for i in range(0, max(1, len(c) - 1), chunk):
            j = min(len(c), i + chunk + 1)
            order.append((float(np.mean(z[i:j])), i, j))
        order.sort(reverse=True)  # far first
        line = cv2.LINE_AA  # anti-aliased even when supersampled: edges move continuously with the truth
        r_mean = float(np.mean(rpx)) if self.settings.catheter_width_px is None else self.settings.catheter_width_px / 2
        th_rim = max(1, round(2.0 * r_mean * ss))
        th_core = max(1, round(1.1 * r_mean * ss))
        for _, i, j in order:
            seg = c[i:j].reshape(-1, 1, 2)
            cv2.polylines(canvas, [seg], False, self._rim, th_rim, line, _SHIFT)
            cv2.polylines(canvas, [seg], False, self._core, th_core, line, _SHIFT)
        if ss > 1:
            canvas = np.asarray(cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA), np.uint8)
        return canvas.astype(np.float32) * (1.0 / 255.0)

    def _draw_bubbles(self, img: U8, bg_f: npt.NDArray[np.float32], centers: F64, radius_mm: float) -> None:
        px, z, rpx = _perp_radius_px(self.cam, centers, radius_mm)
        w, h = self.size
        ss = max(1, int(self.settings.supersample))
        for (u, v), zz, r in zip(px, z, rpx, strict=True):
            if zz <= 0 or not (0 <= u < w and 0 <= v < h):
                continue
            x0, y0 = int(max(0, u - r - 3)), int(max(0, v - r - 3))
            x1, y1 = int(min(w, u + r + 4)), int(min(h, v + r + 4))
            canvas = np.full(((y1 - y0) * ss, (x1 - x0) * ss), 200, np.uint8)  # 200 = no change
            cc = (round(((u - x0 + 0.5) * ss - 0.5) * 16), round(((v - y0 + 0.5) * ss - 0.5) * 16))
            cv2.circle(canvas, cc, round(r * ss * 16), 55, -1, cv2.LINE_8, _SHIFT)
            cv2.circle(canvas, cc, round(r * 0.5 * ss * 16), 110, -1, cv2.LINE_8, _SHIFT)
            hl = (cc[0] - int(r * 0.3 * ss * 16), cc[1] - int(r * 0.3 * ss * 16))
            cv2.circle(canvas, hl, round(max(0.4, r * 0.25) * ss * 16), 255, -1, cv2.LINE_8, _SHIFT)
            if ss > 1:
                canvas = np.asarray(cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA), np.uint8)
            glint = canvas.astype(np.float32) / 200.0
            roi = (slice(y0, y1), slice(x0, x1))
            img[roi] = np.clip(img[roi].astype(np.float32) * glint + 0.5, 0, 255).astype(np.uint8)
