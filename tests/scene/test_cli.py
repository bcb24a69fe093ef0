import argparse

import pytest

from app.errors import ConfigError
from app.scene.cli import add_scene_arguments, scene_from_args


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_scene_arguments(p)
    return p.parse_args(list(argv))


def test_no_port_means_no_view_and_flags_build_the_component():
    assert scene_from_args(_args(), env={}) is None
    sc = scene_from_args(_args("--scene-port", "0", "--wiimote", "gui", "--scene-camera", "direct"), env={})
    assert sc is not None and sc.settings.port == 0 and sc.settings.camera_path == "direct"
    sc = scene_from_args(_args(), env={"TELECATH_SCENE_PORT": "8900", "TELECATH_WIIMOTE": "simulated"})
    assert sc is not None and sc.settings.port == 8900 and sc._wiimote_stream == "simulated"


def test_bad_values_say_what_to_pass():
    with pytest.raises(ConfigError, match="port number"):
        scene_from_args(_args(), env={"TELECATH_SCENE_PORT": "eighty"})
    with pytest.raises(ConfigError, match=r"\[0, 65535\]"):
        scene_from_args(_args("--scene-port", "70000"), env={})
    with pytest.raises(ConfigError, match="simulated, hid or gui"):
        scene_from_args(_args("--scene-port", "0"), env={"TELECATH_WIIMOTE": "joystick"})
