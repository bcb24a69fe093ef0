"""Recordings with 3D data for the replay tests (tests/scene/test_replay.py, tests/browser/test_replay.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.protocol.messages import HelloMsg
from app.protocol.telemetry import Telemetry, encode_telemetry, quantise_shape
from app.recording.recorder import Recorder
from app.scene.frames import T_from_row_major

__all__ = ["S", "record_3d_session", "sim_hello"]

S = 1_000_000_000


def sim_hello() -> HelloMsg:
    from app.sim.world import SimWorld

    world = SimWorld()  # front + the stereo pair: TIP3D/SHAPE are in the "left" camera frame
    return HelloMsg(
        site="surgery",
        image_size=world.image_size,
        fps=world.fps,
        cameras=world.camera_names,
        camera_models=world.hello_camera_models(),
        phantom=world.phantom_name,
    )


def record_3d_session(
    path: Path, n: int = 30, dt_ms: int = 33, sid: str = "s1", hello_t_ns: int = 0, name: str = "replay test"
) -> np.ndarray:
    """A session of ``n`` stereo frames whose tip walks 1 mm per frame; returns the world tips (n, 3)."""
    h = sim_hello()
    T_world_left = T_from_row_major(h.camera_models["left"]["T_world_camera"])
    T_left_world = np.linalg.inv(T_world_left)
    start, step = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.2, 0.0])
    world = np.array([start + k * step for k in range(n + 5)])
    left = world @ T_left_world[:3, :3].T + T_left_world[:3, 3]
    rec = Recorder(path)
    rec.start_session(sid, name, 0)
    rec.event(sid, hello_t_ns, "hello", h.model_dump(mode="json"))
    t0 = 5 * S
    for k in range(n):
        shape = left[k : k + 6]  # tip last
        f = Telemetry(
            frame_id=100 + k,
            t_capture_ns=t0 + k * dt_ms * 1_000_000,
            t_processed_ns=t0,
            t_sent_ns=t0,
            tip_px=(100.0, 100.0),
            speed_px_s=0.0,
            moving=True,
            tip_mm=tuple(float(x) for x in shape[-1]),
            shape=quantise_shape(shape),
            force_n=0.01 * k,
        )
        t_ns = t0 + k * dt_ms * 1_000_000
        raw = encode_telemetry(f)
        rec.telemetry(sid, t_ns, f.frame_id, f.tip_px, 0.0, True, raw, force_n=f.force_n, delay_ms=50.0 + k)
    rec.close()
    return world[5 : n + 5]
