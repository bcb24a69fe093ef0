"""Training sessions: roles and control hand-off, command guards, recording, replay and trainee metrics.

Pure cores (:mod:`roles`, :mod:`registry`, :mod:`guards`, :mod:`trainee_metrics`) and one adapter
(:mod:`recorder`, SQLite). The operation site wires them to its WebSockets and pages.
"""
