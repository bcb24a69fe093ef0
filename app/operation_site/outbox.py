"""What waits to go to the surgery site on the control socket, in the order that keeps stopping first (pure).

Stopping always wins: a stop must never wait behind commands. Commands are *target speeds*, so one still
waiting when a newer one arrives is moot; a stop makes every command queued before it moot as well. Rules:

- A ``stop`` (and a ``control`` ``emergency_stop``) goes to the urgent lane, sent before anything else, and
  cancels every command still waiting; an emergency stop also cancels a waiting ``arm`` (an arm pressed before
  the emergency stop must not re-arm the rig after it).
- A command replaces the command at the tail of the queue (newest target wins), but never jumps over another
  message: ``[command, arm] + command`` stays in that order.
- Everything else (``arm``, ``feedback_mode``) keeps its order.

The link's sender task takes from :meth:`Outbox.pop` one message at a time and awaits each send, so a
congested link backs up here, where a stop can overtake, not in the socket's buffer.
"""

from __future__ import annotations

from collections import deque

from pydantic import BaseModel

from app.protocol.messages import CommandMsg, ControlMsg, StopMsg

__all__ = ["Outbox"]


def _urgent(msg: BaseModel) -> bool:
    return isinstance(msg, StopMsg) or (isinstance(msg, ControlMsg) and msg.action == "emergency_stop")


class Outbox:
    """Two lanes: urgent (stops, in order) and normal (the rest, commands coalesced at the tail)."""

    def __init__(self) -> None:
        self._urgent: deque[BaseModel] = deque()
        self._normal: deque[BaseModel] = deque()
        self.superseded = 0  # commands that never went out because a newer command or a stop made them moot

    def __len__(self) -> int:
        return len(self._urgent) + len(self._normal)

    def put(self, msg: BaseModel) -> None:
        if _urgent(msg):
            drop_arm = isinstance(msg, ControlMsg)
            kept = [
                m
                for m in self._normal
                if not isinstance(m, CommandMsg) and not (drop_arm and isinstance(m, ControlMsg) and m.action == "arm")
            ]
            self.superseded += sum(1 for m in self._normal if isinstance(m, CommandMsg))
            self._normal = deque(kept)
            self._urgent.append(msg)
        elif isinstance(msg, CommandMsg) and self._normal and isinstance(self._normal[-1], CommandMsg):
            self._normal[-1] = msg
            self.superseded += 1
        else:
            self._normal.append(msg)

    def pop(self) -> BaseModel | None:
        """The next message to send, urgent first; None when empty."""
        if self._urgent:
            return self._urgent.popleft()
        if self._normal:
            return self._normal.popleft()
        return None

    def clear(self) -> int:
        """Forget everything waiting (the link dropped: nothing old may reach the next connection)."""
        n = len(self)
        self._urgent.clear()
        self._normal.clear()
        return n
