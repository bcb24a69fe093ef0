"""The layers, as rules over every module's imports (read with ``ast``, nothing is imported).

Each module of ``app`` lives in one room (``ROOMS``: the longest matching name wins). A *core* is pure: it
imports no server, socket, database or GUI library (``FORBIDDEN``), starts no socket server
(``SERVER_CALLS``) and imports only cores. An *adapter* (the two sites and the adapter packages) may import
anything but must not make a circle. ``EXTRA`` adds rules between cores (the scene's cores run without the
simulator). Counted: every import the interpreter runs, at module level or inside a function; not the ones
under ``if TYPE_CHECKING:``, which only the type checker reads. No circle of imports between modules, nor
between rooms (an import that runs back up the layers closes one). README.md, "Architecture", lists the rooms.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CORE, ADAPTER = "core", "adapter"

#: Every room of app and what it is. A new module or package fails the test until it is listed here.
ROOMS: dict[str, str] = {
    # cores: pure, no I/O but files
    "app.errors": CORE,
    "app.interfaces": CORE,  # the surgery site's ports: frame sources, trackers, manipulators, worlds
    "app.ports": CORE,  # the operation site's component port, the session recorder port
    "app.link_token": CORE,
    "app.fanout": CORE,
    "app.jit": CORE,
    "app.speed_ramp": CORE,
    "app.command_timeout": CORE,
    "app.log_hygiene": CORE,
    "app.protocol": CORE,
    "app.safety": CORE,
    "app.net": CORE,
    "app.igtl": CORE,
    "app.sessions": CORE,
    "app.scene": CORE,
    "app.vision": CORE,
    "app.stereo": CORE,
    "app.sim": CORE,
    "app.wiimote": CORE,
    # adapters: servers, sockets, SQLite, viser, and the entry points that wire them
    "app": ADAPTER,  # app/__init__.py (the version)
    "app.cli": ADAPTER,
    "app.demo": ADAPTER,
    "app.inbound": ADAPTER,
    "app.serving": ADAPTER,
    "app.surgery_site": ADAPTER,
    "app.operation_site": ADAPTER,
    "app.netlab": ADAPTER,
    "app.igtl_server": ADAPTER,
    "app.recording": ADAPTER,
    "app.viewer": ADAPTER,
    "app.broker": ADAPTER,  # broker mode: NATS client, nats-server, FastAPI routes ...
    "app.broker.lease": CORE,  # ... around pure rules: the control lease, subject names, permissions
    "app.broker.subjects": CORE,
    "app.broker.permissions": CORE,
}

#: Libraries no core may import (the top-level name, or a dotted module and everything under it).
FORBIDDEN = ("fastapi", "starlette", "uvicorn", "websockets", "viser", "sqlite3", "socket", "socketserver",
             "http.server", "httpx", "nats")  # fmt: skip
#: Calls that open a listening socket (``asyncio.start_server``, ``loop.create_server`` ...).
SERVER_CALLS = ("start_server", "start_unix_server", "create_server", "create_unix_server")
#: Rooms a core room must not import although both are cores.
EXTRA: dict[str, tuple[str, ...]] = {"app.scene": ("app.sim",)}


@dataclass(frozen=True, slots=True)
class Import:
    module: str  # the importing module
    target: str  # what it imports (a module of app, or a library)
    line: int


def modules(root: Path) -> dict[str, Path]:
    """Every module of the ``app`` package under ``root``, by dotted name."""
    out = {}
    for p in sorted((root / "app").rglob("*.py")):
        parts = list(p.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = p
    return out


def _type_checking_only(tree: ast.Module) -> set[int]:
    """ids of the import nodes inside ``if TYPE_CHECKING:`` blocks."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    skip.update(id(n) for n in ast.walk(sub))
    return skip


