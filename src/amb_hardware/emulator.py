"""An emulated I/O board for the example UDP transport: the plant model behind the frames of
:mod:`amb_hardware.frames`, in its own process, on its own clock (no rclpy).

``python -m amb_hardware.emulator --config rtp1 [--port P] [--step] [--landed] [--seed N]``
binds 127.0.0.1:P (0: a free port), prints ``amb board emulator: listening on 127.0.0.1:PORT``,
and serves until SIGINT / SIGTERM, then prints one JSON line of timing figures.

- Free-running (default): every T_S of wall time the board takes sample k (the plant's sensor
  signals, in board units by the config's calibration) and sends it to the host that spoke
  last, then integrates one period with the newest references received; a reference acts from
  its sample instant, as a board's outputs update on its clock: the answer to sample k acts
  over [t_k+d, t_k+d+1], d = ``table.command_delay_samples`` (the model's computation delay,
  the time the host has to answer: d = 1 on the shipped configs, 2 for a host whose path takes
  most of a period); one received after t_k+d acts from the instant after its arrival, the
  older one is held meanwhile, and the period is counted in ``late_commands``.  It reads its
  socket in the last ``SPIN_LEAD_S`` before each instant and at the instant (asleep between
  them: a wake-up on each reference took the host's core), timing each frame by the kernel's
  receive time, so that at the instant it only decides and sends: the sample was integrated
  right after the instant before (the period's references were fixed there).  A period that
  starts more than T_S / 2 late is flagged (``STATUS_OVERRUN``); whole periods missed (the emulator's process
  stalled) are integrated and each sent at once, late, as the board's clock does not wait and a
  board samples every period. A period the plant model itself takes longer than T_S to compute
  (bearing contacts) stretches the clock by the excess instead: a real board has no plant to
  compute (``stretched_periods``, ``stretched_s``).
- Every sample says which command's references drove the coils over the period before it
  (``ref_seq``: normally the answer to k - 1 - d at sample k; the older one again after an answer
  that came late; -2 while driving the watchdog's landing currents, -1 disabled).
- ``--step`` (test mode): no clock; the board integrates one period when the command answering
  its newest sample arrives (the board holds the d samples of computation delay, as the
  simulator does in lockstep), or on a tick frame (a period without a new reference), and then
  sends the next sample.  A repeated command makes it send its newest sample again.
- Its own watchdog, as real amplifiers have: no new reference for ``hardware.watchdog_s`` of
  board periods and it drives the landing currents, ``hardware.landing_s`` later it disables the
  amplifiers, latched until the host's enable bit rises again.  References beyond a current
  limit are clamped (``STATUS_CLAMPED``).
- A free-running table started levitating steps as the test mode does for its first
  ``START_STEPS`` answers (a rotor held at its pose until the host answers, like the
  simulator's realtime start), then its clock runs: the host's first answers are its slowest,
  and the loop is closed from the first sample on.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from amb_actuators.landing import landing_currents
from amb_model import TableModel, holding_currents, load_table
from amb_model.config import load_parameters
from amb_model.configs import DEFAULT_CONFIG, config_path
from amb_plant_sim.plant import Plant, PlantOptions

from . import frames
from .interface import HardwareConfig
from .udp import LOOPBACK

READY_PREFIX = "amb board emulator: listening on "
#: free-running: wake this much before a period and spin the rest (select overshoots)
SPIN_LEAD_S = 100e-6
#: free-running and landed: the rotor settles on its bearings this long before the clock runs
SETTLE_S = 0.5
#: free-running, started levitating: the board steps once per answer for this many answers
#: (0.5 s of table time) before its clock runs (module docstring): the graph's first ~100
#: answers took up to 1 ms each here, its start-up handshake ends after 20. The board used to
#: hold the table frozen on its clock until the host had answered 200 samples in time in a row:
#: the controller then ran open loop against the held table through the start-up's backlog
#: (10-640 ms), its disturbance estimate wound up, and with two samples of delay the default
#: tuning's force saturated in d_z at the start of 3 of 4 runs
START_STEPS = 1000
_RING = 4096
#: Linux's SO_TIMESTAMPNS (not in Python's socket module): the kernel's receive time, a timespec
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")
_TIMESTAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)


class BoardEmulator:
    """The board (module docstring); ``poll`` handles what arrived, ``period`` is one T_S.

    Parameters
    ----------
    model : TableModel
    config : HardwareConfig
        The board's own calibration (what its channels read in board units) and watchdog.
    step_mode : bool
    landed : bool
    seed : int
    port : int
        0: any free port (see :attr:`port`).
    """

    def __init__(self, model: TableModel, config: HardwareConfig, *, step_mode: bool = False,
                 landed: bool = False, seed: int = 0, port: int = 0) -> None:
        self.model = model
        self.calibration = config.calibration
        self.step_mode = bool(step_mode)
        self.t_s = model.sample_time_s
        # The model's computation delay d in both modes: the reference answering sample k acts
        # from t_k+d (module docstring); until then it waits in `_due`. The board holds what
        # drives the coils (`_drive`, decided at an instant, drives the period after it), so
        # that its plant can integrate that period right after the instant's sample went out,
        # and the next instant sends at once.
        self.delay = int(model.command_delay_samples)
        if self.delay < 1:
            raise ValueError("board emulator: table.command_delay_samples must be >= 1 (an "
                             "answer cannot act at the instant of the sample it answers), got "
                             f"{self.delay}")
        self.plant = Plant(model, PlantOptions(seed=seed, command_delay_samples=0))
        self._due: collections.deque = collections.deque()   # (seq, current), oldest first
        self._drive = (np.zeros(10), -1)   # what the plant's own queue held at reset
        self._ahead = False                # the period to the next instant is integrated
        self.plant.reset(landed=landed)
        if landed and not step_mode:
            # at power-up the rotor has come to rest on its bearings (the magnets' pull takes it
            # onto the radial ones as well): settled here, before the clock runs, so that the
            # first periods are not that slide's contact events (20-70 ms of computing)
            for _ in range(round(SETTLE_S / self.t_s)):
                self.plant.step(np.zeros(10))
        self.watchdog_samples = config.samples(config.watchdog_s, self.t_s)
        self.landing_samples = config.samples(config.landing_s, self.t_s) if config.landing_s \
            else 0
        self.landing_a = landing_currents(model)
        self.limit_a = np.asarray(model.current_limit_a, dtype=float)
        self.current_a = np.zeros(10) if landed else holding_currents(model)
        self._start_steps = 0 if landed or step_mode else START_STEPS
        self.enabled = False
        self.host_enable = False
        self.watchdog = "ok"
        self.since_command = 0
        self.landing_periods = 0
        self.seq = 0
        self.command_seq = -1             # the newest reference received
        self.drive_seq = -1               # the newest that was due (what drives when enabled)
        self.applied_seq = -1             # the command that drove the coils over the last period
        self.peer = None
        self.pending_status = 0
        self.counts = {"periods": 0, "overruns": 0, "missed_periods": 0, "command_missing": 0,
                       "late_commands": 0, "corrupted_commands": 0, "stale_commands": 0,
                       "clamped": 0, "watchdog_trips": 0, "samples_sent": 0,
                       "stretched_periods": 0, "stretched_s": 0.0}
        self.sent_at = np.full(_RING, np.nan)
        self.round_trip_s: list[float] = []
        self.lateness_s: list[float] = []
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((LOOPBACK, port))
        sock.setblocking(False)
        if _SO_TIMESTAMPNS is not None:
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self.sock = sock
        self.port = sock.getsockname()[1]

    # -- frames ---------------------------------------------------------------------------------
    def send_sample(self) -> None:
        if self.peer is None:
            return
        plant, cal = self.plant, self.calibration
        status = self.pending_status
        status |= frames.STATUS_ENABLED if self.enabled else 0
        status |= {"landing": frames.STATUS_WATCHDOG_LANDING,
                   "off": frames.STATUS_WATCHDOG_OFF}.get(self.watchdog, 0)
        status |= frames.STATUS_STEP_MODE if self.stepping else 0   # no clock to time against
        data = frames.encode(frames.KIND_SAMPLE, self.seq, self.seq * self.t_s,
                             cal.gaps_raw(plant.sample()), cal.currents_raw(plant.coil_current),
                             status, self.applied_seq)
        self.pending_status = 0
        self.sent_at[self.seq % _RING] = time.monotonic()
        try:
            self.sock.sendto(data, self.peer)
            self.counts["samples_sent"] += 1
        except (BlockingIOError, ConnectionRefusedError):
            pass

    def poll(self) -> None:
        """Handle every frame that has arrived (non-blocking), each with its arrival time (the
        kernel's receive timestamp where it gives one: the free-running board reads its socket
        at its sample instants only)."""
        offset = time.monotonic() - time.time()        # the timestamps are CLOCK_REALTIME
        while True:
            try:
                data, ancillary, _, sender = self.sock.recvmsg(2 * frames.FRAME_SIZE,
                                                               _TIMESTAMP_SPACE)
            except (BlockingIOError, ConnectionRefusedError):
                return
            arrival = None
            for level, kind, value in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack(value[:_TIMESPEC.size])
                    arrival = sec + 1e-9 * nsec + offset
            self.handle(data, sender, arrival)

    def handle(self, data: bytes, sender, arrival_s: float | None = None) -> None:
        try:
            frame = frames.decode(data)
        except frames.FrameError:
            self.counts["corrupted_commands"] += 1
            self.pending_status |= frames.STATUS_COMMAND_CORRUPTED
            return
        if frame.kind == frames.KIND_SAMPLE:
            self.counts["corrupted_commands"] += 1
            return
        self.peer = sender
        if frame.kind in (frames.KIND_HELLO, frames.KIND_COMMAND, frames.KIND_ENABLE):
            self._enable_bit(bool(frame.status & frames.COMMAND_ENABLE))
        if frame.kind == frames.KIND_HELLO:
            if self.stepping:
                self.send_sample()
        elif frame.kind == frames.KIND_TICK:
            if self.step_mode:
                self.period()
                self.send_sample()
        elif frame.kind == frames.KIND_COMMAND:
            self._command(frame, arrival_s)

    def _enable_bit(self, enable: bool) -> None:
        rising = enable and not self.host_enable
        self.host_enable = enable
        if rising:
            self.watchdog, self.since_command = "ok", 0
            self.enabled = True
        elif not enable:
            self.enabled = False

    @property
    def stepping(self) -> bool:
        """The board steps on request: the test mode, or a free-running start (module
        docstring)."""
        return self.step_mode or self._start_steps > 0

    def _command(self, frame: frames.Frame, arrival_s: float | None = None) -> None:
        stepping = self.stepping
        if frame.seq <= self.command_seq:
            self.counts["stale_commands"] += 1
            if stepping and frame.seq == self.seq - 1:
                self.send_sample()      # a repeated command: the answer was lost
            return
        if stepping and frame.seq != self.seq:
            self.counts["stale_commands"] += 1
            return
        sent = self.sent_at[frame.seq % _RING]
        if np.isfinite(sent):
            self.round_trip_s.append((time.monotonic() if arrival_s is None else arrival_s)
                                     - sent)
            if not stepping and frame.seq + self.delay <= self.seq:
                self.counts["late_commands"] += 1   # after the instant it was due at
        self.command_seq = frame.seq
        current = self.calibration.currents_a(frame.currents)
        if np.any(np.abs(current) > self.limit_a):
            current = np.clip(current, -self.limit_a, self.limit_a)
            self.counts["clamped"] += 1
            self.pending_status |= frames.STATUS_CLAMPED
        self._due.append((frame.seq, current))
        self.since_command = 0
        if stepping:
            self.period()
            self.send_sample()
            if not self.step_mode:
                self._start_steps -= 1

    # -- the board's clock ----------------------------------------------------------------------
    def period(self) -> None:
        """One instant: the watchdog and what drives the coils over the next period, then the
        plant over the period that ends here (unless integrated ahead after the last instant),
        driven as decided at the instant before."""
        self.counts["periods"] += 1
        due = self.seq + 1 - self.delay    # the sample whose answer acts from this instant
        while self._due and self._due[0][0] <= due:
            self.drive_seq, self.current_a = self._due.popleft()
        if not self.stepping and self.drive_seq < due:
            self.counts["command_missing"] += 1
        if self.enabled:   # periods since the newest reference arrived, this one excluded
            if self.watchdog == "ok" and self.since_command > self.watchdog_samples:
                self.watchdog, self.landing_periods = "landing", 0
                self.counts["watchdog_trips"] += 1
            elif self.watchdog == "landing":
                self.landing_periods += 1
                if self.landing_periods >= self.landing_samples:
                    self.watchdog, self.enabled = "off", False
            self.since_command += 1
        if self.watchdog == "landing" and self.enabled:
            current, seq = self.landing_a, -2
        elif self.enabled:
            current, seq = self.current_a, self.drive_seq
        else:
            current, seq = np.zeros(10), -1
        if not self._ahead:
            self._integrate()
        self._ahead = False
        self.applied_seq = self.plant.applied_seq
        self._drive = (current, seq)             # over the next period
        self.seq += 1

    def _integrate(self) -> None:
        """The plant over the period after the newest instant, driven as decided there (and
        its sample)."""
        current, seq = self._drive
        self.plant.step(current, ref_seq=seq)
        self.plant.sample()

    def integrate_ahead(self) -> None:
        """After an instant's sample went out: the period to the next instant, so that the next
        sample goes out at once (free-running; the period's references were fixed at the
        instant)."""
        if not self._ahead:
            self._integrate()
            self._ahead = True

    def run(self, stop: Callable[[], bool], clock: Callable[[], float] = time.monotonic,
            sleep: Callable[[float], None] = time.sleep) -> None:
        """Serve until ``stop()``: free-running on `clock` (s; `sleep` waits on it: the wall
        clock, a test's own), or stepping on request."""
        while self.stepping and not stop():   # the test mode, or a free-running start
            select.select([self.sock], [], [], 0.05)
            self.poll()
        if self.step_mode:
            return
        # Free-running: asleep between its sample instants, not waiting on its socket: a
        # reference that arrives acts from the next instant anyway, and a wake-up on each one
        # (a sync wake-up: the scheduler puts the board on the sender's core) preempted the
        # host on 15 % of its writes here, for 160 us on average.
        next_tick = clock() + self.t_s
        while not stop():
            wait = next_tick - clock() - SPIN_LEAD_S
            if wait > 0:
                sleep(wait)
                continue
            while clock() < next_tick:   # bounded: at most SPIN_LEAD_S; the references that
                self.poll()              # arrive meanwhile handled before the instant
            now = clock()
            self.poll()
            late = now - next_tick
            self.lateness_s.append(late)
            missed = int(late / self.t_s)
            if late > 0.5 * self.t_s:
                self.counts["overruns"] += 1
                self.pending_status |= frames.STATUS_OVERRUN
            next_tick += (missed + 1) * self.t_s
            for _ in range(missed + 1):       # the board's clock does not wait: every period
                next_tick += self._sampled_period(clock)    # is sampled and sent, late
            self.counts["missed_periods"] += missed

    def _sampled_period(self, clock: Callable[[], float]) -> float:
        """One period and its sample; the time the plant model took beyond T_S (s), by which
        the free-running board's clock is stretched: a real board has no plant to compute, so
        the model's own cost (a period with bearing contacts: 1-30 ms here) must not come to
        the host as a backlog of late samples (`stretched_periods`, `stretched_s`)."""
        start = clock()
        self.period()
        self.send_sample()
        self.integrate_ahead()
        excess = clock() - start - self.t_s
        if excess <= 0.0:
            return 0.0
        self.counts["stretched_periods"] += 1
        self.counts["stretched_s"] += excess
        return excess

    def summary(self) -> dict:
        """Timing figures: period lateness and command round trip (p50 / p99, us), counters."""
        def percentiles(values):
            if not values:
                return None
            p50, p99, top = np.percentile(np.array(values) * 1e6, [50, 99, 100])
            return {"p50_us": round(float(p50), 1), "p99_us": round(float(p99), 1),
                    "max_us": round(float(top), 1)}
        periods = max(self.counts["periods"], 1)
        return {"step_mode": self.step_mode, "command_delay_samples": self.delay, **self.counts,
                "command_missing_share": self.counts["command_missing"] / periods,
                "late_command_share": self.counts["late_commands"] / periods,
                "period_lateness": percentiles(self.lateness_s),
                "round_trip": percentiles(self.round_trip_s), "watchdog": self.watchdog}

    def close(self) -> None:
        self.sock.close()


def board_from_config(config: str | Path, **options) -> BoardEmulator:
    """A board for a shipped config name (``rtp1``) or a config file."""
    path = config_path(config)
    return BoardEmulator(load_table(path), HardwareConfig.from_parameters(load_parameters(path)),
                         **options)


def spawn(config: str | Path = DEFAULT_CONFIG, *, step_mode: bool = False, landed: bool = False,
          seed: int = 0, fifo_priority: int = 0,
          timeout_s: float = 30.0) -> tuple[subprocess.Popen, int]:
    """Start the emulator process; returns it and its port once it listens (stop it with
    :func:`stop`)."""
    cmd = [sys.executable, "-m", "amb_hardware.emulator", "--config", str(config), "--port", "0",
           "--seed", str(seed), "--fifo-priority", str(fifo_priority)] + (
               ["--step"] if step_mode else []) + (["--landed"] if landed else [])
    # preexec_fn only calls prctl: nothing that a thread of the parent could hold a lock of
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                            preexec_fn=_stop_with_parent)  # noqa: PLW1509
    try:
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        line = proc.stdout.readline() if ready else ""
        if not line.startswith(READY_PREFIX):
            raise RuntimeError(f"board emulator did not start: {line!r}")
        return proc, int(line.rsplit(":", 1)[1])
    except BaseException:
        stop(proc)
        raise


