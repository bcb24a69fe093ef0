"""One browser's view of the 3D scene: its view mode, steering source, mouse look and camera sender.

Created by :func:`app.viewer.scene_gui.on_client` for each viser client and kept by
:class:`app.viewer.scene.SceneServer` (which moves the fly-through cameras of all of them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["ClientView", "ViewMode"]

ViewMode = Literal["overview", "fly-through"]


@dataclass
class ClientView:
    mode: ViewMode = "overview"
    steer: Literal["wiimote", "mouse"] = "wiimote"
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    sender: Any = None  # app.viewer.camera_sync.CameraSender, created with the client (needs viser)
    last_push_ns: int = 0
    apply_mode: Callable[[str], None] | None = None  # what the client's "View mode" dropdown does
