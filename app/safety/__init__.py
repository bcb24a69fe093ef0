"""Safety rules, pure (docs/security.md): the slave side's :mod:`.supervisor` (dead-man, arming, force limit,
e-stop, hold), its :mod:`.watchdog`, and the command :mod:`.guards` (sequence numbers against replay, rate and
slew limits) both sites apply. Time is passed in; no I/O.
"""
