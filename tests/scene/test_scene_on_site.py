"""The Wiimote master handle through the real operation site (not a stand-in context): the 3D scene is a
component of a real operation site linked to a real surgery site, and its commands go through the sessions'
checks (they act for the control holder) and the site link to the surgery site's manipulator."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from websockets.sync.client import connect

from app.protocol.messages import JoinMsg, dump_message
from app.scene.manual_wiimote import ManualWiimote
from app.scene.vessels import demo_tree, tube_mesh
from app.viewer.scene import SceneServer, SceneSettings


def test_wiimote_handle_drives_the_real_surgery_site_for_the_control_holder(
    surgery: Callable[..., Any], operation: Callable[..., Any], wait: Callable[..., Any], tmo: Callable[[float], float]
) -> None:
    tree = demo_tree()
    sc = SceneServer(SceneSettings(wiimote_handle=True), phantom=tree, mesh=tube_mesh(tree))
    s = surgery()
    o = operation(s, components=(sc,))
    wait(lambda: o.site.link.up, 10, "the link")
    sc.enable_handle(True)
    wm = ManualWiimote()
    wm.buttons.add("b")

    def drive(push_mm: float, t_ms: int) -> None:
        wm.push_mm = push_mm
        sc.on_pose(wm.sample(t_ms * 1_000_000))

    # nobody holds control: the handle's commands are refused at the operation site, none is forwarded
    before = o.site.commands_forwarded
    drive(13.0, 0)
    drive(26.0, 40)
    with connect(o.ws_url + "/ws", open_timeout=tmo(5)) as ws:
        ws.send(dump_message(JoinMsg(token=o.tokens["instructor"], name="instructor")))
        wait(lambda: o.site.sessions.registry.sessions()[0].controller is not None, 10, "the instructor")
        assert o.site.commands_forwarded == before
        # the instructor holds control: the handle acts for them; (26 - 13 - 3 dead zone) mm x 2 -> 20 mm/s
        wm.buttons.clear()
        drive(13.0, 80)  # dead-man released
        wm.buttons.add("b")
        drive(13.0, 120)  # press edge: neutral
        drive(26.0, 160)
        wait(lambda: s.site.last_command is not None, 10, "a handle command at the surgery site")
        wait(
            lambda: s.site.world.update(time.monotonic_ns()).commanded_insert_mm_s == 20.0,
            10,
            "the manipulator to be commanded 20 mm/s",
        )
        assert o.site.commands_forwarded > before
