"""The speed ramp of a manipulator axis (pure): speed up at the acceleration limit, slow down at the stopping
deceleration.

Every change of speed toward zero (a stop, a hold, a released dead-man, a slower command, the first half of a
reversal) brakes at ``decel``; only the part that moves away from zero (speeding up, the second half of a
reversal) is limited by ``accel``. Braking harder is never less safe than braking softly: it shortens the
distance the catheter coasts after the operator stops (docs/security.md, "Hold or disarm"). Hand-written: a
two-phase constant-acceleration profile, integrated exactly so the distance does not depend on the step.
"""

from __future__ import annotations

import math

__all__ = ["ramp"]


def _phase(v: float, goal: float, rate: float, dt: float) -> tuple[float, float, float]:
    """Move ``v`` toward ``goal`` at ``rate`` (<= 0: at once) for at most ``dt``: (speed, distance, time used)."""
    gap = goal - v
    if rate <= 0 or abs(gap) <= rate * dt:
        t = abs(gap) / rate if rate > 0 else 0.0
        return float(goal), 0.5 * (v + goal) * t, t
    v_end = v + math.copysign(rate * dt, gap)
    return v_end, 0.5 * (v + v_end) * dt, dt


def ramp(v: float, target: float, accel: float, decel: float, dt: float) -> tuple[float, float]:
    """Speed after ``dt`` seconds of heading from ``v`` to ``target``, and the distance covered meanwhile.

    Brakes at ``decel`` while the speed's magnitude falls (toward ``target`` if it has the same sign and is
    slower, else toward zero), then speeds up at ``accel`` toward ``target`` and cruises there."""
    if dt <= 0:
        return v, 0.0
    dist = 0.0
    if v != 0.0 and (target * v <= 0.0 or abs(target) < abs(v)):
        goal = target if target * v > 0.0 else 0.0
        v, d, used = _phase(v, goal, decel, dt)
        dist, dt = d, dt - used
        if dt <= 0:
            return v, dist
    v, d, used = _phase(v, target, accel, dt)
    return v, dist + d + v * (dt - used)
