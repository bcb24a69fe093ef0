"""Delay, the pure part (docs/delay.md): clock sync, link settings and presets, the shaper, delay statistics,
rolling windows, the Prometheus exposition, image-feedback encoding. No sockets, servers or FastAPI: the
adapters that use these (impairment proxy, dashboard, experiments) are in :mod:`app.netlab`.
"""
