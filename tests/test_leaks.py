"""The leak checks of tests/leaks.py find what a test leaked (the autouse ``no_leaks`` fixture relies on them),
also after an earlier collection froze the heap."""

from __future__ import annotations

import gc
import socket
import threading

from tests import leaks


class _Holder:
    pass


def _leak_a_socket_in_a_cycle() -> None:
    h = _Holder()
    h.sock = socket.socket()  # type: ignore[attr-defined]
    h.me = h  # type: ignore[attr-defined]  # a cycle: only the collector frees it


def test_an_unclosed_socket_in_a_cycle_is_found_after_a_freeze() -> None:
    assert leaks.collect_leaks() == []  # everything so far collected, then frozen
    gc.disable()  # the automatic collector must not get to it first (it would report to pytest, not to us)
    try:
        _leak_a_socket_in_a_cycle()
        found = leaks.collect_leaks()
    finally:
        gc.enable()
    assert len(found) == 1 and "unclosed" in found[0] and "socket" in found[0], found
    assert leaks.collect_leaks() == []  # reported once


def test_a_thread_still_running_is_named_and_one_that_ended_is_not() -> None:
    before = set(threading.enumerate())
    release = threading.Event()
    t = threading.Thread(target=release.wait, name="left-running", daemon=True)
    t.start()
    try:
        assert leaks.new_threads_alive(before, grace_s=0.05) == ["thread 'left-running' (daemon=True)"]
        assert leaks.new_threads_alive(before, grace_s=0.05, ignore=frozenset({"left-running"})) == []
    finally:
        release.set()
        t.join()
    assert leaks.new_threads_alive(before, grace_s=0.05) == []