def _stop_with_parent() -> None:  # in the child between fork and exec (Linux; else nothing)
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> dict | None:
    """SIGINT, then SIGKILL; always reaped.  Returns the emulator's summary, if it gave one."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    for line in reversed((out or "").splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m amb_hardware.emulator",
                                     description="Emulated I/O board of the UDP transport")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG),
                        help="table config: a shipped name (rtp1, rtp2) or a file")
    parser.add_argument("--port", type=int, default=0, help="UDP port on 127.0.0.1 (0: free)")
    parser.add_argument("--step", action="store_true", help="test mode: step on request")
    parser.add_argument("--landed", action="store_true", help="start on the safety bearings")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of wall time")
    parser.add_argument("--fifo-priority", type=int, default=0, metavar="P",
                        help="run under SCHED_FIFO at priority P (1-99; needs the right to), as "
                             "a board's clock does not wait for the host's load; 0: normal")
    args = parser.parse_args(argv)
    if args.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo_priority))
        except (OSError, ValueError) as err:
            print(f"amb board emulator: SCHED_FIFO {args.fifo_priority} refused: {err}",
                  file=sys.stderr)
            return 2
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stopping.append(signum))
    try:
        board = board_from_config(args.config, step_mode=args.step, landed=args.landed,
                                  seed=args.seed, port=args.port)
    except (OSError, ValueError) as err:
        print(f"amb board emulator: {err}", file=sys.stderr)
        return 2
    print(f"{READY_PREFIX}{LOOPBACK}:{board.port}", flush=True)
    end = None if args.duration is None else time.monotonic() + args.duration
    try:
        board.run(lambda: bool(stopping) or (end is not None and time.monotonic() > end))
    finally:
        board.close()
        with contextlib.suppress(BrokenPipeError):   # the host that started it has gone
            print(json.dumps(board.summary()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
