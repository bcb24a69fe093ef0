"""The surgery site (adapter): FastAPI server, capture, control and pipeline wiring, settings and world
assembly. Its safety rules are in :mod:`app.safety`, its vision in :mod:`app.vision`.
"""
