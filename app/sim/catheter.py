"""The catheter in the phantom, and the slave manipulator that drives it (pure: time is passed in).

Catheter model (a kinematic "follow the lumen" model, the usual choice for training simulators):

- The body lies on the centerline of the *path* it has taken: a chain of legs, from the insertion point (the
  root branch's first point) through the branches it entered. ``depth`` is the arc length of the tip along that
  path. Insert/retract moves the tip along the path; retracting behind a bifurcation forgets the branch.
- The last ``bend_length_mm`` are pre-curved (an angled tip): they deviate sideways from the centerline, by up
  to ``bend_offset_mm`` but never more than 80 % of the free lumen, in the *bend direction*. The bend direction
  is the path's rotation-minimising (parallel-transport) normal turned by the axial rotation about the tangent,
  so rotating the catheter at the manipulator turns the tip in the vessel, as with a real torqueable catheter.
- When the tip reaches a bifurcation it enters the side branch if the bend direction is within
  ``accept_deg`` of the branch's initial direction (seen across the parent vessel); otherwise it goes on in the
  parent. At the end of a branch with children, the best-aligned child is taken. A branch end with no child is a
  dead end.
- The shape is a polyline at ``spacing_mm`` from the insertion point; its last point is the tip apex.

Manipulator (:class:`SimManipulator`): two axes (insert mm, rotate deg) that follow target speeds within the
acceleration limits of :class:`app.interfaces.ManipulatorLimits`; commands faster than the speed limits raise
:class:`app.errors.SafetyError` and are not applied. The load cell (seed 000, III.B) reads friction that grows
with the total turning angle of the inserted catheter (capstan-like) and with how much a narrow vessel squeezes
the pre-curved tip against its wall, plus a contact force that grows with how far the axis has pushed beyond a
dead end (the catheter buckles). Above ``max_force_n`` the manipulator stops itself (``stopped_reason``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.command_timeout import EXPIRED_REASON, Setpoint, advance
from app.errors import PhantomError, SafetyError
from app.interfaces import ManipulatorLimits, ManipulatorState
from app.sim.phantom import Branch, VesselTree

__all__ = [
    "Catheter",
    "CatheterSpec",
    "SimManipulator",
    "rotation_for_branch",
]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class CatheterSpec:
    """Catheter geometry and contact model. Defaults: a 6 Fr (2 mm) angled catheter."""

    radius_mm: float = 1.0
    bend_length_mm: float = 15.0
    bend_offset_mm: float = 6.0
    spacing_mm: float = 1.0
    accept_deg: float = 40.0
    friction_n: float = 0.05  # base sliding friction (N) at speed
    friction_per_rad_n: float = 0.05  # added per radian of total turning of the inserted path
    friction_speed_mm_s: float = 2.0  # friction reaches ~76 % at this speed (tanh)
    tip_wall_n_mm: float = 0.04  # added per mm the pre-curved tip is squeezed straight by a narrow lumen
    wall_stiffness_n_mm: float = 0.15  # contact force per mm pushed beyond a dead end (catheter buckles)


@dataclass(frozen=True, slots=True)
class _Leg:
    branch: Branch
    start_index: int
    s0: float  # path arc length of this leg's first point


def _gaussian_rows(points: npt.NDArray[np.float64], sigma: float) -> npt.NDArray[np.float64]:
    """Gaussian smoothing along axis 0, edges repeated: scipy's ``gaussian_filter1d(points, sigma, axis=0,
    mode="nearest")`` (radius ``int(4 sigma + 0.5)``) through OpenCV, which ``sim record`` imports anyway, so the
    command does not pay scipy.ndimage's import (about a second of CPU). A test checks the two agree."""
    radius = int(4.0 * sigma + 0.5)
    out = cv2.GaussianBlur(
        np.ascontiguousarray(points, dtype=np.float64),
        (1, 2 * radius + 1),
        sigmaX=0,
        sigmaY=sigma,
        borderType=cv2.BORDER_REPLICATE,
    )
    return np.asarray(out, dtype=np.float64).reshape(points.shape)


def _transport(tangents: F64, n0: F64) -> F64:
    """Parallel-transport normal ``n0`` along unit ``tangents`` (M, 3); returns normals (M, 3)."""
    normals = np.empty_like(tangents)
    n = n0 - tangents[0] * float(n0 @ tangents[0])
    n /= np.linalg.norm(n)
    normals[0] = n
    for i in range(1, len(tangents)):
        a, b = tangents[i - 1], tangents[i]
        axis = np.cross(a, b)
        s = float(np.linalg.norm(axis))
        c = float(np.clip(a @ b, -1.0, 1.0))
        if s > 1e-12:
            k = axis / s
            n = n * c + np.cross(k, n) * s + k * float(k @ n) * (1.0 - c)
        n = n - b * float(n @ b)
        n /= np.linalg.norm(n)
        normals[i] = n
    return normals


