"""``telecath demo``: both sites on loopback, linked, with the chart page ready to open.

The surgery site starts first (its port may be 0 = any free one), then the operation site linked to it.
By default the surgery site runs as a child process (``telecath surgery-site``), as it would on its own machine:
its capture thread (rendering, tracking, stereo) then never competes for this process's interpreter lock or
event loop with the operation site's relay, 3D view and recorder. ``--one-process`` runs both uvicorn servers
in this process's loop instead. Ctrl-C (or SIGTERM) stops the operation site, then the surgery site, each
cleanly through its lifespan. Defaults: surgery 8700, operation 8800 on 127.0.0.1; the link token is
``TELECATH_LINK_TOKEN`` or, if unset, a fresh random one (handed to the child, so nobody has to type it); the
instructor key (``/api/sessions``, the dashboard) is ``TELECATH_INSTRUCTOR_KEY`` or, if unset, a fresh random one
that the demo prints, as ``telecath operation-site`` does (docs/configuration.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from app.errors import ConfigError
from app.operation_site.assemble import add_operation_arguments, build_operation_app
from app.operation_site.settings import DEFAULT_OPERATION_PORT, OperationSettings
from app.serving import QuietServer, bound_port, make_config
from app.sessions.registry import cli_safe_token
from app.surgery_site.cli import add_surgery_arguments, settings_from_args
from app.surgery_site.server import create_app as create_surgery_app
from app.surgery_site.settings import DEFAULT_SURGERY_PORT
from app.surgery_site.world import make_reconstructor, make_tracker, make_world

__all__ = ["DemoUrls", "ready_lines", "register", "run_demo"]


@dataclass(frozen=True, slots=True)
class DemoUrls:
    """``page`` opens the chart (with an instructor invitation when the site has sessions);
    ``invitations`` maps a role to its page URL (empty without sessions); ``instructor_key`` is the key that
    creates sessions (``/api/sessions``) and ``key_from_env`` whether it came from ``TELECATH_INSTRUCTOR_KEY``."""

    page: str
    surgery: str
    operation: str
    invitations: dict[str, str] = field(default_factory=dict)
    instructor_key: str = ""
    key_from_env: bool = False
    token_from_env: bool = False


def ready_lines(urls: DemoUrls) -> list[str]:
    """What the demo prints once both sites listen; the instructor's link comes last, labelled ``instructor:``."""
    lines = [f"telecath demo: surgery site {urls.surgery}, operation site {urls.operation}"]
    for role, url in urls.invitations.items():
        if role != "instructor":
            label = f"{role} invitation" if role in ("trainee", "observer") else role
            lines.append(f"  {label}: {url}")
    if urls.token_from_env:
        lines.append("  link token (surgery site): the one in TELECATH_LINK_TOKEN")
    else:
        lines.append(
            "  link token (surgery site): random, not shown; export TELECATH_LINK_TOKEN before the demo to connect "
            "your own client to it (docs/protocol.md)"
        )
    if urls.key_from_env:
        lines.append("  instructor key: the one in TELECATH_INSTRUCTOR_KEY (for /api/sessions and telecath sessions)")
    elif urls.instructor_key:
        # Shown once on the terminal of whoever started the demo; never logged.
        lines.append(
            f"  instructor key (TELECATH_INSTRUCTOR_KEY): {urls.instructor_key} "
            "(for /api/sessions and telecath sessions)"
        )
    lines.append(f"instructor: {urls.page}")
    lines.append(
        "  open the instructor link, press Arm (the manipulator starts disarmed); arrow keys drive, Space stops, "
        "Esc = emergency stop; Ctrl-C quits"
    )
    return lines


def _invitations(site: object, base: str) -> dict[str, str]:
    """Create the demo's training session when the operation site has sessions (docs/sessions.md)."""
    sessions = getattr(site, "sessions", None)
    if sessions is None:
        return {}
    _, links = sessions.create("demo", time.monotonic_ns())
    return {role: base + "#join=" + link.split("#join=", 1)[1] for role, link in links.items()}


async def _start(server: QuietServer, what: str) -> asyncio.Task[None]:
    task = asyncio.get_running_loop().create_task(server.serve(), name=f"serve-{what}")
    while not server.started:
        if task.done():
            exc = task.exception()
            raise ConfigError(
                f"the {what} site could not start on {server.config.host}:{server.config.port} "
                f"({exc or 'address in use?'}); choose another port"
            )
        await asyncio.sleep(0.01)
    return task


