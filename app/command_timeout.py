"""The drive's own command timeout (pure): a velocity setpoint that expires.

Every moving command the surgery site applies reaches the manipulator with an expiry: the moment it was
received plus the watchdog's hold window (:class:`app.surgery_site.control.CommandGate`). The drive heads for
the setpoint only until then and brakes at its stopping deceleration after it, whether or not anyone calls it on
time: :func:`advance` integrates from timestamps, so when the process running the drive was not scheduled for a
while (a host stall), the next update applies the expiry analytically and the catheter is where it would be had
the drive braked at the expiry. The supervisor's ``hold`` (which comes when that process runs again) then only
records what the drive already did. A real servo drive's firmware watchdog, fed the window with each command, is
the same rule in hardware; this is that rule for the simulated drives (:mod:`app.sim.catheter`,
:mod:`app.surgery_site.simple_world`) and the contract of ``Manipulator.command(..., expires_ns=)``.

Bounds (``tests/test_command_timeout.py``, hypothesis): after the last command, received at ``t_c`` with speed
``v`` and expiry ``e``, the axis covers at most ``|v_max| (e - t_c) + v_max^2 / (2 decel)`` (``v_max``: the
larger of ``|v|`` and the speed at ``t_c``) and is at rest by ``e + v_max / decel``, whatever the times at which
it is updated. Hand-written: a split of the two-phase ramp (:func:`app.speed_ramp.ramp`) at the expiry.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.speed_ramp import ramp

__all__ = ["EXPIRED_REASON", "Setpoint", "advance", "at_rest_by_ns", "coast_bound"]

#: A drive's stop reason once a moving setpoint has run out.
EXPIRED_REASON = "command timeout: no fresh command by the setpoint's expiry; braked to rest"


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A target speed and when it stops applying (``expires_ns``; ``None``: until replaced, e.g. a zero)."""

    speed: float = 0.0
    expires_ns: int | None = None

    def target_at(self, t_ns: int) -> float:
        """The speed the drive heads for at ``t_ns``: the setpoint before its expiry, zero from it on."""
        return 0.0 if self.expires_ns is not None and t_ns >= self.expires_ns else self.speed

    def expired(self, t_ns: int) -> bool:
        """Whether a moving setpoint has run out at ``t_ns``."""
        return self.speed != 0.0 and self.expires_ns is not None and t_ns >= self.expires_ns


def advance(v: float, setpoint: Setpoint, accel: float, decel: float, t0_ns: int, t1_ns: int) -> tuple[float, float]:
    """Speed at ``t1_ns`` and distance covered from ``t0_ns``, starting at speed ``v``: heading for
    ``setpoint.speed`` until its expiry and for zero after it (accelerating at ``accel``, braking at ``decel``,
    :func:`app.speed_ramp.ramp`). Exact whatever the split of ``[t0, t1]`` into calls."""
    if t1_ns <= t0_ns:
        return v, 0.0
    e = setpoint.expires_ns
    if e is None or e >= t1_ns:
        return ramp(v, setpoint.speed, accel, decel, (t1_ns - t0_ns) / 1e9)
    dist = 0.0
    if e > t0_ns:
        v, dist = ramp(v, setpoint.speed, accel, decel, (e - t0_ns) / 1e9)
    v, braked = ramp(v, 0.0, accel, decel, (t1_ns - max(t0_ns, e)) / 1e9)
    return v, dist + braked


def coast_bound(v_max: float, window_ns: int, decel: float) -> float:
    """The most an axis can cover after a command whose expiry is ``window_ns`` later, at speeds up to
    ``|v_max|``: the window at full speed plus the stopping distance."""
    v = abs(v_max)
    return v * window_ns / 1e9 + (v * v / (2.0 * decel) if decel > 0 else 0.0)


def at_rest_by_ns(v_max: float, expires_ns: int, decel: float) -> int:
    """When an axis at speeds up to ``|v_max|`` is at rest at the latest, its setpoint expiring at ``expires_ns``."""
    return expires_ns + (int(abs(v_max) / decel * 1e9) + 1 if decel > 0 else 0)