class Catheter:
    """A catheter in a vessel tree. Mutable state: the path taken, the tip depth (mm), the rotation (deg)."""

    def __init__(
        self, tree: VesselTree, spec: CatheterSpec | None = None, depth_mm: float = 0.0, rotation_deg: float = 0.0
    ) -> None:
        self.tree = tree
        self.spec = spec or CatheterSpec()
        root = tree.root
        self._legs: list[_Leg] = [_Leg(root, 0, 0.0)]
        self._build()
        self.depth_mm = 0.0
        self.rotation_deg = float(rotation_deg)
        self.advance(depth_mm)

    # ------------------------------------------------------------------------------------------- path
    def _build(self) -> None:
        pts: list[F64] = []
        radii: list[F64] = []
        legs: list[_Leg] = []
        s_total = 0.0
        last: F64 | None = None
        for k, leg in enumerate(self._legs):
            end = self._legs[k + 1].branch.parent_index + 1 if k + 1 < len(self._legs) else len(leg.branch.points_mm)
            p = leg.branch.points_mm[leg.start_index : end]
            r = leg.branch.radii_mm[leg.start_index : end]
            if last is not None:
                gap = float(np.linalg.norm(p[0] - last))
                if gap < 1e-9:  # child starts exactly on the parent point: share it
                    p, r = p[1:], r[1:]
                s_total += gap
            legs.append(_Leg(leg.branch, leg.start_index, s_total))
            if len(p):
                seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
                s_total += float(seg.sum())
                pts.append(p)
                radii.append(r)
                last = p[-1]
        self._legs = legs
        self.path_points = np.concatenate(pts)
        self.path_radii = np.concatenate(radii)
        seg = np.diff(self.path_points, axis=0)
        seglen = np.linalg.norm(seg, axis=1)
        keep = seglen > 1e-9
        if not np.all(keep):  # drop duplicate points
            idx = np.concatenate([[0], np.nonzero(keep)[0] + 1])
            self.path_points, self.path_radii = self.path_points[idx], self.path_radii[idx]
            seg = np.diff(self.path_points, axis=0)
            seglen = np.linalg.norm(seg, axis=1)
        self.path_s = np.concatenate([[0.0], np.cumsum(seglen)])
        # A catheter cuts the corner at a bifurcation instead of kinking: smooth the positions (sigma ~5 mm,
        # well inside the parent lumen at the ostium; ~0.4 mm inwards on the arch), keep the arc-length
        # parametrisation of the centerlines so bifurcation positions stay exact.
        if len(self.path_points) > 4:
            sigma = 5.0 / max(float(np.median(seglen)), 1e-6)
            n = min(len(self.path_points) - 1, int(4 * sigma) + 1)
            p = self.path_points
            # point-reflect the ends so straight ends stay straight and keep their length
            padded = np.concatenate([2 * p[0] - p[n:0:-1], p, 2 * p[-1] - p[-2 : -n - 2 : -1]])
            smooth = _gaussian_rows(padded, sigma)[n : n + len(p)]
            smooth[0] = p[0]
            self.path_points = smooth
            seg = np.diff(self.path_points, axis=0)
            seglen = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
        self._tangents = seg / seglen[:, None]
        self._normals = _transport(self._tangents, np.array([1.0, 0.0, 0.0]))
        turn = np.arccos(np.clip(np.einsum("ij,ij->i", self._tangents[:-1], self._tangents[1:]), -1.0, 1.0))
        self._turning = np.concatenate([[0.0, 0.0], np.cumsum(turn)])  # at vertices

    @property
    def path_length_mm(self) -> float:
        return float(self.path_s[-1])

    @property
    def branch_names(self) -> tuple[str, ...]:
        """Branches the catheter passes through, insertion point first; the last holds the tip."""
        return tuple(leg.branch.name for leg in self._legs)

    @property
    def tip_branch(self) -> str:
        leg = self._legs[-1]
        return leg.branch.name if self.depth_mm >= leg.s0 or len(self._legs) == 1 else self._legs[-2].branch.name

    @property
    def at_dead_end(self) -> bool:
        b = self._legs[-1].branch
        last = len(b.points_mm) - 1
        at_end = self.depth_mm >= self.path_length_mm - 1e-9
        return at_end and not any(c.parent_index == last for c in self.tree.children(b.name))

    def tip_squeeze_mm(self) -> float:
        """How much the lumen straightens the pre-curved tip (mm): the tip presses on the wall by that much."""
        r = float(np.interp(self.depth_mm, self.path_s, self.path_radii))
        return max(0.0, self.spec.bend_offset_mm - 0.8 * max(r - self.spec.radius_mm, 0.0))

    def turning_rad(self, depth_mm: float | None = None) -> float:
        """Total turning angle of the path from the insertion point to ``depth_mm`` (the tip by default)."""
        d = self.depth_mm if depth_mm is None else depth_mm
        return float(np.interp(d, self.path_s, self._turning))

    def _frame(self, s: F64) -> tuple[F64, F64]:
        seg = np.clip(np.searchsorted(self.path_s, s, side="left") - 1, 0, len(self._tangents) - 1)
        return self._tangents[seg], self._normals[seg]

    def bend_direction(self, s: F64, rotation_deg: float) -> F64:
        """(M, 3) unit bend directions at path arc lengths ``s`` for an axial rotation."""
        t, n = self._frame(np.atleast_1d(np.asarray(s, dtype=np.float64)))
        b = np.cross(t, n)
        th = math.radians(rotation_deg)
        return n * math.cos(th) + b * math.sin(th)

    def _junctions(self, lo: float, hi: float) -> list[tuple[float, list[Branch]]]:
        """Bifurcations of the tip's current branch with path position in (lo, hi], in order."""
        leg = self._legs[-1]
        s_b = leg.branch.arclength_mm
        base = leg.s0 - s_b[leg.start_index]
        groups: dict[int, list[Branch]] = {}
        for child in self.tree.children(leg.branch.name):
            if child.parent_index > leg.start_index:
                groups.setdefault(child.parent_index, []).append(child)
        out = []
        for j, kids in sorted(groups.items()):
            s_j = min(base + float(s_b[j]), self.path_length_mm)
            if lo < s_j <= hi + 1e-12:
                out.append((s_j, kids))
        return out

    def _entry_direction(self, child: Branch, tangent: F64) -> F64:
        pts = child.points_mm
        s = child.arclength_mm
        k = int(np.searchsorted(s, min(5.0, float(s[-1]))))
        d = pts[min(k, len(pts) - 1)] - pts[0]
        d = d - tangent * float(d @ tangent)
        nrm = float(np.linalg.norm(d))
        out: F64 = d / nrm if nrm > 1e-9 else d
        return out

    def _choose(self, s_j: float, kids: list[Branch], forced: bool) -> Branch | None:
        t, _ = self._frame(np.array([s_j]))
        bend = self.bend_direction(np.array([s_j]), self.rotation_deg)[0]
        best, best_dot = None, -2.0
        for child in kids:
            d = self._entry_direction(child, t[0])
            dot = float(bend @ d)
            if dot > best_dot:
                best, best_dot = child, dot
        if forced or best_dot >= math.cos(math.radians(self.spec.accept_deg)):
            return best
        return None

    def advance(self, delta_mm: float) -> float:
        """Move the tip by ``delta_mm`` along the lumen (negative retracts). Returns how far it really moved
        (less than asked at a dead end or at the insertion point)."""
        start = self.depth_mm
        if delta_mm < 0:
            self.depth_mm = max(0.0, self.depth_mm + delta_mm)
            changed = False
            while len(self._legs) > 1 and self.depth_mm < self._legs[-1].s0:
                self._legs.pop()
                changed = True
            if changed:
                self._build()
            return self.depth_mm - start
        target = self.depth_mm + delta_mm
        while self.depth_mm < target - 1e-12:
            end = self.path_length_mm
            entered = False
            for s_j, kids in self._junctions(self.depth_mm, min(target, end)):
                self.depth_mm = s_j
                forced = s_j >= end - 1e-9
                child = self._choose(s_j, kids, forced)
                if child is not None:
                    self._legs.append(_Leg(child, 0, 0.0))
                    self._build()
                    entered = True
                    break
            if entered:
                continue
            self.depth_mm = min(target, end)
            break
        return self.depth_mm - start

    # ------------------------------------------------------------------------------------------- shape
    def shape(self, depth_mm: float | None = None, rotation_deg: float | None = None) -> F64:
        """(N, 3) world mm polyline from the insertion point to the tip apex, ~``spacing_mm`` apart.

        ``depth_mm`` may be given (<= the current path length) to get the shape at another depth on the same
        path, e.g. for motion blur or a camera timing offset.
        """
        return self.shape_with_axis(depth_mm, rotation_deg)[0]

    def shape_with_axis(self, depth_mm: float | None = None, rotation_deg: float | None = None) -> tuple[F64, F64]:
        """Like :meth:`shape`, plus the (N, 3) vessel-centerline points each shape point deviates from."""
        sp = self.spec
        d = float(np.clip(self.depth_mm if depth_mm is None else depth_mm, 0.0, self.path_length_mm))
        rot = self.rotation_deg if rotation_deg is None else rotation_deg
        s = np.arange(0.0, d, sp.spacing_mm)
        if len(s) == 0 or d - s[-1] > 1e-6:
            s = np.append(s, d)
        if len(s) == 1:
            s = np.array([0.0, max(d, 1e-3)])
        base = np.stack([np.interp(s, self.path_s, self.path_points[:, k]) for k in range(3)], axis=1)
        r = np.interp(s, self.path_s, self.path_radii)
        u = np.clip((s - (d - sp.bend_length_mm)) / sp.bend_length_mm, 0.0, 1.0)
        amp = np.minimum(sp.bend_offset_mm, 0.8 * np.maximum(r - sp.radius_mm, 0.0)) * u * u
        bend = self.bend_direction(s, rot)
        return base + amp[:, None] * bend, base


