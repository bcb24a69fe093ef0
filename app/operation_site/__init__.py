"""The operation site (adapter): FastAPI server, the link to the surgery site, the sessions HTTP routes, the 3D
view's proxy, assembly of its components (:mod:`app.ports`).
"""
