"""Catheter in the lumen, branch selection by rotation, manipulator limits and the load cell."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import SafetyError
from app.interfaces import Manipulator, ManipulatorLimits
from app.sim.catheter import Catheter, CatheterSpec, SimManipulator, rotation_for_branch
from app.sim.phantom import VesselTree, default_phantom

TREE = default_phantom()
MS = 1_000_000
BRANCHES = ("left_subclavian", "left_common_carotid", "brachiocephalic")


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-60.0, 120.0), st.floats(0.0, 360.0)),
        min_size=1,
        max_size=6,
    )
)
def test_shape_stays_inside_the_lumen(moves: list[tuple[float, float]]) -> None:
    cath = Catheter(TREE, depth_mm=10.0)
    for delta, rotation in moves:
        cath.rotation_deg = rotation
        cath.advance(delta)
        shape = cath.shape()
        assert 0.0 <= cath.depth_mm <= cath.path_length_mm + 1e-9
        # whole catheter (its radius included) inside the vessel tree
        assert TREE.clearance_mm(shape).min() >= cath.spec.radius_mm - 1e-6
        spacing = np.linalg.norm(np.diff(shape, axis=0), axis=1)
        assert spacing.max() < 1.5 * cath.spec.spacing_mm + 0.8  # ~1 mm polyline (bend adds a little)
        if cath.depth_mm >= cath.spec.bend_length_mm:  # the straight part starts at the insertion point
            assert np.allclose(shape[0], TREE.root.points_mm[0])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-20.0, 20.0), st.floats(-180.0, 180.0), st.integers(1, 400)), max_size=10))
def test_manipulator_respects_speed_and_acceleration_limits(cmds: list[tuple[float, float, int]]) -> None:
    lim = ManipulatorLimits()
    m = SimManipulator(Catheter(TREE, depth_mm=50.0), lim)
    t = 0
    prev = m.update(t)
    for v, w, dur_ms in cmds:
        m.command(v, w, t)
        for _ in range(max(1, dur_ms // 20)):
            t += 20 * MS
            s = m.update(t)
            assert abs(s.insert_mm_s) <= lim.max_insert_mm_s + 1e-9
            assert abs(s.rotate_deg_s) <= lim.max_rotate_deg_s + 1e-9
            # speeding up within the acceleration limit, slowing down within the stop deceleration
            assert abs(s.insert_mm_s) - abs(prev.insert_mm_s) <= lim.max_insert_accel_mm_s2 * 0.02 + 1e-9
            assert abs(s.rotate_deg_s) - abs(prev.rotate_deg_s) <= lim.max_rotate_accel_deg_s2 * 0.02 + 1e-9
            assert abs(s.insert_mm_s - prev.insert_mm_s) <= lim.max_stop_decel_mm_s2 * 0.02 + 1e-9
            assert abs(s.rotate_deg_s - prev.rotate_deg_s) <= lim.max_stop_decel_deg_s2 * 0.02 + 1e-9
            assert lim.min_depth_mm - 1e-9 <= s.depth_mm <= lim.max_depth_mm + 1e-9
            prev = s
        # driven by commands only, the catheter is still inside the lumen
        assert TREE.clearance_mm(m.catheter.shape()).min() >= m.catheter.spec.radius_mm - 1e-6


def test_manipulator_stops_from_10_mm_s_within_10_ms() -> None:
    """A stop brakes at ``max_stop_decel_mm_s2`` (1000 mm/s²), not the 100 mm/s² acceleration limit."""
    m = SimManipulator(Catheter(TREE, depth_mm=50.0), ManipulatorLimits())
    m.command(10.0, 0.0, 0)
    assert m.update(500 * MS).insert_mm_s == pytest.approx(10.0)
    depth = m.depth_mm
    m.stop("test", 500 * MS)
    assert m.update(508 * MS).insert_mm_s > 0
    assert m.update(510 * MS).insert_mm_s == 0 and 0 < m.depth_mm - depth <= 0.05 + 1e-9  # v²/2d at most


@pytest.mark.parametrize("branch", BRANCHES)
def test_rotation_selects_each_branch(branch: str) -> None:
    rot = rotation_for_branch(TREE, branch)
    # Drive: pass earlier bifurcations pointing down (away), then point the tip at the branch.
    cath = Catheter(TREE, rotation_deg=rot + 180.0)
    target = TREE.branch(branch)
    arch = TREE.branch("aortic_arch")
    s_junction = TREE.root.arclength_mm[-1] + arch.arclength_mm[target.parent_index]
    cath.advance(s_junction - 3.0)
    cath.rotation_deg = rot
    cath.advance(400.0)
    assert cath.tip_branch == branch
    assert cath.at_dead_end


def test_pointing_away_goes_down_the_ascending_aorta() -> None:
    cath = Catheter(TREE, rotation_deg=rotation_for_branch(TREE, "left_common_carotid") + 180.0)
    cath.advance(500.0)
    assert cath.branch_names == ("descending_aorta", "aortic_arch")
    assert cath.at_dead_end


def test_each_branch_reachable_with_insert_and_rotate_commands_only() -> None:
    """As the demo operator would: insert, and rotate the tip between the bifurcations."""
    for branch in BRANCHES:
        rot = rotation_for_branch(TREE, branch)
        m = SimManipulator(Catheter(TREE, depth_mm=40.0))
        t = 0
        arch = TREE.branch("aortic_arch")
        s_j = TREE.root.arclength_mm[-1] + arch.arclength_mm[TREE.branch(branch).parent_index]
        # rotate away first (rotation 0 -> rot+180, the short way), then insert to 4 mm before the branch
        away = ((rot + 180.0) % 360.0 + 180.0) % 360.0 - 180.0
        m.command(0.0, math.copysign(90.0, away), t)
        while abs(m.catheter.rotation_deg - away) > 2.0:
            t += 10 * MS
            m.update(t)
        m.command(15.0, 0.0, t)
        while m.catheter.depth_mm < s_j - 4.0 - 1.0:
            t += 10 * MS
            m.update(t)
        m.command(1.0, 0.0, t)  # creep while turning towards the branch
        toward = away + 180.0
        m.command(1.0, 150.0, t)
        while m.catheter.rotation_deg < toward - 2.0:
            t += 10 * MS
            m.update(t)
        m.command(10.0, 0.0, t)
        t += 6000 * MS
        s = m.update(t)
        assert s.extra["branch"] == branch, (branch, s.extra["path"])


def test_commands_beyond_limits_are_refused_and_not_applied() -> None:
    m = SimManipulator(Catheter(TREE, depth_mm=40.0))
    m.command(5.0, 10.0, 0)
    for bad in ((25.0, 0.0), (-25.0, 0.0), (0.0, 200.0), (float("nan"), 0.0), (0.0, float("inf"))):
        with pytest.raises(SafetyError, match=r"limit|finite"):
            m.command(*bad, 0)
    s = m.update(MS)
    assert s.commanded_insert_mm_s == 5.0 and s.commanded_rotate_deg_s == 10.0
    assert isinstance(m, Manipulator)


def test_force_rises_at_a_dead_end_and_stops_the_manipulator() -> None:
    cath = Catheter(TREE, CatheterSpec(), rotation_deg=rotation_for_branch(TREE, "left_common_carotid") + 180)
    cath.advance(1000.0)
    assert cath.at_dead_end and cath.branch_names[-1] == "aortic_arch"
    cath.advance(-5.0)  # 5 mm before the aortic root
    m = SimManipulator(cath)
    m.command(5.0, 0.0, 0)
    t, forces = 0, []
    moving_force = None
    for _ in range(600):
        t += 10 * MS
        s = m.update(t)
        forces.append(s.force_n or 0.0)
        if moving_force is None and s.insert_mm_s >= 4.9:
            moving_force = s.force_n
        if s.stopped_reason:
            break
    assert cath.at_dead_end
    assert moving_force is not None and 0.0 < moving_force < 1.0  # friction while sliding
    # contact force rises to the limit (sampled every 10 ms, after the stop's 1000 mm/s² braking: the friction
    # part has fallen by then) ...
    assert max(forces) > 0.9 * m.limits.max_force_n
    assert s.stopped_reason is not None and "force" in s.stopped_reason  # ... and the manipulator stops
    # retracting relieves the contact force first
    m.command(-5.0, 0.0, t)
    for _ in range(400):
        t += 10 * MS
        s = m.update(t)
    assert s.extra["compression_mm"] == 0.0 and not s.extra["dead_end"]
    assert (s.force_n or 0.0) < 0.0  # pulling: friction opposes the retraction


def test_retracting_behind_a_bifurcation_forgets_the_branch() -> None:
    cath = Catheter(TREE, rotation_deg=rotation_for_branch(TREE, "left_subclavian"))
    cath.advance(250.0)
    assert cath.tip_branch == "left_subclavian"
    cath.advance(-70.0)
    assert cath.branch_names == ("descending_aorta", "aortic_arch")
    cath.advance(-1000.0)
    assert cath.depth_mm == 0.0 and cath.branch_names == ("descending_aorta",)


def test_custom_tree_dead_end_without_children() -> None:
    tree = VesselTree("tube", (TREE.root,))
    cath = Catheter(tree, depth_mm=1000.0)
    assert cath.at_dead_end and math.isclose(cath.depth_mm, TREE.root.arclength_mm[-1])


@settings(max_examples=60, deadline=None)
@given(
    rows=st.integers(min_value=1, max_value=120),
    sigma=st.floats(min_value=0.3, max_value=60.0),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_path_smoothing_equals_scipys_gaussian_filter1d(rows: int, sigma: float, seed: int) -> None:
    """The catheter path's smoothing (OpenCV, so ``sim record`` skips scipy's import) is scipy's filter."""
    from scipy.ndimage import gaussian_filter1d

    from app.sim.catheter import _gaussian_rows

    points = np.random.default_rng(seed).normal(scale=50.0, size=(rows, 3)).cumsum(axis=0)
    expected = gaussian_filter1d(points, sigma, axis=0, mode="nearest")
    np.testing.assert_allclose(_gaussian_rows(points, sigma), expected, rtol=0, atol=1e-9)
