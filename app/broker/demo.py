"""``telecath demo --broker``: a nats-server, one surgery site and two operation sites sharing its rig.

The broker (``telecath broker``'s server, data in ``--broker-data``) starts first on a free loopback port, then
the surgery site as a child process publishing rig ``demo``, then two operation sites in this process: ``milan``
on ``--operation-port`` (default 8800) and ``lyon`` on the next port (8801), each with its own session and
recording. milan takes the rig first (the control lease); its instructor hands it to lyon with
``POST /api/broker/offer {"to": "lyon"}`` and lyon's accepts with ``POST /api/broker/accept``
(docs/scaling.md). Each site's instructor link is printed with its label.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

from app.broker.config import BrokerConfig
from app.broker.credentials import BrokerCredentials
from app.broker.server import BrokerServer

__all__ = ["SITES", "run_broker_demo"]

RIG = "demo"
SITES = ("milan", "lyon")


async def run_broker_demo(args: argparse.Namespace, stop: asyncio.Event, on_ready: Callable[[list[str]], None]) -> None:
    """Run the broker, the surgery site and both operation sites until ``stop`` is set; ``on_ready`` gets the
    lines to print (each site's labelled instructor link among them)."""
    from app.demo import _invitations, _start, _start_surgery_process, _stop_process
    from app.operation_site.assemble import build_operation_app
    from app.operation_site.settings import OperationSettings
    from app.serving import QuietServer, bound_port, make_config
    from app.sessions.registry import cli_safe_token

    token = os.environ.get("TELECATH_LINK_TOKEN") or cli_safe_token(24)
    data = Path(args.broker_data)
    broker = await asyncio.to_thread(BrokerServer(data, host=args.host, port=0).start)
    child = None
    servers: list[tuple[QuietServer, asyncio.Task[None]]] = []
    try:
        extra = ["--broker", broker.url, "--rig", RIG, "--broker-credentials", str(broker.credentials("surgery"))]
        child, s_port = await _start_surgery_process(args, token, extra)
        creds = BrokerCredentials.read(broker.credentials("operation"))
        key = os.environ.get("TELECATH_INSTRUCTOR_KEY", "")
        site_args = dataclasses.replace(args) if dataclasses.is_dataclass(args) else argparse.Namespace(**vars(args))
        site_args.impair = "off"  # the impairment proxy sits on a direct link; through the broker there is none
        lines = [
            f"telecath demo --broker: nats-server {broker.url}, surgery site ws://{args.host}:{s_port} "
            f"(rig {RIG}), credentials in {broker.credentials_dir}"
        ]
        links: list[str] = []
        for i, name in enumerate(SITES):
            port = args.operation_port + i if args.operation_port else 0
            db = Path(args.db).with_name(f"{Path(args.db).stem}-{name}.sqlite") if args.db else None
            settings = OperationSettings(link_token=token, host=args.host, port=port, db_path=db, instructor_key=key)
            cfg = BrokerConfig(broker.url, RIG, creds, site=name, take_lease=(i == 0))
            app = build_operation_app(settings, site_args, broker=cfg)
            server = QuietServer(make_config(app, args.host, port))
            servers.append((server, await _start(server, f"operation ({name})")))
            base = f"http://{args.host}:{bound_port(server)}/"
            inv = _invitations(app.state.site, base)
            lines.append(f"  {name}: operation site {base} (site {name} on rig {RIG})")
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
