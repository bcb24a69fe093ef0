"""Training sessions, the pure rules: roles and control hand-off (:mod:`.roles`), sessions and invitations
(:mod:`.registry`, :mod:`.service`), who may open a 3D view (:mod:`.scene_gate`), targets
(:mod:`.targets`), trainee metrics (:mod:`.trainee_metrics`) and the MCAP export format (:mod:`.mcap_export`,
:mod:`.mcap_schemas`, :mod:`.mcap_writer`). No SQLite, FastAPI or viser: the recorder, export and replay are
in :mod:`app.recording`, the HTTP routes in :mod:`app.operation_site.sessions_api`.
"""
