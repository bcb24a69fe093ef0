"""Pushing fly-through camera poses to viser clients, cheaply (the design is in docs/scene.md).

viser's public ``client.camera.position`` / ``look_at`` / ``up_direction`` setters each re-derive the camera
orientation with ``tf.SO3`` maths and queue one or two messages, so one pose costs ~4 messages and three
orientation solves per client (~0.5 ms of Python per client per tick, docs/reference/stack.md). The ``direct``
path here queues exactly the three messages the browser needs (position, look-at, and the up direction only
when it changed) into the client's own buffer inside ``client.atomic()``, skips clients whose pose did not
visibly change since the last send, and flushes that client's buffer at once. The ``handle`` path uses the
public setters (kept as the measured baseline, ``bench/scene.py --camera-path handle``).

The direct path writes viser's camera messages through ``client._websock_connection.queue_message``, a private
attribute of viser 1.1.1; :func:`direct_path_available` checks it exists and the scene falls back to the
public setters if it does not.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import viser
from viser import _messages

from app.scene.flythrough import CameraPose

__all__ = ["CameraPath", "CameraSender", "direct_path_available"]

CameraPath = Literal["direct", "handle"]


def direct_path_available(client: viser.ClientHandle) -> bool:
    conn = getattr(client, "_websock_connection", None)
    return conn is not None and hasattr(conn, "queue_message") and hasattr(_messages, "SetCameraLookAtMessage")


class CameraSender:
    """Per-client memory of the last pose sent, and the send itself. One instance per client."""

    def __init__(self, client: viser.ClientHandle, path: CameraPath = "direct") -> None:
        self.client = client
        self.path: CameraPath = path if path == "handle" or direct_path_available(client) else "handle"
        self.last: CameraPose | None = None
        self.sent = 0
        self.skipped = 0

    def forget(self) -> None:
        """Make the next :meth:`send` go out even if unchanged (after a mode switch or a camera reset)."""
        self.last = None

    def send(self, pose: CameraPose, flush: bool = True) -> bool:
        """Send ``pose`` unless it is within the change gate of the last one sent. True if sent."""
        if pose.close_to(self.last):
            self.skipped += 1
            return False
        up_changed = self.last is None or float(np.dot(pose.up, self.last.up)) < 0.99999
        if self.path == "direct":
            conn = self.client._websock_connection
            with self.client.atomic():
                conn.queue_message(_messages.SetCameraPositionMessage(_t3(pose.position)))
                conn.queue_message(_messages.SetCameraLookAtMessage(_t3(pose.look_at)))
                if up_changed:
                    conn.queue_message(_messages.SetCameraUpDirectionMessage(_t3(pose.up)))
        else:
            cam = self.client.camera
            with self.client.atomic():
                cam.position = pose.position
                cam.look_at = pose.look_at
                if up_changed:
                    cam.up_direction = pose.up
        if flush:
            self.client.flush()
        self.last = pose
        self.sent += 1
        return True


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
