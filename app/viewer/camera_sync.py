"""Fly-through cameras for many viser clients (the design and its measurements are in docs/scene.md).

Three paths, chosen by ``SceneSettings.camera_path``:

- ``follow`` (default): the fly-through eye is a *shared* scene node (``/flythrough/wiimote``, and
  ``/flythrough/base`` without the Wiimote's steering), updated once per telemetry frame in the same batched
  broadcast as the catheter. Each browser in fly-through mode runs a small follower (installed once, on entering
  the mode, with viser's ``RunJavascriptMessage``) that copies that node's world pose into its own camera every
  animation frame and adds its own look offsets. Python work per frame is O(1) in the number of viewers and
  there is no per-client camera message at all.
- ``direct``: per-client camera messages, queued cheaply (below).
- ``handle``: viser's public ``client.camera`` setters (the measured baseline).

viser's public ``client.camera.position`` / ``look_at`` / ``up_direction`` setters each re-derive the camera
orientation with ``tf.SO3`` maths and queue one or two messages, so one pose costs ~4 messages and three
orientation solves per client (the ``handle`` path below: bench/scene.py, docs/scene.md). The ``direct``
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

__all__ = ["CameraPath", "CameraSender", "direct_path_available", "follow_js", "run_js", "unfollow_js"]

CameraPath = Literal["follow", "direct", "handle"]

FOLLOW_NODES = {"wiimote": "/flythrough/wiimote", "mouse": "/flythrough/base"}

# The browser side of the "follow" path. Reads the node's world pose from viser's scene graph
# (window.__viserMutable, which viser 1.1.1 exposes for its own end-to-end tests) and sets the camera-controls
# target; three.js classes are taken from the node itself (the page has no global THREE).
_FOLLOW_JS = """
(() => {
  const w = window;
  const st = w.__telecathFly || (w.__telecathFly = {frames: 0});
  Object.assign(st, {active: true, node: %(node)s, yaw: %(yaw)r, pitch: %(pitch)r, ahead: %(ahead)r});
  if (%(reset)s) { st.dyaw = 0; st.dpitch = 0; }
  if (st.loop) return;
  st.loop = true;
  st.dyaw = 0; st.dpitch = 0;
  // Mouse look (the fallback when no Wiimote steers): drag on the 3D canvas, right = look right, up = look up.
  // The follower rewrites the camera every frame, so viser's own orbit drag has no lasting effect meanwhile.
  let last = null;
  const clamp = (v, a) => Math.max(-a, Math.min(a, v));
  window.addEventListener("pointerdown", (e) => {
    if (st.active && e.target && e.target.tagName === "CANVAS") last = [e.clientX, e.clientY];
  }, {capture: true});
  window.addEventListener("pointermove", (e) => {
    if (!last || !st.active) return;
    st.dyaw = clamp(st.dyaw + (e.clientX - last[0]) * 0.25, 75);
    st.dpitch = clamp(st.dpitch - (e.clientY - last[1]) * 0.25, 60);
    last = [e.clientX, e.clientY];
  }, {capture: true});
  window.addEventListener("pointerup", () => { last = null; }, {capture: true});
  const step = () => {
    requestAnimationFrame(step);
    if (!st.active) return;
    const m = w.__viserMutable;
    if (!m || !m.cameraControl) return;
    const obj = m.nodeRefFromName[st.node];
    if (!obj) return;
    obj.updateWorldMatrix(true, false);
    const V = obj.position.constructor, Q = obj.quaternion.constructor;
    const p = new V(), q = new Q();
    obj.getWorldPosition(p);
    obj.getWorldQuaternion(q);
    const y = (st.yaw + st.dyaw) * Math.PI / 180, t = (st.pitch + st.dpitch) * Math.PI / 180;
    // OpenCV camera axes (x right, y down, z forward): yaw to the right, then pitch up.
    const f = new V(Math.cos(t) * Math.sin(y), -Math.sin(t), Math.cos(t) * Math.cos(y)).applyQuaternion(q);
    const a = p.clone().add(f.multiplyScalar(st.ahead));
    m.cameraControl.setLookAt(p.x, p.y, p.z, a.x, a.y, a.z, false);
    st.frames += 1;
    st.eye = [p.x, p.y, p.z];
  };
  requestAnimationFrame(step);
})();
"""


def follow_js(steer: str, yaw_deg: float, pitch_deg: float, ahead_mm: float, reset_mouse: bool = False) -> str:
    """The follower for a client steering with ``steer`` ("wiimote" or "mouse") plus its own look offsets
    (slider ``yaw_deg``/``pitch_deg`` + mouse drag, which ``reset_mouse`` clears)."""
    import json

    node = json.dumps(FOLLOW_NODES.get(steer, FOLLOW_NODES["wiimote"]))
    return _FOLLOW_JS % {
        "node": node,
        "yaw": float(yaw_deg),
        "pitch": float(pitch_deg),
        "ahead": float(ahead_mm),
        "reset": "true" if reset_mouse else "false",
    }


def unfollow_js() -> str:
    return "window.__telecathFly && (window.__telecathFly.active = false);"


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in one client's page (viser's own mechanism for plotly.js; private in 1.1.1)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))
    client.flush()


def direct_path_available(client: viser.ClientHandle) -> bool:
    conn = getattr(client, "_websock_connection", None)
    return conn is not None and hasattr(conn, "queue_message") and hasattr(_messages, "SetCameraLookAtMessage")


class CameraSender:
    """Per-client memory of the last pose sent, and the send itself. One instance per client."""

    def __init__(self, client: viser.ClientHandle, path: CameraPath = "direct") -> None:
        self.client = client
        self.path: CameraPath = path if path != "direct" or direct_path_available(client) else "handle"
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
