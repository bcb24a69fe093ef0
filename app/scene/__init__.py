"""The operation site's 3D view, the pure part (docs/scene.md): :mod:`.frames`, :mod:`.vessels`,
:mod:`.mapping`, :mod:`.prediction`, :mod:`.flythrough`, :mod:`.handle`, :mod:`.manual_wiimote`,
:mod:`.replay_clock`, :mod:`.text`, :mod:`.wire` (a viser wire codec for tests and benches). No viser and no
simulator: the viser adapter is :mod:`app.viewer`.
"""