def _surgery_argv(args: argparse.Namespace, port: int) -> list[str]:
    """``telecath surgery-site`` flags equal to the demo's surgery flags (only those the user gave)."""
    probe = argparse.ArgumentParser(add_help=False)
    add_surgery_arguments(probe, prefix="surgery-")
    argv = [sys.executable, "-m", "app.cli", "surgery-site", "--host", args.host, "--port", str(port)]
    for action in probe._actions:
        value = getattr(args, action.dest, None)
        if value is None or not action.option_strings:
            continue
        flag = action.option_strings[0]
        if isinstance(action, argparse.BooleanOptionalAction):
            argv.append(flag if value else "--no-" + flag.removeprefix("--"))
        else:
            argv += [flag, str(value)]
    return argv


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to send SIGTERM when the demo dies, even by SIGKILL, so no orphan
    surgery site keeps driving the manipulator or holding the port (prctl PR_SET_PDEATHSIG; a no-op elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


async def _start_surgery_process(
    args: argparse.Namespace, token: str, extra: list[str] | None = None
) -> tuple[subprocess.Popen[bytes], int]:
    """Start the surgery site as a child and return once it accepts connections (or raise ConfigError).
    ``extra`` flags go to ``telecath surgery-site`` as they are (the broker demo's ``--broker ...``)."""
    port = args.surgery_port or _free_port(args.host)
    env = {**os.environ, "TELECATH_LINK_TOKEN": token}
    # Its own session: a terminal Ctrl-C reaches only this process, which then stops the child once, cleanly.
    proc = subprocess.Popen(
        _surgery_argv(args, port) + list(extra or ()), env=env, start_new_session=True, preexec_fn=_die_with_parent
    )
    deadline = time.monotonic() + 60
    while True:
        if proc.poll() is not None:
            raise ConfigError(f"the surgery site exited with status {proc.returncode} (see its messages above)")
        try:
            _, writer = await asyncio.open_connection(args.host, port)
            writer.close()
            return proc, port
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                raise ConfigError(f"the surgery site did not listen on {args.host}:{port} within 60 s") from None
            await asyncio.sleep(0.05)


async def _stop_process(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # uvicorn's clean shutdown: the lifespan stops the capture thread
        try:
            await asyncio.to_thread(proc.wait, 15)
        except subprocess.TimeoutExpired:
            proc.kill()
            await asyncio.to_thread(proc.wait)


async def run_demo(args: argparse.Namespace, stop: asyncio.Event, on_ready: Callable[[DemoUrls], None]) -> None:
    """Run both sites until ``stop`` is set. ``on_ready`` gets the URLs once both listen."""
    token = os.environ.get("TELECATH_LINK_TOKEN") or cli_safe_token(24)
    child: subprocess.Popen[bytes] | None = None
    s_server: QuietServer | None = None
    s_task: asyncio.Task[None] | None = None
    if getattr(args, "one_process", False):
        s_settings = settings_from_args(args, host=args.host, port=args.surgery_port, link_token=token)
        world = make_world(s_settings)
        s_app = create_surgery_app(
            s_settings, world, make_tracker(s_settings, world), make_reconstructor(s_settings, world)
        )
        s_server = QuietServer(make_config(s_app, args.host, args.surgery_port))
        s_task = await _start(s_server, "surgery")
        s_port = bound_port(s_server)
    else:
        child, s_port = await _start_surgery_process(args, token)
    try:
        surgery_url = f"ws://{args.host}:{s_port}"
        key = os.environ.get("TELECATH_INSTRUCTOR_KEY", "")
        o_settings = OperationSettings(
            link_token=token,
            surgery_url=surgery_url,
            host=args.host,
            port=args.operation_port,
            db_path=Path(args.db) if args.db else None,
            instructor_key=key,
        )
        o_app = build_operation_app(o_settings, args)
        o_server = QuietServer(make_config(o_app, args.host, args.operation_port))
        o_task = await _start(o_server, "operation")
        try:
            port = bound_port(o_server)
            base = f"http://{args.host}:{port}/"
            invitations = _invitations(o_app.state.site, base)
            views = o_app.state.site.views()
            if "instructor" in invitations:
                invitations["dashboard"] = base + "dashboard#join=" + invitations["instructor"].split("#join=")[1]
            if "scene" in views:  # through this origin, admitted with the page's invitation (a ticket)
                invitations["3D view"] = f"beside the chart on each invitation's page ({base}3d/ in a tab once joined)"
            on_ready(
                DemoUrls(
                    page=invitations.get("instructor", base),
                    surgery=surgery_url,
                    operation=f"ws://{args.host}:{port}/ws",
                    invitations=invitations,
                    instructor_key=o_app.state.site.instructor_key,
                    key_from_env=bool(key),
                    token_from_env=bool(os.environ.get("TELECATH_LINK_TOKEN")),
                )
            )
            await stop.wait()
        finally:
            o_server.should_exit = True
            await o_task
    finally:
        if child is not None:
            await _stop_process(child)
        if s_server is not None and s_task is not None:
            s_server.should_exit = True
            await s_task


BROKER_RIG = "demo"
BROKER_SITES = ("milan", "lyon")


async def run_broker_demo(args: argparse.Namespace, stop: asyncio.Event, on_ready: Callable[[list[str]], None]) -> None:
    """``telecath demo --broker``: a nats-server, one surgery site and two operation sites sharing its rig.

    The broker (``telecath broker``'s server, data in ``--broker-data``) starts first on a free loopback port, then
    the surgery site as a child process publishing rig ``demo``, then two operation sites in this process: ``milan``
    on ``--operation-port`` (default 8800) and ``lyon`` on the next port (8801), each with its own session and
    recording. milan takes the rig first (the control lease); its instructor hands it to lyon with
    ``POST /api/broker/offer {"to": "lyon"}`` and lyon's accepts with ``POST /api/broker/accept``
    (docs/scaling.md). Each site's instructor link is printed with its label.

    Run the broker, the surgery site and both operation sites until ``stop`` is set; ``on_ready`` gets the
    lines to print (each site's labelled instructor link among them)."""
    from app.broker.config import BrokerConfig  # broker mode only: the NATS client loads with it
    from app.broker.credentials import BrokerCredentials
    from app.broker.server import BrokerServer

    token = os.environ.get("TELECATH_LINK_TOKEN") or cli_safe_token(24)
    data = Path(args.broker_data)
    broker = await asyncio.to_thread(BrokerServer(data, host=args.host, port=0).start)
    child = None
    servers: list[tuple[QuietServer, asyncio.Task[None]]] = []
    try:
        extra = [
            "--broker",
            broker.url,
            "--rig",
            BROKER_RIG,
            "--broker-credentials",
            str(broker.credentials("surgery")),
        ]
        child, s_port = await _start_surgery_process(args, token, extra)
        creds = BrokerCredentials.read(broker.credentials("operation"))
        key = os.environ.get("TELECATH_INSTRUCTOR_KEY", "")
        site_args = dataclasses.replace(args) if dataclasses.is_dataclass(args) else argparse.Namespace(**vars(args))
        site_args.impair = "off"  # the impairment proxy sits on a direct link; through the broker there is none
        lines = [
            f"telecath demo --broker: nats-server {broker.url}, surgery site ws://{args.host}:{s_port} "
            f"(rig {BROKER_RIG}), credentials in {broker.credentials_dir}"
        ]
        links: list[str] = []
        for i, name in enumerate(BROKER_SITES):
            port = args.operation_port + i if args.operation_port else 0
            db = Path(args.db).with_name(f"{Path(args.db).stem}-{name}.sqlite") if args.db else None
            settings = OperationSettings(link_token=token, host=args.host, port=port, db_path=db, instructor_key=key)
            cfg = BrokerConfig(broker.url, BROKER_RIG, creds, site=name, take_lease=(i == 0))
            app = build_operation_app(settings, site_args, broker=cfg)
            server = QuietServer(make_config(app, args.host, port))
            servers.append((server, await _start(server, f"operation ({name})")))
            base = f"http://{args.host}:{bound_port(server)}/"
            inv = _invitations(app.state.site, base)
            lines.append(f"  {name}: operation site {base} (site {name} on rig {BROKER_RIG})")
            if not key:
                lines.append(f"  {name} instructor key: {app.state.site.instructor_key}")
            links.append(f"{name} instructor: {inv.get('instructor', base)}")
        lines += links
        lines.append(
            "  milan holds the rig first; hand it over: curl -X POST -H 'Authorization: Bearer <milan key>' "
            "-H 'Content-Type: application/json' -d '{\"to\":\"lyon\"}' http://HOST:8800/api/broker/offer, then "
            "lyon: curl -X POST -H 'Authorization: Bearer <lyon key>' http://HOST:8801/api/broker/accept; "
            "Ctrl-C quits"
        )
        on_ready(lines)
        await stop.wait()
    finally:
        for server, task in reversed(servers):
            server.should_exit = True
            await task
        if child is not None:
            await _stop_process(child)
        await asyncio.to_thread(broker.stop)


def _run(args: argparse.Namespace) -> int:
    def ready(urls: DemoUrls) -> None:
        print("\n".join(ready_lines(urls)), flush=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        if getattr(args, "broker", False):  # two operation sites sharing one rig through NATS (run_broker_demo above)
            await run_broker_demo(args, stop, lambda lines: print("\n".join(lines), flush=True))
            return
        await run_demo(args, stop, ready)

    asyncio.run(main())
    print("telecath demo: stopped", flush=True)
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``demo`` to ``telecath``."""
    p = sub.add_parser(
        "demo",
        help="run both sites on loopback and print the page URL",
        description="Start the surgery and the operation site on loopback, linked, and print the URL to open.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address both sites bind (default 127.0.0.1)")
    p.add_argument("--surgery-port", type=int, default=DEFAULT_SURGERY_PORT, help="default 8700; 0 = any free")
    p.add_argument("--operation-port", type=int, default=DEFAULT_OPERATION_PORT, help="default 8800; 0 = any free")
    p.add_argument(
        "--one-process",
        action="store_true",
        help="run the surgery site in this process too (default: a child process, as on its own machine)",
    )
    p.add_argument(
        "--db", default="recordings/demo.sqlite", help="record the session here (default recordings/demo.sqlite)"
    )
    p.add_argument(
        "--broker",
        action="store_true",
        help="broker mode: a nats-server, the surgery site and two operation sites (ports 8800, 8801) on one rig "
        "(default: off, the direct link)",
    )
    p.add_argument(
        "--broker-data",
        default="recordings/broker",
        help="the broker's data folder (with --broker; default recordings/broker)",
    )
    add_surgery_arguments(p, prefix="surgery-")
    add_operation_arguments(p, wiimote_default="simulated", impair_default="transparent")
    p.set_defaults(func=_run)
