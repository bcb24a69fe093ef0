"""CRC-64 as OpenIGTLink computes it over a message body (ECMA-182 polynomial).

Parameters (the "CRC-64/ECMA-182" entry of the CRC catalogue): width 64, polynomial ``0x42F0E1EBA9EA3693``,
initial value 0, no input/output reflection, final XOR 0. Check value: ``crc64(b"123456789") ==
0x6C40DF5F0B497347``. This is the table-driven, MSB-first algorithm of OpenIGTLink's
``Source/igtlutil/igtl_util.c`` (``crc = table[byte ^ (crc >> 56)] ^ (crc << 8)``); the table is built here
from the polynomial rather than copied.

Pure: no I/O. About 0.1 µs per byte in CPython, so a 1.5 kB POLYDATA body costs ~0.15 ms; the bridge computes
each body's CRC once per frame, not once per client.
"""

from __future__ import annotations

__all__ = ["CRC64_CHECK", "ECMA182_POLY", "crc64"]

ECMA182_POLY = 0x42F0E1EBA9EA3693
CRC64_CHECK = 0x6C40DF5F0B497347  # crc64(b"123456789")
_MASK = (1 << 64) - 1


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ ECMA182_POLY) if crc & (1 << 63) else (crc << 1)
            crc &= _MASK
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """Return the CRC-64 (ECMA-182) of ``data``; pass a previous result as ``crc`` to continue a running CRC."""
    table = _TABLE
    mask = _MASK
    for b in bytes(data):
        crc = table[b ^ (crc >> 56)] ^ ((crc << 8) & mask)
    return crc
