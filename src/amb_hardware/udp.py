"""The example transport's host side: a :class:`~amb_hardware.interface.Driver` that talks to an
I/O board over UDP in the frames of :mod:`amb_hardware.frames` (no rclpy).

The host binds its own port, says hello to the board (the board answers to whoever spoke last),
and from then on receives one sample frame per board period and sends one command frame per
sample it answers.  What the transport can do to a sample frame is detected in ``read_raw`` and
counted (`Driver.transport_faults`); the sample itself is dropped, so to the nodes above it is a
missing sample (a sequence gap), which they handle as they handle any missing sensor sample:

- corrupted (size, magic, version, kind, checksum, NaN): dropped, ``corrupted``;
- duplicated (the sequence number of the newest sample again): dropped, ``duplicated``;
- out of order (older than the newest sample): dropped, ``out_of_order``;
- lost (a gap in the sequence numbers): ``lost`` by the size of the gap;
- late: a frame that arrives more than ``late_after_s`` after the board's clock says it was due
  (arrival time minus k T_S, against the smallest such offset of the last `OFFSET_FRAMES` to
  2 `OFFSET_FRAMES` frames: it follows a drift of the two clocks, and a step of the board's,
  within them) is still delivered (it is the newest), and counted ``late``; so is a read that
  waited its whole time-out for nothing.  The same offset says when the next sample is due
  (`UdpBoard.sample_due_s`: the hardware node's ticks come just before it).
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections.abc import Callable

import numpy as np

from amb_model import TableModel

from . import frames
from .interface import TRANSPORT_FAULTS, Driver, HardwareConfig, RawSample

LOOPBACK = "127.0.0.1"
#: the due-time offset is the smallest of a block of this many frames (0.1 s at 2 kHz), the
#: block before's until one is complete (an earlier arrival lowers it at once)
OFFSET_FRAMES = 200


class UdpBoard(Driver):
    """An I/O board at ``board_port`` on the loopback address (module docstring).

    Parameters
    ----------
    board_port : int
        The board's UDP port.
    host_port : int
        This side's port (0: any free one).
    late_after_s : float or None
        A frame this much later than its sample time's due arrival counts as late; None: half a
        sample period.
    clock : callable
        Monotonic time (s) of an arrival (tests may give their own).
    """

    def __init__(self, board_port: int, host_port: int = 0, late_after_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.board_address = (LOOPBACK, int(board_port))
        self.host_port = int(host_port)
        self.late_after_s = late_after_s
        self._clock = clock
        self._sock: socket.socket | None = None
        self.counts = dict.fromkeys(TRANSPORT_FAULTS, 0)
        self.frames_received = 0
        self.corrupted_reasons: dict[str, int] = {}

    def open(self, model: TableModel, config: HardwareConfig) -> None:
        self._t_s = model.sample_time_s
        if self.late_after_s is None:
            self.late_after_s = 0.5 * self._t_s
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((LOOPBACK, self.host_port))
        sock.setblocking(False)
        self._sock = sock
        self.host_port = sock.getsockname()[1]
        self.counts = dict.fromkeys(TRANSPORT_FAULTS, 0)
        self._last_seq: int | None = None
        self._offset: float | None = None
        self._block_min, self._block_frames = math.inf, 0   # the block's smallest offset
        self._enabled = False
        self._command_seq = 0
        self._command = np.zeros(10)
        self.hello()

    def hello(self) -> None:
        """Tell the board where to send its samples, and whether the amplifiers are enabled
        (a hello steps no board, not even one in test mode)."""
        self._send(frames.encode(frames.KIND_HELLO, 0, 0.0, status=self._status()))

    def _status(self) -> int:
        return frames.COMMAND_ENABLE if self._enabled else 0

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.board_address)
        except (BlockingIOError, ConnectionRefusedError):  # the board is not there (yet)
            pass

    def read_raw(self, timeout_s: float = 0.0) -> RawSample | None:
        deadline = None
        while True:
            try:
                data = self._sock.recv(2 * frames.FRAME_SIZE)
            except BlockingIOError:
                data = None
            except ConnectionRefusedError:   # an ICMP answer to an earlier send: no board yet
                continue
            if data is None:
                if timeout_s <= 0.0:
                    return None
                now = time.monotonic()
                if deadline is None:
                    deadline = now + timeout_s
                if now >= deadline:
                    self.counts["late"] += 1
                    return None
                select.select([self._sock], [], [], deadline - now)
                continue
            sample = self.accept(data, self._clock())
            if sample is not None:
                return sample

    def accept(self, data: bytes, arrival_s: float) -> RawSample | None:
        """Check one received datagram (what ``read_raw`` does with each): the sample, or None
        if it was dropped (and counted)."""
        self.frames_received += 1
        try:
            frame = frames.decode(data)
        except frames.FrameError as err:
            self._corrupted(err.reason)
            return None
        if frame.kind != frames.KIND_SAMPLE:
            self._corrupted("kind")
            return None
        last = self._last_seq
        if last is not None:
            if frame.seq == last:
                self.counts["duplicated"] += 1
                return None
            if frame.seq < last:
                self.counts["out_of_order"] += 1
                return None
            self.counts["lost"] += frame.seq - last - 1
        self._last_seq = frame.seq
        if frame.status & frames.STATUS_STEP_MODE:   # no board clock to be late against
            return RawSample(frame.seq, frame.t_sample_s, frame.gaps, frame.currents,
                             frame.status, frame.ref_seq)
        offset = arrival_s - frame.seq * self._t_s
        if self._offset is None or offset < self._offset:
            self._offset = offset
        elif offset - self._offset > self.late_after_s:
            self.counts["late"] += 1
        self._block_min = min(self._block_min, offset)
        self._block_frames += 1
        if self._block_frames >= OFFSET_FRAMES:     # a drift or a step of the board's clock
            self._offset, self._block_min, self._block_frames = self._block_min, math.inf, 0
        return RawSample(frame.seq, frame.t_sample_s, frame.gaps, frame.currents, frame.status,
                         frame.ref_seq)

    def sample_due_s(self, seq: int) -> float | None:
        """The earliest arrival seen, carried to `seq`: ``offset + seq T_S`` (module docstring)."""
        return None if self._offset is None else self._offset + seq * self._t_s

    def _corrupted(self, reason: str) -> None:
        self.counts["corrupted"] += 1
        self.corrupted_reasons[reason] = self.corrupted_reasons.get(reason, 0) + 1

    def write_raw(self, seq: int, currents: np.ndarray) -> None:
        self._command_seq, self._command = int(seq), np.asarray(currents, dtype=float)
        self._send_command()

    def _send_command(self) -> None:
        self._send(frames.encode(frames.KIND_COMMAND, self._command_seq,
                                 self._command_seq * self._t_s, None, self._command,
                                 self._status()))

    def set_enabled(self, enabled: bool) -> None:
        self._enabled = bool(enabled)
        self._send(frames.encode(frames.KIND_ENABLE, 0, 0.0, status=self._status()))

    def request_tick(self) -> None:
        """Test mode of the emulator: one board period without a new reference."""
        self._send(frames.encode(frames.KIND_TICK, 0, 0.0))

    def transport_faults(self) -> dict[str, int]:
        return dict(self.counts)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