def rotation_for_branch(tree: VesselTree, branch: str, spec: CatheterSpec | None = None) -> float:
    """The axial rotation (deg, in [0, 360)) that points the tip into ``branch`` at its bifurcation.

    Drives a probe catheter down the parents of ``branch`` (each entered the same way) and reads the rotation
    that aligns the bend direction with the branch. Used by tests and documented for the demo.
    """
    target = tree.branch(branch)
    chain = [target]
    while chain[-1].parent is not None:
        chain.append(tree.branch(chain[-1].parent))
    chain.reverse()
    cath = Catheter(tree, spec)
    rotation = 0.0
    for child in chain[1:]:
        leg = cath._legs[-1]
        s_b = leg.branch.arclength_mm
        s_j = leg.s0 - s_b[leg.start_index] + float(s_b[child.parent_index])
        t, n = cath._frame(np.array([s_j]))
        d = cath._entry_direction(child, t[0])
        b = np.cross(t[0], n[0])
        rotation = math.degrees(math.atan2(float(d @ b), float(d @ n[0]))) % 360.0
        cath.rotation_deg = rotation + 180.0  # pass earlier bifurcations pointing away from the target
        cath.advance(max(0.0, s_j - cath.depth_mm - 0.01))
        cath.rotation_deg = rotation
        cath.advance(0.5)
        if cath.branch_names[-1] != child.name:
            raise PhantomError(f"branch {child.name!r} cannot be reached with this catheter")
    return rotation


