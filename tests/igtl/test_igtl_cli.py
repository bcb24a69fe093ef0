"""The --igtl-* options build the bridge component (or none)."""

from __future__ import annotations

import argparse

import pytest

from app.errors import ConfigError
from app.igtl_server.bridge import IgtlBridge
from app.igtl_server.cli import add_igtl_arguments, igtl_components


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_igtl_arguments(p)
    return p.parse_args(argv)


def test_off_by_default_and_on_with_a_port() -> None:
    assert igtl_components(_parse()) == []
    (bridge,) = igtl_components(_parse("--igtl-port", "18944", "--igtl-v3"))
    assert isinstance(bridge, IgtlBridge) and bridge.port == 18944 and bridge.header_version == 2
    assert not bridge.tdata
    (bridge,) = igtl_components(_parse("--igtl-port", "0", "--igtl-tdata"))
    assert bridge.tdata and bridge.header_version == 1


def test_bad_port_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="--igtl-port 70000"):
        igtl_components(_parse("--igtl-port", "70000"))
