"""The ``telecath`` command as a new user meets it: every sub-command's ``--help`` describes it and says each
option's default, and ``telecath --version`` answers without importing the heavy libraries."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections.abc import Iterator

import pytest

from app import __version__
from app.cli import build_parser, main

# An option needs no stated default when it is required, or a switch that is off unless given.
SWITCHES = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._CountAction)


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield " ".join(path), parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, (*path, name))


COMMANDS = dict(_walk(build_parser(), ("telecath",)))


def test_the_tree_holds_every_command() -> None:
    for name in ("telecath demo", "telecath sim record", "telecath calibrate", "telecath wiimote simulate"):
        assert name in COMMANDS
    assert len(COMMANDS) > 20


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_has_a_description_and_every_option_its_default(command: str) -> None:
    parser = COMMANDS[command]
    assert (parser.description or "").strip(), f"{command} --help has no description"
    missing = []
    for action in parser._actions:
        if not action.option_strings or isinstance(action, argparse._HelpAction | argparse._VersionAction):
            continue
        if action.required or isinstance(action, SWITCHES):
            continue
        text = parser._get_formatter()._expand_help(action) if action.help else ""
        if not re.search(r"\bdefault", text, re.I):
            missing.append(f"{action.option_strings[0]} ({action.help!r})")
    assert not missing, f"{command}: options that do not say their default: {', '.join(missing)}"


@pytest.mark.parametrize("command", ["telecath sim record", "telecath calibrate", "telecath demo"])
def test_help_prints(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*command.split()[1:], "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert (COMMANDS[command].description or "").split()[0] in out and "default" in out


def test_version_imports_no_heavy_library() -> None:
    """In a fresh interpreter: after ``main(["--version"])`` none of numpy, OpenCV, FastAPI ... is loaded."""
    code = (
        "import io, json, sys, contextlib\n"
        "out = io.StringIO()\n"
        "with contextlib.redirect_stdout(out):\n"
        "    status = __import__('app.cli', fromlist=['main']).main(['--version'])\n"
        "heavy = ('numpy', 'cv2', 'fastapi', 'numba', 'viser', 'pydantic', 'uvicorn', 'scipy', 'websockets')\n"
        "loaded = [m for m in heavy if m in sys.modules]\n"
        "print(json.dumps({'status': status, 'out': out.getvalue(), 'loaded': loaded}))\n"
    )
    result = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert result == {"status": 0, "out": f"telecath {__version__}\n", "loaded": []}


def test_version_after_a_subcommand_is_not_taken_for_the_top_level_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["sessions", "list", "--version"])
    assert exit_info.value.code == 2 and "unrecognized arguments: --version" in capsys.readouterr().err


def test_a_command_line_imports_only_its_command_s_module() -> None:
    """``telecath sim ...`` builds its parser without the web servers' modules (FastAPI, uvicorn, viser)."""
    code = (
        "import json, sys\n"
        "from app.cli import build_parser\n"
        "args = build_parser(['-v', 'sim', 'record', '--out', 'x']).parse_args(['-v', 'sim', 'record', '--out', 'x'])\n"
        "loaded = [m for m in ('fastapi', 'uvicorn', 'viser', 'app.demo', 'app.stereo.cli') if m in sys.modules]\n"
        "print(json.dumps({'command': args.command, 'out': args.out, 'loaded': loaded}))\n"
    )
    result = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert result == {"command": "sim", "out": "x", "loaded": []}
