"""Sub-commands of this subsystem (placeholder until the subsystem registers its commands)."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add this subsystem's sub-commands to ``telecath``."""
