"""bench/observer.py, the browser stand-in bench/load.py and bench/broker.py share: it reads a relayed frame's
stamps where the operation site put them, and takes only relayed telemetry frames."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from app.protocol.image_frame import KIND_IMAGE
from app.protocol.telemetry import Relay, Telemetry, append_relay, encode_telemetry

ROOT = Path(__file__).resolve().parents[1]


def _observer() -> ModuleType:
    """bench/observer.py, loaded from its file (bench/ is not put on sys.path: its names would shadow others)."""
    key = "_bench_observer"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "bench" / "observer.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


def _frame(force_n: float | None = None) -> bytes:
    """Frame 7: captured at 1 us, processed at 2 us, sent at 3 us."""
    return encode_telemetry(Telemetry(7, 1_000, 2_000, 3_000, (1.0, 2.0), 0.0, False, force_n=force_n))


def test_relay_times_reads_the_head_and_the_relay_section() -> None:
    raw = append_relay(
        _frame(force_n=0.5), Relay(t_received_ns=4_000, t_relayed_ns=5_000, offset_ns=9, offset_error_ns=1)
    )
    s = _observer().relay_times(raw)
    assert s == (7, 1_000, 3_000, 4_000, 5_000)
    assert (s.frame_id, s.t_sent_ns, s.t_relayed_ns) == (7, 3_000, 5_000)


def test_relay_times_takes_only_relayed_telemetry() -> None:
    obs = _observer()
    assert obs.relay_times(_frame()) is None  # not relayed: no RELAY section last
    assert obs.relay_times(_frame(force_n=0.5)) is None  # another section last
    relayed = bytearray(append_relay(_frame(), Relay(4_000, 5_000, 0, -1)))
    relayed[1] = KIND_IMAGE
    assert obs.relay_times(bytes(relayed)) is None  # not a telemetry frame
    assert obs.relay_times(b"\x01\x01") is None  # truncated
