"""The reconstructed shape fits the wire budget (<= 600 bytes) and the quantisation adds <= 0.1 mm RMS."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from app.protocol.telemetry import Telemetry, decode_telemetry, encode_telemetry
from app.stereo.reconstruct import StereoReconstructor
from app.stereo.sparse import SparseParams
from app.stereo.wire import shape_section_bytes, to_wire, wire_error_mm


def test_shape_on_the_wire(sim_cal, sim_frames) -> None:
    f = sim_frames[1]
    st = sim_cal.result.stereo
    shape = StereoReconstructor(st).reconstruct(f.images["left"], f.images["right"])
    dense = StereoReconstructor(st, sparse=replace(SparseParams(), n_points=600)).reconstruct(
        f.images["left"], f.images["right"]
    )
    assert shape is not None and dense is not None
    q, tip = to_wire(shape)
    t = Telemetry(1, 0, 0, 0, (1.0, 2.0), 0.0, False, tip_mm=tip, shape=q)
    raw = encode_telemetry(t)
    head_only = encode_telemetry(replace(t, shape=None, tip_mm=None))
    assert shape_section_bytes(q) + 15 == len(raw) - len(head_only)
    assert shape_section_bytes(q) <= 600
    back = decode_telemetry(raw).shape
    assert back is not None
    assert wire_error_mm(dense.points_mm, back) <= 0.1


def test_long_shapes_are_resampled_to_the_budget() -> None:
    from app.interfaces import Shape3D

    s = np.linspace(0, 300, 1000)
    pts = np.c_[20 * np.sin(s / 30), s, 500 + 10 * np.cos(s / 40)]
    q, _ = to_wire(Shape3D(points_mm=pts, tip_mm=tuple(pts[-1])), max_points=200)
    assert len(q.q) == 90 and shape_section_bytes(q) <= 600
