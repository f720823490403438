"""Fixed-size binary frames of the example I/O-board transport (UDP), both directions.

One layout of 168 bytes, little endian, for every frame::

    offset size  field
         0    4  magic          b"AMBF"
         4    2  version        2 (uint16)
         6    2  kind           1 sample (board -> host); 2 command, 3 hello (where to send,
                                and in test mode: send the newest sample again), 4 tick (test
                                mode: one period without a new reference), 5 enable (host -> board)
         8    8  seq            uint64: the board's sample index k (a command: the sample it answers)
        16    8  t_sample_s     float64: k T_S on the board's clock
        24   48  gaps           6 float64: S1..S6 in board units (zero in host frames)
        72   80  currents       10 float64: measured coil currents (sample) or references (command),
                                board units
       152    8  ref_seq        int64 (sample): the seq of the command whose references drove the
                                coils over the period that ended at this sample; -1 none (the
                                amplifiers off or no command yet), -2 not a host reference (the
                                board's watchdog landing currents, a held start); host frames -1
       160    4  status         uint32: STATUS_* bits (sample), COMMAND_ENABLE (host frames)
       164    4  crc32          uint32: zlib.crc32 of bytes 0..163

``decode`` refuses a frame of the wrong size, magic, version or kind, with a checksum that does
not match, or with values that are not finite (:class:`FrameError`, ``reason`` says which); the
receiver counts it as corrupted and drops it.
"""

from __future__ import annotations

import math
import struct
import zlib
from typing import NamedTuple

import numpy as np

MAGIC = b"AMBF"
VERSION = 2
KIND_SAMPLE, KIND_COMMAND, KIND_HELLO, KIND_TICK, KIND_ENABLE = 1, 2, 3, 4, 5
KINDS = {KIND_SAMPLE: "sample", KIND_COMMAND: "command", KIND_HELLO: "hello", KIND_TICK: "tick",
         KIND_ENABLE: "enable"}

# Sample status bits (board -> host).
STATUS_ENABLED = 1 << 0            # amplifiers enabled
STATUS_WATCHDOG_LANDING = 1 << 1   # the board's watchdog drives the landing currents
STATUS_WATCHDOG_OFF = 1 << 2       # the board's watchdog disabled the amplifiers (latched)
STATUS_CLAMPED = 1 << 3            # the last reference was beyond a current limit (clamped)
STATUS_COMMAND_CORRUPTED = 1 << 4  # a corrupted host frame arrived since the last sample
STATUS_OVERRUN = 1 << 5            # this period started late (board clock overrun)
STATUS_STEP_MODE = 1 << 6          # the board steps on request, not on its clock (test mode, start)
STATUS_NAMES = {STATUS_ENABLED: "enabled", STATUS_WATCHDOG_LANDING: "watchdog_landing",
                STATUS_WATCHDOG_OFF: "watchdog_off", STATUS_CLAMPED: "clamped",
                STATUS_COMMAND_CORRUPTED: "command_corrupted", STATUS_OVERRUN: "overrun",
                STATUS_STEP_MODE: "step_mode"}
# Command bits (host -> board).
COMMAND_ENABLE = 1 << 0            # amplifiers enabled (a rising edge re-arms a tripped watchdog)

_BODY = struct.Struct("<4sHHQd6d10dqI")
_CRC = struct.Struct("<I")
FRAME_SIZE = _BODY.size + _CRC.size
assert FRAME_SIZE == 168


class FrameError(ValueError):
    """A received frame is not one of ours; ``reason``: size, magic, version, kind, checksum or
    nonfinite."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


class Frame(NamedTuple):
    """One decoded frame (board units)."""

    kind: int
    seq: int
    t_sample_s: float
    gaps: np.ndarray
    currents: np.ndarray
    status: int
    ref_seq: int = -1


_ZERO_GAPS = (0.0,) * 6
_ZERO_CURRENTS = (0.0,) * 10


def _floats(values) -> list[float]:
    return (values.tolist() if type(values) is np.ndarray and values.dtype == np.float64
            else [float(v) for v in values])


def encode(kind: int, seq: int, t_sample_s: float, gaps=None, currents=None,
           status: int = 0, ref_seq: int = -1) -> bytes:
    """The 168 bytes of one frame (gaps (6,), currents (10,) in board units; None: zeros)."""
    gaps = _ZERO_GAPS if gaps is None else _floats(gaps)
    currents = _ZERO_CURRENTS if currents is None else _floats(currents)
    if len(gaps) != 6 or len(currents) != 10:
        raise ValueError(f"frames.encode: expected 6 gaps and 10 currents, got {len(gaps)} and "
                         f"{len(currents)}")
    body = _BODY.pack(MAGIC, VERSION, kind, seq, t_sample_s, *gaps, *currents, ref_seq,
                       status)
    return body + _CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame:
    """Validate and unpack one frame; raises :class:`FrameError`."""
    if len(data) != FRAME_SIZE:
        raise FrameError("size", f"frame: expected {FRAME_SIZE} bytes, got {len(data)}")
    (crc,) = _CRC.unpack_from(data, _BODY.size)
    if zlib.crc32(memoryview(data)[:_BODY.size]) != crc:
        raise FrameError("checksum", "frame: CRC32 does not match its bytes")
    fields = _BODY.unpack_from(data)
    magic, version, kind, seq, t_sample = fields[:5]
    if magic != MAGIC:
        raise FrameError("magic", f"frame: expected magic {MAGIC!r}, got {magic!r}")
    if version != VERSION:
        raise FrameError("version", f"frame: expected version {VERSION}, got {version}")
    if kind not in KINDS:
        raise FrameError("kind", f"frame: expected a kind in {sorted(KINDS)}, got {kind}")
    values = fields[5:21]
    if not math.isfinite(t_sample + sum(values)):
        raise FrameError("nonfinite", f"frame {seq}: NaN or Inf among the values")
    return Frame(kind, seq, t_sample, np.array(values[:6]), np.array(values[6:]), fields[22],
                 fields[21])


def status_names(status: int) -> list[str]:
    """The names of the status bits that are set."""
    return [name for bit, name in STATUS_NAMES.items() if status & bit]
