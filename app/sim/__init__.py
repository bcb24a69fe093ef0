"""The simulator: phantom, catheter + manipulator, cameras, renderer, ground truth (docs/simulator.md).

Entry point for the surgery site and the demo: :class:`app.sim.world.SimWorld`.
"""
