"""Command-line glue for the 3D scene, for the commands that host an operation site (``operation-site``, ``demo``).

The hosting command adds the flags with :func:`add_scene_arguments` and builds the component with
:func:`scene_from_args` (None when the view is off)::

    add_scene_arguments(parser)
    ...
    scene = scene_from_args(args, host=settings.host)
    app = create_app(settings, components=[scene] if scene else [])

Flags (environment variables in brackets):

``--scene-port N``  [TELECATH_SCENE_PORT]  serve the viser 3D view on port N (0 = any free port; unset = no 3D view)
``--scene-mesh F``  [TELECATH_SCENE_MESH]  show this STL/OBJ/PLY (world frame, mm) instead of the phantom's mesh
``--wiimote M``     [TELECATH_WIIMOTE]     ``gui`` (default: the view's Wiimote panel emits poses itself),
                                           ``simulated`` (the whole simulated chain: HID reports, decoder, pose,
                                           Kalman, steered from the same panel), ``hid`` (a real Wiimote)
``--scene-camera P`` fly-through camera path: ``follow`` (default), ``direct``, ``handle`` (docs/scene.md)
``--wiimote-handle``  let the 3D page switch the Wiimote to master handle (the viser port has no login: trusted
                      networks only)
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping

from app.errors import ConfigError
from app.scene.scene import SceneServer, SceneSettings

__all__ = ["add_scene_arguments", "scene_from_args"]


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("3D view (viser)")
    g.add_argument("--scene-port", type=int, default=None, help="port of the 3D view (0 = any free; unset = off)")
    g.add_argument("--scene-mesh", default=None, help="STL/OBJ/PLY to show instead of the phantom mesh (world, mm)")
    g.add_argument(
        "--wiimote",
        choices=("simulated", "hid", "gui"),
        default=None,
        help="what steers the fly-through and can drive the catheter (default simulated)",
    )
    g.add_argument(
        "--scene-camera",
        choices=("follow", "direct", "handle"),
        default=None,
        help="fly-through camera path (default follow)",
    )


def scene_from_args(
    args: argparse.Namespace, host: str = "127.0.0.1", env: Mapping[str, str] = os.environ
) -> SceneServer | None:
    """The :class:`SceneServer` the flags ask for, or None when no ``--scene-port`` / TELECATH_SCENE_PORT."""
    port_s = args.scene_port if getattr(args, "scene_port", None) is not None else env.get("TELECATH_SCENE_PORT")
    if port_s is None or port_s == "":
        return None
    try:
        port = int(port_s)
    except ValueError as exc:
        raise ConfigError(f"--scene-port / TELECATH_SCENE_PORT must be a port number, got {port_s!r}") from exc
    if not 0 <= port <= 65535:
        raise ConfigError(f"--scene-port must be in [0, 65535], got {port}")
    mesh = getattr(args, "scene_mesh", None) or env.get("TELECATH_SCENE_MESH") or None
    mode = getattr(args, "wiimote", None) or env.get("TELECATH_WIIMOTE") or "gui"
    camera = getattr(args, "scene_camera", None) or "follow"
    if mode not in ("simulated", "hid", "gui"):
        raise ConfigError(f"--wiimote / TELECATH_WIIMOTE must be simulated, hid or gui, got {mode!r}")
    wiimote: object | None
    if mode == "simulated":
        wiimote = "simulated"
    elif mode == "hid":
        from app.wiimote.device import WiimoteReader, hid_opener
        from app.wiimote.stream import WiimotePoseStream

        wiimote = WiimotePoseStream(WiimoteReader(hid_opener()))
    else:
        wiimote = None
    settings = SceneSettings(
        host=host,
        port=port,
        mesh_path=mesh,
        camera_path=camera,  # type: ignore[arg-type]
        wiimote_handle=bool(getattr(args, "wiimote_handle", False)),
    )
    return SceneServer(settings, wiimote=wiimote)