class SimManipulator:
    """The slave manipulator on a simulated catheter; implements :class:`app.interfaces.Manipulator`."""

    max_step_ns = 2_000_000

    def __init__(self, catheter: Catheter, limits: ManipulatorLimits | None = None) -> None:
        self.catheter = catheter
        self._limits = limits or ManipulatorLimits()
        self._t_ns: int | None = None
        self._v = 0.0
        self._w = 0.0
        self._v_cmd = 0.0
        self._w_cmd = 0.0
        self._compression = 0.0
        self._tip_speed = 0.0
        self._force = 0.0
        self._stopped: str | None = None
        self._expires_ns: int | None = None  # the setpoint's expiry (app/command_timeout.py)

    @property
    def limits(self) -> ManipulatorLimits:
        return self._limits

    @property
    def depth_mm(self) -> float:
        """The insertion axis: tip depth along the path plus how far the catheter is pushed into a dead end."""
        return self.catheter.depth_mm + self._compression

    @property
    def tip_speed_mm_s(self) -> float:
        return self._tip_speed

    def command(self, insert_mm_s: float, rotate_deg_s: float, now_ns: int, expires_ns: int | None = None) -> None:
        """Set the target speeds; ``expires_ns``: the drive's own command timeout (:mod:`app.command_timeout`)."""
        lim = self._limits
        if not (math.isfinite(insert_mm_s) and math.isfinite(rotate_deg_s)):
            raise SafetyError(f"command speeds must be finite numbers, got ({insert_mm_s}, {rotate_deg_s})")
        if abs(insert_mm_s) > lim.max_insert_mm_s:
            raise SafetyError(
                f"insert speed {insert_mm_s:g} mm/s is beyond the limit of ±{lim.max_insert_mm_s:g} mm/s; "
                "command a slower speed"
            )
        if abs(rotate_deg_s) > lim.max_rotate_deg_s:
            raise SafetyError(
                f"rotate speed {rotate_deg_s:g} deg/s is beyond the limit of ±{lim.max_rotate_deg_s:g} deg/s; "
                "command a slower speed"
            )
        self.update(now_ns)
        self._v_cmd, self._w_cmd = float(insert_mm_s), float(rotate_deg_s)
        self._expires_ns = expires_ns
        if insert_mm_s != 0.0 or rotate_deg_s != 0.0:
            self._stopped = None

    def stop(self, reason: str, now_ns: int) -> None:
        self.update(now_ns)
        self._v_cmd = self._w_cmd = 0.0
        self._expires_ns = None
        self._stopped = reason

    def _step(self, t0_ns: int, t1_ns: int) -> None:
        lim, cath, sp = self._limits, self.catheter, self.catheter.spec
        dt = (t1_ns - t0_ns) * 1e-9
        # Speed up at the acceleration limit, slow down at the stopping deceleration (app/speed_ramp.py), and
        # brake to rest once the setpoint expires (app/command_timeout.py); distances exact, whatever the step.
        ins, rot = Setpoint(self._v_cmd, self._expires_ns), Setpoint(self._w_cmd, self._expires_ns)
        self._v, dz = advance(self._v, ins, lim.max_insert_accel_mm_s2, lim.max_stop_decel_mm_s2, t0_ns, t1_ns)
        self._w, turn = advance(self._w, rot, lim.max_rotate_accel_deg_s2, lim.max_stop_decel_deg_s2, t0_ns, t1_ns)
        if self._stopped is None and (ins.expired(t1_ns) or rot.expired(t1_ns)):
            self._stopped = EXPIRED_REASON
        cath.rotation_deg += turn
        axis = self.depth_mm
        if axis + dz > lim.max_depth_mm:
            dz = max(0.0, lim.max_depth_mm - axis)
            self._v, self._v_cmd = 0.0, min(self._v_cmd, 0.0)
            self._stopped = f"maximum depth {lim.max_depth_mm:g} mm reached"
        elif axis + dz < lim.min_depth_mm:
            dz = min(0.0, lim.min_depth_mm - axis)
            self._v, self._v_cmd = 0.0, max(self._v_cmd, 0.0)
        tip_before = cath.depth_mm
        if dz > 0:
            moved = cath.advance(dz) if self._compression <= 1e-9 else 0.0
            if dz - moved > 1e-9:  # the tip is stuck: the catheter buckles against the dead end
                self._compression += dz - moved
        elif dz < 0:
            relief = min(self._compression, -dz)
            self._compression -= relief
            cath.advance(dz + relief)
        self._tip_speed = (cath.depth_mm - tip_before) / dt if dt > 0 else 0.0
        friction = (
            sp.friction_n + sp.friction_per_rad_n * cath.turning_rad() + sp.tip_wall_n_mm * cath.tip_squeeze_mm()
        ) * math.tanh(self._v / sp.friction_speed_mm_s)
        self._force = friction + sp.wall_stiffness_n_mm * self._compression
        if self._force > lim.max_force_n and self._v_cmd > 0:
            self._v_cmd = self._w_cmd = 0.0
            self._stopped = f"force limit: {self._force:.2f} N > {lim.max_force_n:g} N"

    def update(self, now_ns: int) -> ManipulatorState:
        if self._t_ns is None:
            self._t_ns = now_ns
        while self._t_ns < now_ns:
            step = min(self.max_step_ns, now_ns - self._t_ns)
            self._step(self._t_ns, self._t_ns + step)
            self._t_ns += step
        return self.state()

    def state(self) -> ManipulatorState:
        cath = self.catheter
        return ManipulatorState(
            t_ns=self._t_ns or 0,
            depth_mm=self.depth_mm,
            rotation_deg=cath.rotation_deg,
            insert_mm_s=self._v,
            rotate_deg_s=self._w,
            commanded_insert_mm_s=self._v_cmd,
            commanded_rotate_deg_s=self._w_cmd,
            force_n=self._force,
            stopped_reason=self._stopped,
            command_expires_ns=self._expires_ns,
            extra={
                "tip_depth_mm": cath.depth_mm,
                "tip_speed_mm_s": self._tip_speed,
                "branch": cath.tip_branch,
                "path": list(cath.branch_names),
                "compression_mm": self._compression,
                "dead_end": cath.at_dead_end,
            },
        )