def imports(name: str, path: Path, known: dict[str, Path]) -> Iterator[Import]:
    """The imports ``name`` runs; ``from a.b import c`` is an import of ``a.b.c`` when that is a module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    skip = _type_checking_only(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(name, alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                yield Import(name, sub if sub in known else mod, node.lineno)


def server_calls(path: Path) -> Iterator[tuple[str, int]]:
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in SERVER_CALLS:
            yield node.func.attr, node.lineno


def room_of(module: str, rooms: dict[str, str]) -> str | None:
    """The longest room name that is ``module`` or a package above it (``app`` itself is only ``app``)."""
    if module == "app":
        return "app" if "app" in rooms else None
    parts = module.split(".")
    for n in range(len(parts), 1, -1):
        if ".".join(parts[:n]) in rooms:
            return ".".join(parts[:n])
    return None


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of ``graph`` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state and (found := visit(m)) is not None:
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)) is not None:
            return found
    return None


def violations(root: Path, rooms: dict[str, str] = ROOMS) -> list[str]:
    """What breaks the rules under ``root``, one line each (empty: all kept)."""
    known = modules(root)
    out: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in known}
    rooms_graph: dict[str, set[str]] = {}
    for name, path in known.items():
        room = room_of(name, rooms)
        if room is None:
            out.append(f"{name}: in no room; add it to ROOMS in tests/test_layers.py (core or adapter)")
            continue
        core = rooms[room] == CORE
        where = f"{path.relative_to(root)}"
        for imp in imports(name, path, known):
            if imp.target == "app" or imp.target.startswith("app."):
                target = imp.target if imp.target in known else room_of(imp.target, rooms) or imp.target
                if target in known and target != name:
                    graph[name].add(target)
                other = room_of(target, rooms)
                if other is None or other == room:
                    continue
                rooms_graph.setdefault(room, set()).add(other)
                if core and rooms[other] != CORE:
                    out.append(f"{where}:{imp.line}: core {room} imports {imp.target}, in the adapter {other}")
                if other in EXTRA.get(room, ()):
                    out.append(f"{where}:{imp.line}: {room} must not import {other} ({imp.target})")
            elif core and any(imp.target == f or imp.target.startswith(f + ".") for f in FORBIDDEN):
                out.append(f"{where}:{imp.line}: core {room} imports {imp.target}")
        if core:
            out.extend(f"{where}:{line}: core {room} opens a server ({call})" for call, line in server_calls(path))
    out = list(dict.fromkeys(out))  # ``from fastapi import A, B`` is one leak
    if (circle := _circle(graph)) is not None:
        out.append("import circle between modules: " + " -> ".join(circle))
    if (circle := _circle(rooms_graph)) is not None:
        out.append("import circle between rooms (an import runs back up the layers): " + " -> ".join(circle))
    return out


def test_the_layers_hold() -> None:
    """Cores import no server, socket, database or GUI library and no adapter; no circles; every module has
    a room."""
    found = violations(ROOT)
    assert not found, "\n".join(found)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")


def test_the_rules_catch_each_kind_of_leak(tmp_path: Path) -> None:
    """The checker itself: a core importing a web framework, a core importing an adapter, a core opening a
    server, a scene core importing the simulator, a module in no room and two circles are each reported; a
    ``TYPE_CHECKING`` import and a library an adapter uses are not."""
    _write(
        tmp_path,
        {
            "app/__init__.py": "",
            "app/errors.py": "",
            "app/net/__init__.py": "",
            "app/net/clock.py": "import fastapi\nfrom app.surgery_site import server\n",
            "app/net/loop.py": "import asyncio\n\nasync def f():\n    await asyncio.start_server(None)\n",
            "app/scene/__init__.py": "",
            "app/scene/frames.py": "from app.sim.phantom import X\n",
            "app/sim/__init__.py": "",
            "app/sim/phantom.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import viser\n",
            "app/surgery_site/__init__.py": "",
            "app/surgery_site/server.py": "import fastapi\nfrom app.surgery_site import world\n",
            "app/surgery_site/world.py": "def f():\n    from app.surgery_site.server import X\n",
            "app/stray.py": "",
        },
    )
    rooms = {k: v for k, v in ROOMS.items() if k != "app.stray"}
    found = "\n".join(violations(tmp_path, rooms))
    assert "app/net/clock.py:1: core app.net imports fastapi" in found
    assert "app/net/clock.py:2: core app.net imports app.surgery_site.server, in the adapter app.surgery_site" in found
    assert "app/net/loop.py:4: core app.net opens a server (start_server)" in found
    assert "app/scene/frames.py:1: app.scene must not import app.sim" in found
    assert "app.stray: in no room" in found
    assert "between modules: app.surgery_site.server -> app.surgery_site.world -> app.surgery_site.server" in found
    assert "between rooms" not in found  # net -> surgery_site only: no room circle here
    assert "viser" not in found and "surgery_site/server.py:1" not in found
    _write(tmp_path, {"app/surgery_site/world.py": "from app.net import clock\n"})
    assert "between rooms (an import runs back up the layers): app.net -> app.surgery_site -> app.net" in "\n".join(
        violations(tmp_path, rooms)
    )


def test_mypy_checks_every_core() -> None:
    """``[tool.mypy] files`` in pyproject.toml (strict; scripts/test runs it) names every core room."""
    import tomllib

    files = set(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["mypy"]["files"])
    cores = [r for r, kind in ROOMS.items() if kind == CORE]
    paths = {r: r.replace(".", "/") + ("" if (ROOT / r.replace(".", "/")).is_dir() else ".py") for r in cores}
    missing = sorted(p for p in paths.values() if p not in files)
    assert not missing, f"add {missing} to [tool.mypy] files in pyproject.toml"


def test_readme_lists_every_room() -> None:
    """README.md's room tables name every room of ROOMS (a package as ``app/x/``, a module as ``app/x.py``)."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Architecture") : readme.index("## Command reference")]
    missing = []
    for room in ROOMS:
        path = room.replace(".", "/")
        name = "app/__init__.py" if room == "app" else path + ("/" if (ROOT / path).is_dir() else ".py")
        if f"`{name}`" not in section:
            missing.append(name)
    assert not missing, f"README.md, Architecture: add {missing} to the room tables"
