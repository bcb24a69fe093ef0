"""``telecath experiment transmission``: the paper's China-Japan experiment (III.D, Fig. 12) on the simulator,
and ``telecath link``: run the impairment proxy between the two sites."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from pathlib import Path

from app.net.presets import PRESETS, preset

__all__ = ["register"]


def _experiment(args: argparse.Namespace) -> int:
    from app.netlab.experiment import ExperimentConfig, format_table, run_experiment, write_outputs

    cfg = ExperimentConfig(
        frames=args.frames,
        runs=args.runs,
        link=preset(args.preset),
        quality=args.quality,
        seed=args.seed,
        source=args.source,
    )
    result = run_experiment(cfg, progress=(not args.no_progress and sys.stderr.isatty()) or args.progress)
    print(format_table(result))
    if args.out is not None:
        jpath, ppath = write_outputs(result, Path(args.out))
        print(f"wrote {jpath} and {ppath}")
    return 0


def _link(args: argparse.Namespace) -> int:
    from app.netlab.impairment import ImpairmentProxy

    async def run() -> None:
        async with ImpairmentProxy(
            args.target_host, args.target_port, preset(args.preset), listen_port=args.port
        ) as proxy:
            target = f"{args.target_host}:{args.target_port}"
            print(f"impairment link 127.0.0.1:{proxy.port} -> {target} ({args.preset})", flush=True)
            await asyncio.Event().wait()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(run())
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``experiment transmission`` and ``link`` to ``telecath``."""
    exp = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiments",
        description="Reproduce the seed paper's experiments (today: transmission, paper 000 III.D).",
    )
    exp_sub = exp.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    tx = exp_sub.add_parser(
        "transmission",
        help="images vs coordinates through the impairment link (paper III.D, Fig. 12)",
        description="Send N simulator frames as JPEG images and as coordinates (tracker extraction included) "
        "through the impairment link on loopback, R times; print a table, save JSON and a Fig. 12-like chart.",
    )
    tx.add_argument("--frames", type=int, default=100, help="frames per run (default 100, as the paper)")
    tx.add_argument("--runs", type=int, default=5, help="runs (default 5, as the paper)")
    tx.add_argument("--preset", default="china-japan", help=f"link preset: {', '.join(PRESETS)} (default china-japan)")
    tx.add_argument("--quality", type=int, default=90, help="JPEG quality 1..100 (default 90)")
    tx.add_argument(
        "--source", choices=("sim", "synthetic"), default="sim", help="frames: simulator or synthetic (default sim)"
    )
    tx.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    tx.add_argument(
        "--out", metavar="DIR", help="write transmission.json and transmission.png here (default: print only)"
    )
    tx.add_argument("--progress", action="store_true", help="show the progress bar even when not a terminal")
    tx.add_argument("--no-progress", action="store_true", help="never show the progress bar")
    tx.set_defaults(func=_experiment)

    link = sub.add_parser(
        "link",
        help="run the impairment proxy: point the operation site at it",
        description="Run the impairment link (a TCP proxy with delay, jitter, bandwidth and stalls, docs/delay.md) "
        "in front of a surgery site; point the operation site's --surgery at the port it prints.",
    )
    link.add_argument("target_host", help="surgery site host")
    link.add_argument("target_port", type=int, help="surgery site port")
    link.add_argument("--port", type=int, default=0, help="listen port on 127.0.0.1 (default: any free port)")
    link.add_argument("--preset", default="china-japan", help=f"one of {', '.join(PRESETS)} (default china-japan)")
    link.set_defaults(func=_link)
