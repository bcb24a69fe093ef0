"""The operation site's 3D view in viser: vessel tree, live catheter, predicted tip, fly-through (docs/scene.md).

Pure cores (no viser): :mod:`~app.scene.frames`, :mod:`~app.scene.vessels`, :mod:`~app.scene.mapping`,
:mod:`~app.scene.prediction`, :mod:`~app.scene.flythrough`, :mod:`~app.scene.handle`,
:mod:`~app.scene.manual_wiimote`, :mod:`~app.scene.wire`. The viser adapter: :mod:`~app.scene.scene`
(:class:`~app.scene.scene.SceneServer`), :mod:`~app.scene.scene_gui`, :mod:`~app.scene.camera_sync`.
Importing this package imports neither viser nor the simulator.
"""
