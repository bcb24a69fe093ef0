"""`telecath demo --broker` as a user runs it: a nats-server, the surgery site and two operation sites start,
each site's instructor link is printed with its label, both pages load, milan holds the rig and lyon does not,
and one Ctrl-C stops everything."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest


@pytest.mark.slow
def test_demo_broker_prints_both_labelled_instructor_links(tmo: Callable[[float], float], tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("TELECATH_LINK_TOKEN", "TELECATH_INSTRUCTOR_KEY")}
    argv = [
        sys.executable,
        "-m",
        "app.cli",
        "demo",
        "--broker",
        "--surgery-port",
        "0",
        "--operation-port",
        "0",
        "--source",
        "simple",
        "--no-3d",
        "--db",
        str(tmp_path / "demo.sqlite"),
        "--broker-data",
        str(tmp_path / "broker"),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + tmo(60)
        while not any(line.startswith("lyon instructor: ") for line in lines):
            if time.monotonic() >= deadline or proc.poll() is not None:  # a wait that gave up, not a timing
                pytest.fail("".join(lines))
            lines.append(proc.stdout.readline())
        text = "".join(lines)
        links = dict(re.findall(r"^(milan|lyon) instructor: (http://127\.0\.0\.1:\d+/)#join=\S+", text, re.M))
        keys = dict(re.findall(r"^  (milan|lyon) instructor key: (\S+)", text, re.M))
        assert set(links) == {"milan", "lyon"} and set(keys) == {"milan", "lyon"}, text
        assert links["milan"] != links["lyon"]
        for name in ("milan", "lyon"):
            assert "<canvas" in httpx.get(links[name], timeout=tmo(5)).text

        def lease(name: str) -> dict[str, object]:
            r = httpx.get(links[name] + "api/broker", headers={"Authorization": f"Bearer {keys[name]}"}, timeout=tmo(5))
            assert r.status_code == 200, r.text
            return r.json()  # type: ignore[no-any-return]

        deadline = time.monotonic() + tmo(30)
        while lease("milan")["held_here"] is not True:
            if time.monotonic() >= deadline:  # a wait that gave up, not a timing
                pytest.fail(lease("milan"))
            time.sleep(0.05)
        assert lease("lyon")["holder"] == "milan" and lease("lyon")["held_here"] is False
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(tmo(30))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
    assert proc.returncode == 0


def test_telecath_broker_prints_its_url_and_credentials_and_stops_on_ctrl_c(
    tmo: Callable[[float], float], tmp_path: Path
) -> None:
    argv = [sys.executable, "-m", "app.cli", "broker", "--port", "0", "--data", str(tmp_path / "b")]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        first, second = proc.stdout.readline(), proc.stdout.readline()
        assert re.match(r"telecath broker \(nats-server\) on nats://127\.0\.0\.1:\d+$", first.strip()), first
        assert str(tmp_path / "b" / "credentials") in second
        for role in ("surgery", "operation", "viewer"):
            path = tmp_path / "b" / "credentials" / f"{role}.json"
            assert path.stat().st_mode & 0o077 == 0, f"{path} is readable by others"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(tmo(30))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


def _servers_for(data: Path) -> list[int]:
    """Pids of live nats-server processes started with a config under ``data``."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if cmd and cmd[0].endswith(b"nats-server") and any(str(data).encode() in a for a in cmd):
                pids.append(int(d.name))
    return pids


def test_ctrl_c_stops_nats_server_too_when_started_with_sigint_ignored(
    tmo: Callable[[float], float], tmp_path: Path
) -> None:
    """``telecath broker`` started the way a CI job or ``cmd &`` starts it, with SIGINT ignored (inherited through
    exec), still stops on Ctrl-C, and takes its nats-server with it (two CI runs waited 56-64 s here: Python keeps
    an inherited SIG_IGN, so no KeyboardInterrupt came)."""
    data = tmp_path / "b"
    argv = [sys.executable, "-m", "app.cli", "broker", "--port", "0", "--data", str(data)]
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith("telecath broker (nats-server) on nats://")
        assert _servers_for(data), "nats-server is not running although the URL was printed"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(tmo(30)) == 0
        assert _servers_for(data) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
