"""`telecath demo` as a user runs it: both sites start on loopback, the printed URL serves the page, the
instructor's dashboard can switch link presets (the demo puts a transparent impairment link between the
sites), and one Ctrl-C (SIGINT) stops both cleanly."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest

from app.demo import DemoUrls, ready_lines


def test_ready_lines_label_the_instructor_link_and_print_a_random_key() -> None:
    urls = DemoUrls(
        page="http://127.0.0.1:8800/#join=INSTR",
        surgery="ws://127.0.0.1:8700",
        operation="ws://127.0.0.1:8800/ws",
        invitations={"trainee": "http://127.0.0.1:8800/#join=T", "instructor": "http://127.0.0.1:8800/#join=INSTR"},
        instructor_key="k" * 32,
    )
    lines = ready_lines(urls)
    assert "instructor: http://127.0.0.1:8800/#join=INSTR" in lines
    assert not any(line.startswith("open ") for line in lines)
    assert "  trainee invitation: http://127.0.0.1:8800/#join=T" in lines
    assert any(f"instructor key (TELECATH_INSTRUCTOR_KEY): {'k' * 32}" in line for line in lines)
    from_env = ready_lines(DemoUrls("p", "s", "o", instructor_key="k" * 32, key_from_env=True))
    assert not any("k" * 32 in line for line in from_env)  # a key the user set is not echoed
    assert any("TELECATH_INSTRUCTOR_KEY" in line for line in from_env)
    assert any("link token (surgery site): random, not shown; export TELECATH_LINK_TOKEN" in ln for ln in lines)


@pytest.mark.slow  # both sites in a subprocess
def test_demo_prints_url_serves_page_and_stops_on_ctrl_c(tmo: Callable[[float], float], tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "TELECATH_LINK_TOKEN"}  # the demo makes its own
    env["TELECATH_INSTRUCTOR_KEY"] = key = "demo-instructor-key-0123456789"  # honoured, as docs/configuration.md says
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "demo",
            "--surgery-port",
            "0",
            "--operation-port",
            "0",
            "--source",
            "simple",
            "--db",
            str(tmp_path / "demo.sqlite"),
        ],  # its own recording: earlier demos' sessions are restored from one
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + tmo(30)
        while not any(line.startswith("instructor: ") for line in lines):
            if time.monotonic() >= deadline or proc.poll() is not None:
                pytest.fail("".join(lines))
            lines.append(proc.stdout.readline())
        text = "".join(lines)
        page = re.search(r"^instructor: (http://127\.0\.0\.1:\d+/\S*#join=\S+)", text, re.M)
        surgery = re.search(r"surgery site ws://(127\.0\.0\.1:\d+)", text)
        assert page and surgery, text
        base = page.group(1).split("#", 1)[0]
        r = httpx.get(base, timeout=tmo(5))
        assert r.status_code == 200 and "<canvas" in r.text
        assert httpx.get(f"http://{surgery.group(1)}/healthz", timeout=tmo(5)).json()["ok"] is True
        sessions = httpx.get(base + "api/sessions", headers={"Authorization": f"Bearer {key}"}, timeout=tmo(5))
        assert sessions.status_code == 200 and [s["name"] for s in sessions.json()] == ["demo"], sessions.text
        assert key not in text and "TELECATH_INSTRUCTOR_KEY" in text
        dash = re.search(r"dashboard: (http://\S+)#join=(\S+)", text)
        assert dash, text
        auth = {"Authorization": f"Bearer {dash.group(2)}"}
        link = httpx.get(base + "api/link", headers=auth, timeout=tmo(5)).json()
        assert link["available"] is True and link["settings"]["name"] == "transparent", link
        r = httpx.post(base + "api/link", json={"preset": "china-japan"}, headers=auth, timeout=tmo(5))
        assert r.status_code == 200, r.text
        assert httpx.get(base + "api/link", headers=auth, timeout=tmo(5)).json()["settings"]["name"] == "china-japan"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=tmo(15))
        assert proc.returncode == 0, out
        assert "telecath demo: stopped" in out
        assert "Traceback" not in out, out
        host, port = surgery.group(1).split(":")
        with socket.socket() as probe:  # the surgery site (a child process by default) is gone too
            assert probe.connect_ex((host, int(port))) != 0, "the surgery site still listens after Ctrl-C"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()  # also when the test failed before communicate(): no ResourceWarning later
