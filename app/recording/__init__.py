"""Recording and replay, the adapters of :mod:`app.sessions` (docs/sessions.md): :mod:`.recorder` (SQLite),
:mod:`.export` (a recording to MCAP / Parquet / CSV), :mod:`.replay` (a recording replayed in a viser scene),
:mod:`.cli` (``telecath sessions``).
"""
