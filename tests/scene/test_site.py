"""The scene inside a real operation site linked to a real surgery site running the simulator (loopback)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import httpx
import numpy as np

from app.viewer.scene import SceneServer, SceneSettings


def test_scene_starts_and_stops_with_the_operation_site_and_maps_live_telemetry(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any]
) -> None:
    from app.sim.world import SimWorld
    from app.surgery_site.world import SiteSimWorld

    world = SiteSimWorld(SimWorld(cameras=("front",), seed=3))
    s = surgery(world=world, use_stereo=False)
    sc = SceneServer(SceneSettings(mesh_voxel_mm=2.0))
    o = operation(s, components=(sc,))
    wait(lambda: sc.server is not None and sc.stats.frames_in > 20, 30, "telemetry reaching the scene")
    assert httpx.get(sc.url, timeout=10).status_code == 200  # the viser page on its own port
    wait(lambda: sc._mapper.cameras.get("front") is not None, 10, "the hello's front camera model")
    found = wait(lambda: sc.stats.last_source == "centerline_2d" and sc._view is not None, 30, "a 2D tip mapped")
    assert found
    truth = np.asarray(world.truth()["tip_world_mm"])
    # The tracked 2D tip, lifted onto the centerline through the front camera, lies near the simulator's truth.
    err = float(np.linalg.norm(sc._view.tip - truth))
    print(f"2D tip on the centerline vs truth: {err:.1f} mm")
    assert err < 20.0, (sc._view.tip, truth)
    o.stop()
    assert sc.server is None  # stopped with the site
