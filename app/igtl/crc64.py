"""CRC-64 as OpenIGTLink computes it over a message body (ECMA-182 polynomial).

Parameters (the "CRC-64/ECMA-182" entry of the CRC catalogue): width 64, polynomial ``0x42F0E1EBA9EA3693``,
initial value 0, no input/output reflection, final XOR 0. Check value: ``crc64(b"123456789") ==
0x6C40DF5F0B497347``.

:func:`crc64` is the compiled one (``fastcrc.crc64.ecma_182``, a Rust extension): about 1.5 µs for a 1.9 kB
frame of messages where the pure one takes ~0.8 ms. :func:`crc64_pure` is kept as the test oracle: the
table-driven, MSB-first algorithm of OpenIGTLink's ``Source/igtlutil/igtl_util.c`` (``crc = table[byte ^
(crc >> 56)] ^ (crc << 8)``), the table built here from the polynomial rather than copied. The tests hold both
against each other and against crcmod configured as pyigtl configures it
(``crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)``).

Pure: no I/O.
"""

from __future__ import annotations

from fastcrc import crc64 as _fast

__all__ = ["CRC64_CHECK", "ECMA182_POLY", "crc64", "crc64_pure"]

ECMA182_POLY = 0x42F0E1EBA9EA3693
CRC64_CHECK = 0x6C40DF5F0B497347  # crc64(b"123456789")
_MASK = (1 << 64) - 1
_ecma_182 = _fast.ecma_182


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """Return the CRC-64 (ECMA-182) of ``data``; pass a previous result as ``crc`` to continue a running CRC."""
    return int(_ecma_182(data, crc) if crc else _ecma_182(data))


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


def crc64_pure(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """The same CRC in pure Python (~0.4 µs per byte): the oracle of the compiled :func:`crc64`."""
    table = _TABLE
    mask = _MASK
    for b in bytes(data):
        crc = table[b ^ (crc >> 56)] ^ ((crc << 8) & mask)
    return crc
