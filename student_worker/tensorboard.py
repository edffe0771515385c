"""TensorBoard scalars without TensorBoard: a minimal writer of ``events.out.tfevents.*``.

An event file is a sequence of TFRecords, ``uint64 length | uint32 masked_crc32c(length)
| data | uint32 masked_crc32c(data)``, each holding one serialised ``tensorflow.Event``
protobuf. A scalar is ``Event{wall_time=1: double, step=2: int64, summary=5: Summary}``
with ``Summary{value=1: Value{tag=1: string, simple_value=2: float}}``; the first event
of a file carries ``file_version=3: "brain.Event:2"``. Those few fields are encoded by
hand below, so the worker needs neither TensorFlow nor the ``tensorboard`` package (which
only *reading* the files, ``tensorboard --logdir OUT/runs``, needs).
"""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

__all__ = ["ScalarWriter", "crc32c", "read_scalars"]


def _crc_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), as TFRecord uses."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(value: int) -> bytes:
    out = bytearray()
    value &= (1 << 64) - 1
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def _field(number: int, wire: int) -> bytes:
    return _varint((number << 3) | wire)


def _bytes_field(number: int, payload: bytes) -> bytes:
    return _field(number, 2) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, body: bytes) -> bytes:
    return _field(1, 1) + struct.pack("<d", wall_time) + _field(2, 0) + _varint(step) + body


def _scalar_event(tag: str, value: float, step: int, wall_time: float) -> bytes:
    summary_value = _bytes_field(1, tag.encode()) + _field(2, 5) + struct.pack("<f", value)
    summary = _bytes_field(1, summary_value)
    return _event(wall_time, step, _bytes_field(5, summary))


def _record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", _masked(header)) + data + struct.pack("<I", _masked(data))


class ScalarWriter:
    """Appends scalars to a new event file in ``logdir`` (one file per writer)."""

    def __init__(self, logdir: str | Path) -> None:
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        name = f"events.out.tfevents.{int(now)}.{socket.gethostname()}.{id(self)}"
        self.path = self.logdir / name
        self._file = self.path.open("ab")
        version = _event(now, 0, _bytes_field(3, b"brain.Event:2"))
        self._file.write(_record(version))
        self._file.flush()

    def scalar(self, tag: str, value: float, step: int, wall_time: float | None = None) -> None:
        wall = time.time() if wall_time is None else wall_time
        self._file.write(_record(_scalar_event(tag, float(value), int(step), wall)))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _read_varint(data: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        byte = data[i]
        i += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, i
        shift += 7


def _fields(data: bytes) -> list[tuple[int, int, object]]:
    out: list[tuple[int, int, object]] = []
    i = 0
    while i < len(data):
        key, i = _read_varint(data, i)
        number, wire = key >> 3, key & 7
        value: object
        if wire == 0:
            value, i = _read_varint(data, i)
        elif wire == 1:
            value, i = data[i : i + 8], i + 8
        elif wire == 5:
            value, i = data[i : i + 4], i + 4
        elif wire == 2:
            length, i = _read_varint(data, i)
            value, i = data[i : i + length], i + length
        else:
            raise ValueError(f"unsupported wire type {wire}")
        out.append((number, wire, value))
    return out


def read_scalars(path: str | Path) -> list[tuple[str, int, float]]:
    """(tag, step, value) of every scalar in an event file, checking every CRC."""
    data = Path(path).read_bytes()
    scalars: list[tuple[str, int, float]] = []
    i = 0
    while i < len(data):
        header = data[i : i + 8]
        (length,) = struct.unpack("<Q", header)
        if struct.unpack("<I", data[i + 8 : i + 12])[0] != _masked(header):
            raise ValueError("corrupt record length")
        body = data[i + 12 : i + 12 + length]
        if struct.unpack("<I", data[i + 12 + length : i + 16 + length])[0] != _masked(body):
            raise ValueError("corrupt record")
        i += 16 + length
        step = 0
        for number, _, value in _fields(body):
            if number == 2:
                assert isinstance(value, int)
                step = value
            if number == 5:
                assert isinstance(value, bytes)
                for _, _, summary_value in _fields(value):
                    assert isinstance(summary_value, bytes)
                    parts = {n: v for n, _, v in _fields(summary_value)}
                    tag = parts[1]
                    raw = parts[2]
                    assert isinstance(tag, bytes) and isinstance(raw, bytes)
                    scalars.append((tag.decode(), step, struct.unpack("<f", raw)[0]))
    return scalars
