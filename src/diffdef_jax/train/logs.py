"""Metric logs: JSON lines (one record per logged step) and TensorBoard event files.

TensorBoard files are written by hand (no tensorflow / tensorboardX): TFRecord framing with
masked CRC-32C (``google_crc32c``, an orbax dependency) around minimal ``Event`` protobufs with
scalar ``Summary`` values, the format ``tensorboard --logdir`` reads. :func:`read_event_scalars`
parses them back (framing and CRCs checked) for tests.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import time
from pathlib import Path

import google_crc32c

from diffdef_jax.atomic import write_text


class JsonlLogger:
    """Append-only ``metrics.jsonl``: each line is written whole and flushed (and fsynced)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def log(self, record: dict) -> None:
        line = json.dumps(record, sort_keys=True, default=float) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a torn last line from a crash: drop it
                continue
        return out

    def truncate_after(self, step: int) -> None:
        """Drop records with ``step > step`` (logged after the checkpoint a run resumes from),
        so a resumed run neither repeats nor loses a step in the log. Atomic rewrite."""
        if not self.path.exists():
            return
        keep = [r for r in self.read() if int(r.get("step", 0)) <= step]
        text = "".join(json.dumps(r, sort_keys=True, default=float) + "\n" for r in keep)
        if text != self.path.read_text(encoding="utf-8"):
            write_text(self.path, text)


def _masked_crc(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(tag: int, payload: bytes) -> bytes:
    return bytes([tag]) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None,
           scalars: dict | None = None) -> bytes:
    msg = b"\x09" + struct.pack("<d", wall_time) + b"\x10" + _varint(int(step))
    if file_version is not None:
        msg += _len_field(0x1A, file_version.encode())
    if scalars:
        summary = b"".join(
            _len_field(0x0A, _len_field(0x0A, tag.encode()) + b"\x15" + struct.pack("<f", val))
            for tag, val in scalars.items())
        msg += _len_field(0x2A, summary)
    return msg


def _record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", _masked_crc(header)) + data + struct.pack(
        "<I", _masked_crc(data))


class EventWriter:
    """Scalars to ``<logdir>/events.out.tfevents.<time>.<host>`` (one new file per run)."""

    def __init__(self, logdir: str | os.PathLike):
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = self.logdir / f"events.out.tfevents.{now:.6f}.{socket.gethostname()}"
        self._f = open(self.path, "ab")
        self._f.write(_record(_event(now, 0, file_version="brain.Event:2")))
        self._f.flush()

    def scalars(self, step: int, values: dict) -> None:
        vals = {k: float(v) for k, v in values.items()}
        self._f.write(_record(_event(time.time(), step, scalars=vals)))
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, i


def _fields(buf: bytes):
    i = 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _read_varint(buf, i)
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        elif wt == 2:
            n, i = _read_varint(buf, i)
            v, i = buf[i:i + n], i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
        yield num, v


def read_event_scalars(path: str | os.PathLike) -> list[tuple[int, str, float]]:
    """``[(step, tag, value), ...]`` from an event file; ValueError on a bad CRC."""
    raw = Path(path).read_bytes()
    out, i = [], 0
    while i < len(raw):
        header = raw[i:i + 8]
        (n,) = struct.unpack("<Q", header)
        if struct.unpack("<I", raw[i + 8:i + 12])[0] != _masked_crc(header):
            raise ValueError(f"{path}: bad length CRC at byte {i}")
        data = raw[i + 12:i + 12 + n]
        if struct.unpack("<I", raw[i + 12 + n:i + 16 + n])[0] != _masked_crc(data):
            raise ValueError(f"{path}: bad data CRC at byte {i}")
        i += 16 + n
        step = 0
        for num, v in _fields(data):
            if num == 2:
                step = v
            elif num == 5:
                for _, val in _fields(v):
                    f = dict(_fields(val))
                    out.append((step, f[1].decode(), struct.unpack("<f", f[2])[0]))
    return out
