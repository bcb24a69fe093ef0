import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import PhantomError
from app.scene.vessels import Branch, VesselTree, demo_tree, tree_from_phantom, tube_mesh


def test_tree_from_the_simulator_phantom_keeps_topology():
    from app.sim.phantom import default_phantom

    ph = default_phantom()
    tree = tree_from_phantom(ph)
    assert len(tree.points) == sum(len(b.points_mm) for b in ph.branches)
    # Every path starts at the insertion point (the root's first point).
    for i in (1, len(tree.points) // 2, len(tree.points) - 1):
        path = tree.path_to(i)
        assert path[0] == 0 and path[-1] == i
        steps = np.linalg.norm(np.diff(tree.points[path], axis=0), axis=1)
        assert steps.max() < 3.0  # a connected polyline, ~1 mm samples
    # A branch's first point hangs off its parent's named point.
    sub = next(b for b in ph.branches if b.name == "left_subclavian")
    k = int(np.nonzero(tree.branch_of == ph.branches.index(sub))[0][0])
    assert np.allclose(tree.points[tree.parent[k]], sub.points_mm[0])


def test_mesh_only_phantom_and_bad_branches_are_refused():
    class MeshOnly:
        name = "m"
        branches = ()

    with pytest.raises(PhantomError, match="no centerlines"):
        tree_from_phantom(MeshOnly())
    with pytest.raises(PhantomError, match="radius"):
        VesselTree([Branch("a", np.zeros((3, 3)) + np.arange(3)[:, None], np.array([1.0, -1.0, 1.0]))])
    with pytest.raises(PhantomError, match="parent"):
        VesselTree([Branch("a", np.arange(9.0).reshape(3, 3), np.ones(3), parent=3)])


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 108), st.tuples(*(st.floats(-40, 40),) * 3))
def test_clamp_inside_never_leaves_the_lumen(i, offset):
    tree = demo_tree()
    p = tree.points[i] + np.asarray(offset)
    q = tree.clamp_inside(p, margin_mm=1.0)
    assert tree.inside(q, margin_mm=0.999)
    if tree.inside(p, margin_mm=1.0):
        assert np.allclose(q, p)


def test_nearest_to_ray_finds_the_point_the_ray_passes():
    tree = demo_tree()
    target = tree.points[70]
    origin = target + np.array([0.0, 0.0, -400.0])
    i = tree.nearest_to_ray(origin, target - origin)
    assert np.linalg.norm(tree.points[i] - target) < tree.radii[70] + 1e-6


def test_tube_mesh_surrounds_the_centerline():
    tree = demo_tree()
    v, f = tube_mesh(tree, sides=12)
    assert f.max() < len(v) and v.dtype == np.float32
    i, d = tree.nearest(v[5])
    assert abs(d - tree.radii[i]) < 1.0
