"""Write an :class:`~app.sessions.mcap_export.McapExport` to an MCAP file (the adapter; the mapping is pure).

``mcap`` + ``mcap-protobuf-support`` do the format: chunked, LZ4-compressed (Foxglove reads LZ4 and zstd; the
lock has LZ4), with a summary and index so Foxglove can seek, each channel's protobuf schema embedded as a
``FileDescriptorSet``. The file is written to ``<path>.partial`` and renamed when complete, so a crash never
leaves a truncated ``.mcap`` behind (SQLite stays the store; the export can always be redone).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from mcap.writer import CompressionType
from mcap_protobuf.writer import Writer

from app.errors import ConfigError
from app.sessions.mcap_export import McapExport

__all__ = ["PROFILE", "write_mcap"]

PROFILE = ""  # protobuf channels with no ROS profile, as Foxglove's own protobuf examples write them


def write_mcap(export: McapExport, path: str | Path) -> Path:
    """Write ``export`` to ``path`` atomically; returns the path. Raises :class:`ConfigError` when the file
    cannot be written (no such directory, no permission, disk full)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".partial")
    try:
        f = open(tmp, "wb")  # noqa: SIM115 - closed by the with below; opening is what can fail on a bad --out
    except OSError as exc:
        raise ConfigError(f"cannot write {p} ({exc.strerror}); choose another --out") from exc
    try:
        with f:
            w = Writer(f, compression=CompressionType.LZ4, profile=PROFILE)
            seq: dict[str, int] = {}
            for m in export.messages:
                seq[m.topic] = seq.get(m.topic, -1) + 1  # per channel, from 0
                w.write_message(
                    m.topic, m.message, log_time=m.log_time_ns, publish_time=m.publish_time_ns, sequence=seq[m.topic]
                )
            for name, data in export.metadata.items():
                w.add_metadata(name, data)
            w.finish()  # type: ignore[no-untyped-call]
        os.replace(tmp, p)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise ConfigError(f"cannot write {p} ({exc}); choose another --out") from exc
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return p
