"""telecath's own protobuf schemas for the MCAP export: the scalar channels Foxglove has no schema for.

Foxglove's schemas (``foxglove_schemas_protobuf``) cover what Foxglove draws - poses, scene entities, image
annotations, images, logs - but not a plain number over time. Force, manipulator state, commands and delays are
therefore small ``telecath.*`` messages, each with a ``google.protobuf.Timestamp timestamp`` like Foxglove's own;
the Plot and Raw Messages panels read any field of any protobuf channel. The schema (a ``FileDescriptorSet``)
travels inside the MCAP file, so no ``.proto`` is needed to open it.

Built once at import from a ``FileDescriptorProto`` (no protoc step). Pure: no I/O.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import timestamp_pb2 as _timestamp_pb2  # registers google/protobuf/timestamp.proto

__all__ = ["Command", "Delays", "Force", "ManipulatorState"]

_T = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "double": _T.TYPE_DOUBLE,
    "int64": _T.TYPE_INT64,
    "uint32": _T.TYPE_UINT32,
    "bool": _T.TYPE_BOOL,
    "string": _T.TYPE_STRING,
    "timestamp": _T.TYPE_MESSAGE,
}

# message name -> [(field, type)]; field numbers follow the order. Units are in the field names.
_MESSAGES: dict[str, list[tuple[str, str]]] = {
    "Force": [("timestamp", "timestamp"), ("frame_id", "uint32"), ("force_n", "double")],
    "ManipulatorState": [
        ("timestamp", "timestamp"),
        ("frame_id", "uint32"),
        ("depth_mm", "double"),
        ("rotation_deg", "double"),
        ("last_command_seq", "int64"),  # -1: not in the recorded frame
        ("speed_px_s", "double"),
        ("moving", "bool"),
    ],
    "Command": [
        ("timestamp", "timestamp"),
        ("participant", "string"),
        ("kind", "string"),  # "command" or "stop"
        ("insert_mm_s", "double"),
        ("rotate_deg_s", "double"),
        ("seq", "int64"),  # -1: none
        ("accepted", "bool"),
        ("reason", "string"),
    ],
    "Delays": [  # NaN where the recording has no value; stage names as docs/delay.md (app.net.delay_stats)
        ("timestamp", "timestamp"),
        ("frame_id", "uint32"),
        ("capture_to_operation_ms", "double"),  # the recorded feedback delay (capture -> operation site)
        ("track_ms", "double"),  # capture -> 2D tracking done (surgery site)
        ("reconstruct_ms", "double"),  # tracking done -> 3D done (surgery site)
        ("send_ms", "double"),  # last processing stage -> handed to the socket (surgery site)
        ("net_so_ms", "double"),  # sent -> received at the operation site (clock-offset corrected)
        ("relay_ms", "double"),  # received -> relayed at the operation site
        ("clock_offset_error_ms", "double"),  # bound of the clock sync behind net_so_ms
    ],
}


def _build() -> dict[str, Any]:
    f = descriptor_pb2.FileDescriptorProto(name="telecath/recording.proto", package="telecath", syntax="proto3")
    f.dependency.append(_timestamp_pb2.DESCRIPTOR.name)
    for name, fields in _MESSAGES.items():
        m = f.message_type.add(name=name)
        for i, (fname, ftype) in enumerate(fields, start=1):
            fd = m.field.add(name=fname, number=i, type=_TYPES[ftype], label=_T.LABEL_OPTIONAL)
            if ftype == "timestamp":
                fd.type_name = ".google.protobuf.Timestamp"
    pool = descriptor_pool.Default()
    try:
        fdesc = pool.FindFileByName(f.name)
    except KeyError:
        fdesc = pool.AddSerializedFile(f.SerializeToString())
    return {n: message_factory.GetMessageClass(fdesc.message_types_by_name[n]) for n in _MESSAGES}


_CLASSES = _build()
Force: Any = _CLASSES["Force"]
ManipulatorState: Any = _CLASSES["ManipulatorState"]
Command: Any = _CLASSES["Command"]
Delays: Any = _CLASSES["Delays"]
