"""The 3D view in viser, the adapter of :mod:`app.scene` (docs/scene.md): :mod:`.scene`
(:class:`~app.viewer.scene.SceneServer`, an operation-site component), :mod:`.scene_gui` (its GUI panels),
:mod:`.client_view` (one browser's view state), :mod:`.camera_sync` (fly-through cameras).
"""
