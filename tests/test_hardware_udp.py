"""The example UDP transport: frame codec (closed form), fault detection on injected frames, the
board emulator stepping on request (in this process and as its own process), its watchdog and
current clamp.  No test depends on wall-clock timing: waits are bounded, arrival times injected."""

import socket
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from amb_actuators.landing import landing_currents
from amb_hardware import emulator, frames
from amb_hardware import udp as udp_module
from amb_hardware.emulator import BoardEmulator
from amb_hardware.interface import Hardware, HardwareConfig
from amb_hardware.udp import LOOPBACK, UdpBoard
from amb_model import TableModel, holding_currents, load_table
from amb_model.config import TableConfig, load_parameters
from amb_plant_sim import Plant, PlantOptions

ROOT = Path(__file__).resolve().parents[1]
RTP1 = load_table(ROOT / "config" / "rtp1.yaml")
LANDING = landing_currents(RTP1)
T_S = RTP1.sample_time_s
GAPS = np.array([1e-6, -2e-6, 3e-6, -4e-6, 5e-6, -6e-6])
CURRENTS = np.linspace(-7.5, 7.5, 10)


def rtp1_with_delay(delay):
    """RTP1 with another ``table.command_delay_samples``."""
    return TableModel(TableConfig.from_parameters(
        {**load_parameters(ROOT / "config" / "rtp1.yaml"), "table.command_delay_samples": delay}))


def _frame(seq, kind=frames.KIND_SAMPLE, status=0):
    return frames.encode(kind, seq, seq * T_S, GAPS, CURRENTS, status)


# -- codec --------------------------------------------------------------------------------------
def test_frame_layout_is_fixed_and_little_endian():
    data = frames.encode(frames.KIND_SAMPLE, 2**40 + 7, 123.25, GAPS, CURRENTS, 0b101,
                         2**40 + 5)
    assert len(data) == frames.FRAME_SIZE == 168
    assert data[:4] == b"AMBF"
    assert struct.unpack_from("<HHQd", data, 4) == (2, 1, 2**40 + 7, 123.25)
    assert_array_equal(struct.unpack_from("<6d", data, 24), GAPS)
    assert_array_equal(struct.unpack_from("<10d", data, 72), CURRENTS)
    assert struct.unpack_from("<qII", data, 152) == (2**40 + 5, 0b101, zlib.crc32(data[:164]))
    frame = frames.decode(data)
    assert (frame.kind, frame.seq, frame.t_sample_s, frame.status, frame.ref_seq) == (
        1, 2**40 + 7, 123.25, 5, 2**40 + 5)
    assert frames.decode(frames.encode(frames.KIND_SAMPLE, 1, T_S, GAPS, CURRENTS, 0, -2)
                         ).ref_seq == -2
    assert_array_equal(frame.gaps, GAPS)
    assert_array_equal(frame.currents, CURRENTS)


def test_every_single_byte_corruption_is_refused():
    data = bytearray(_frame(3))
    for k in range(len(data)):
        bad = bytearray(data)
        bad[k] ^= 0x40
        with pytest.raises(frames.FrameError):
            frames.decode(bytes(bad))


def _resealed(body: bytes) -> bytes:
    return body[:164] + struct.pack("<I", zlib.crc32(body[:164]))


@pytest.mark.parametrize("edit, reason", [
    (lambda d: d[:-1], "size"),
    (lambda d: d + b"\0", "size"),
    (lambda d: _resealed(b"XMBF" + d[4:]), "magic"),
    (lambda d: _resealed(d[:4] + struct.pack("<H", 1) + d[6:]), "version"),
    (lambda d: _resealed(d[:6] + struct.pack("<H", 9) + d[8:]), "kind"),
    (lambda d: _resealed(d[:24] + struct.pack("<d", float("nan")) + d[32:]), "nonfinite"),
    (lambda d: d[:164] + struct.pack("<I", zlib.crc32(d[:164]) ^ 1), "checksum"),
])
def test_refusals_name_their_reason(edit, reason):
    with pytest.raises(frames.FrameError) as err:
        frames.decode(edit(_frame(1)))
    assert err.value.reason == reason


# -- fault detection ----------------------------------------------------------------------------
@pytest.fixture
def board_link():
    """A UdpBoard opened towards a port nobody serves; datagrams are fed to it directly."""
    udp = UdpBoard(board_port=9)     # discard port: the hello goes nowhere
    udp.open(RTP1, HardwareConfig())
    try:
        yield udp
    finally:
        udp.close()


def test_lost_duplicated_out_of_order_and_corrupted_frames_are_counted(board_link):
    udp = board_link
    arrivals = [(0, 0), (1, 1), (2, 2), (2, 2), (1, 3), (5, 5), (6, 6)]  # (seq, period arrived)
    delivered = []
    for seq, period in arrivals:
        sample = udp.accept(_frame(seq), 10.0 + period * T_S)
        delivered.append(None if sample is None else sample.seq)
    corrupt = bytearray(_frame(7))
    corrupt[30] ^= 1
    assert udp.accept(bytes(corrupt), 10.0 + 7 * T_S) is None
    assert udp.accept(_frame(8, kind=frames.KIND_COMMAND), 10.0 + 8 * T_S) is None
    assert delivered == [0, 1, 2, None, None, 5, 6]
    assert udp.transport_faults() == {"lost": 2, "late": 0, "duplicated": 1, "out_of_order": 1,
                                      "corrupted": 2}
    assert udp.corrupted_reasons == {"checksum": 1, "kind": 1}


def test_late_frames_are_delivered_and_counted_against_the_board_clock(board_link):
    udp = board_link
    # on time with a constant transport delay of 0.1 ms, then one frame 0.3 ms late (> T_S / 2
    # = 0.25 ms), then on time again, and one 0.2 ms late (within the budget)
    extra = {5: 3e-4, 8: 2e-4}
    for seq in range(12):
        sample = udp.accept(_frame(seq), 10.0 + seq * T_S + 1e-4 + extra.get(seq, 0.0))
        assert sample is not None and sample.seq == seq
    assert udp.transport_faults()["late"] == 1
    assert udp.transport_faults()["lost"] == 0


def test_the_due_time_follows_a_step_of_the_board_clock_within_two_blocks(board_link):
    """A board whose clock steps 3 ms later (the emulator's, stretched over its own computing)
    is late against the old offset for at most 2 `OFFSET_FRAMES` frames; after that the due
    time of the next sample is the new one, jitter below the earliest arrival not included."""
    udp, n = board_link, udp_module.OFFSET_FRAMES
    rng = np.random.default_rng(4)
    for seq in range(4 * n):
        step = 3e-3 if seq >= n // 2 else 0.0
        udp.accept(_frame(seq), 10.0 + seq * T_S + 1e-4 + step + rng.uniform(0.0, 5e-5))
        if seq == n // 2 - 1:
            assert udp.sample_due_s(seq + 1) == pytest.approx(10.0 + (seq + 1) * T_S + 1e-4,
                                                              abs=5e-5)
    assert 0 < udp.transport_faults()["late"] <= 2 * n
    assert udp.sample_due_s(4 * n) == pytest.approx(10.0 + 4 * n * T_S + 3.1e-3, abs=5e-5)


def test_a_read_that_times_out_is_late(board_link):
    assert board_link.read_raw(timeout_s=0.0) is None
    assert board_link.transport_faults()["late"] == 0, "a poll that finds nothing is not late"
    assert board_link.read_raw(timeout_s=0.001) is None
    assert board_link.transport_faults()["late"] == 1


def test_injected_datagrams_over_the_socket(board_link):
    """The same faults through the real socket: a sender replays, reorders and corrupts."""
    udp = board_link
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        corrupt = bytearray(_frame(4))
        corrupt[100] ^= 0xFF
        for data in (_frame(0), _frame(1), _frame(1), _frame(0), bytes(corrupt), b"hello",
                     _frame(6)):
            sender.sendto(data, (LOOPBACK, udp.host_port))
        got = []
        while (not got or got[-1] != 6) and (sample := udp.read_raw(timeout_s=5.0)) is not None:
            got.append(sample.seq)
    finally:
        sender.close()
    assert got == [0, 1, 6]
    faults = udp.transport_faults()
    assert (faults["duplicated"], faults["out_of_order"], faults["corrupted"], faults["lost"]) \
        == (1, 1, 2, 4)


# -- the board emulator -------------------------------------------------------------------------
@pytest.fixture
def stepped():
    """A board emulator in test mode in this process, and the host's Hardware over UDP."""
    board = BoardEmulator(RTP1, HardwareConfig(), step_mode=True, seed=5)
    hw = Hardware(UdpBoard(board.port))
    try:
        hw.configure(RTP1, HardwareConfig(watchdog_s=0.002, landing_s=0.005), LANDING)
        yield board, hw
    finally:
        hw.close()
        board.close()


def _exchange(board, hw, timeout_s=5.0):
    board.poll()
    reading = None
    for _ in range(100):    # bounded: a datagram on loopback is there after one wait
        reading = hw.read(timeout_s)
        if reading is not None:
            return reading
        board.poll()
    raise AssertionError("no sample from the board")


def test_stepped_board_is_the_plant_sample_for_sample(stepped):
    board, hw = stepped
    first = _exchange(board, hw)              # the hello: sample 0
    assert first.seq == 0 and first.status & frames.STATUS_STEP_MODE
    hw.enable()
    board.poll()
    reference = Plant(RTP1, PlantOptions(seed=5))
    rng = np.random.default_rng(2)
    reading = first
    for k in range(100):
        assert_array_equal(reading.gaps_m, reference.sample())
        i_ref = holding_currents(RTP1) + rng.normal(0.0, 0.5, 10)
        hw.write(i_ref, k)
        reference.step(i_ref)
        reading = _exchange(board, hw)
        assert reading.seq == k + 1
        assert reading.status & frames.STATUS_ENABLED
    assert_array_equal(board.plant.x, reference.x)
    assert_array_equal(reading.currents_a, reference.coil_current)
    assert hw.fault_report().sensor_faults == 0


def test_board_watchdog_lands_then_disables_and_an_enable_edge_rearms(stepped):
    board, hw = stepped
    udp = hw.driver
    _exchange(board, hw)
    hw.enable()
    board.poll()
    hw.write(holding_currents(RTP1), 0)
    reading = _exchange(board, hw)
    statuses = []
    for _ in range(board.watchdog_samples + board.landing_samples + 1):
        udp.request_tick()                    # a board period without a new reference
        board.poll()
        raw = udp.read_raw(timeout_s=5.0)
        statuses.append(raw.status)
    landing = [bool(s & frames.STATUS_WATCHDOG_LANDING) for s in statuses]
    assert landing.index(True) == board.watchdog_samples
    assert statuses[-1] & frames.STATUS_WATCHDOG_OFF and not statuses[-1] & frames.STATUS_ENABLED
    assert board.counts["watchdog_trips"] == 1
    assert_allclose(board.plant.i_applied, LANDING)   # one sample of delay in test mode
    udp.request_tick()
    board.poll()
    udp.read_raw(timeout_s=5.0)
    assert_allclose(board.plant.i_applied, 0.0)
    # a new reference with the host's enable bit still set: no edge, the board stays off
    udp.write_raw(reading.seq + 100, holding_currents(RTP1))
    board.poll()
    assert board.watchdog == "off" and not board.enabled
    udp.set_enabled(False)
    udp.set_enabled(True)
    board.poll()
    assert board.watchdog == "ok" and board.enabled


def test_board_clamps_references_beyond_the_current_limit(stepped):
    board, hw = stepped
    udp = hw.driver
    _exchange(board, hw)
    hw.enable()
    board.poll()
    udp.write_raw(0, 3.0 * RTP1.current_limit_a)   # past the host's clamp, straight to the board
    board.poll()
    reading = udp.read_raw(timeout_s=5.0)
    assert reading.status & frames.STATUS_CLAMPED
    assert_allclose(board.current_a, RTP1.current_limit_a)


def test_board_emulator_process_steps_on_request_and_reports():
    proc, port = emulator.spawn("rtp1", step_mode=True, seed=1)
    try:
        hw = Hardware(UdpBoard(port))
        hw.configure(RTP1, HardwareConfig(), LANDING)
        try:
            reading = None
            for _ in range(20):          # bounded: the hello may precede the board's socket
                reading = hw.read(timeout_s=0.5)
                if reading is not None:
                    break
                hw.driver.hello()
            assert reading is not None and reading.seq == 0
            hw.enable()
            for k in range(200):
                hw.write(holding_currents(RTP1), k)
                reading = hw.read(timeout_s=5.0)
                assert reading is not None and reading.seq == k + 1
            # open loop the rotor does not stay (the magnets' negative stiffness); the coils
            # carry what was written
            assert_allclose(reading.currents_a, holding_currents(RTP1), rtol=1e-6, atol=1e-9)
        finally:
            hw.close()
    finally:
        summary = emulator.stop(proc)
    assert proc.returncode == 0
    assert summary["periods"] == 200 and summary["step_mode"]
    assert summary["corrupted_commands"] == 0


# -- the free-running board's clock, driven here period by period -------------------------------
def _command(board, seq, current):
    """A command frame answering sample `seq`, handled by the board as its socket would."""
    board.handle(frames.encode(frames.KIND_COMMAND, seq, seq * T_S, None,
                               board.calibration.currents_raw(current), frames.COMMAND_ENABLE),
                 (LOOPBACK, 9))


@pytest.fixture
def free_running():
    board = BoardEmulator(RTP1, HardwareConfig(), seed=5)
    yield board
    board.close()


def test_free_running_board_acts_on_a_reference_from_the_next_sample_instant(free_running):
    """The answer to sample k, received during period k, acts over [t_k+1, t_k+2] (the model's
    one sample of computation delay, as the README's timing requirements say); a period
    without a new reference carries the previous one a period longer.  A table started
    levitating steps once per answer to its newest sample for its first `START_STEPS` answers
    (a repeated answer steps nothing), then runs on its clock.  Integrated ahead (right after an
    instant's sample, as the free-running clock does) or at the next instant, the samples are
    the same."""
    board = free_running
    reference = Plant(RTP1, PlantOptions(seed=5))
    held = holding_currents(RTP1)
    for k in range(emulator.START_STEPS):
        assert board.stepping and board.seq == k
        _command(board, board.seq, held)
        if k == 2:
            _command(board, board.seq - 1, held)     # repeated: its sample sent again
        reference.step(held)
        assert_array_equal(board.plant.sample(), reference.sample())
    assert not board.stepping and board.seq == emulator.START_STEPS
    rng = np.random.default_rng(1)
    current = held
    for k in range(60):
        if k % 7 != 3:                        # every 7th period without a new reference
            current = held + rng.normal(0.0, 0.3, 10)
            _command(board, board.seq, current)
        board.period()
        reference.step(current)
        assert_array_equal(board.plant.sample(), reference.sample())
        if k % 2 == 0:                        # the next period integrated ahead
            board.integrate_ahead()
    assert_array_equal(board.plant.x, reference.x)


def test_a_two_sample_board_is_the_one_sample_board_answered_a_period_later():
    """With ``table.command_delay_samples`` d = 2 the answer to sample k acts over
    [t_k+2, t_k+3]: the board's samples are those of the one-sample board (same seed) that gets
    each reference one period later, a period without a new one included.  An answer that
    arrives after the instant it was due at is late, and that instant had none fresh."""
    one = BoardEmulator(RTP1, HardwareConfig(), seed=5)
    two = BoardEmulator(rtp1_with_delay(2), HardwareConfig(), seed=5)
    try:
        held = holding_currents(RTP1)
        for _ in range(emulator.START_STEPS):           # their starts: a step per answer
            for board in (one, two):
                _command(board, board.seq, held)
        assert not one.stepping and not two.stepping
        rng = np.random.default_rng(2)
        before = held
        for k in range(60):
            current = held + rng.normal(0.0, 0.3, 10)
            if k % 7 != 3:                              # every 7th period without a new one
                _command(two, two.seq, current)
            if (k - 1) % 7 != 3:
                _command(one, one.seq, before)
            before = current if k % 7 != 3 else before
            one.period()
            two.period()
            assert_array_equal(two.plant.sample(), one.plant.sample())
        assert two.counts["late_commands"] == 0
        seq = two.seq
        two.send_sample()                               # (to the discard port) its send time
        two.period()
        missing = two.counts["command_missing"]
        two.period()                                    # the answer to `seq` was due here
        assert two.counts["command_missing"] == missing + 1
        _command(two, seq, held)
        assert two.counts["late_commands"] == 1
        two.period()                                    # it acts from the next instant
        assert two.drive_seq == seq
    finally:
        one.close()
        two.close()


def test_a_board_refuses_a_delay_below_one_sample():
    with pytest.raises(ValueError, match="command_delay_samples must be >= 1"):
        BoardEmulator(rtp1_with_delay(0), HardwareConfig())


def test_a_free_running_board_says_which_reference_drove_each_period(free_running):
    """Each sample carries the seq of the command whose references drove the coils over the
    period before it (`ref_seq`), checked against what the plant integrated with: the answer
    to k - 2 at sample k while the answers come in time, the older one again after an answer
    that came late, -1 before the first one, -2 while the board's watchdog drives its landing
    currents, -1 once it has disabled the amplifiers."""
    board = free_running
    held = holding_currents(RTP1)
    sent = {}
    rng = np.random.default_rng(3)
    reports = []
    for k in range(emulator.START_STEPS + 60):
        stepping = board.stepping                 # its start: a step per answer
        late = not stepping and k % 4 == 0
        seq = board.seq
        sent[seq] = held + rng.normal(0.0, 0.3, 10)
        if not late:
            _command(board, seq, sent[seq])
        if not stepping:
            board.period()
        if late:                              # after the board's next period began
            _command(board, seq, sent[seq])
        reports.append((board.seq, board.applied_seq))
        if board.applied_seq >= 0:
            assert_allclose(board.plant.i_applied, sent[board.applied_seq], atol=1e-12)
        else:
            assert k == 0 and board.applied_seq == -1
    assert all(r == k - 2 for k, r in reports[1:emulator.START_STEPS])
    tail = reports[emulator.START_STEPS + 2:]
    assert sum(r == k - 2 for k, r in tail) > 30 and sum(r == k - 3 for k, r in tail) > 10
    assert all(r in (k - 2, k - 3) for k, r in tail)
    states = []
    for _ in range(board.watchdog_samples + board.landing_samples + 4):   # the host is gone
        board.period()
        states.append((board.watchdog, board.applied_seq))
        if board.watchdog == "landing" and board.applied_seq == -2:
            assert_allclose(board.plant.i_applied, board.landing_a, atol=1e-12)
    assert ("landing", -2) in states and states[-1] == ("off", -1)
    assert_array_equal(board.plant.i_applied, np.zeros(10))


def test_a_free_running_board_times_a_reference_by_its_arrival_not_by_its_read(free_running):
    """The free-running board reads its socket at its sample instants only (a wake-up on each
    reference put it on the host's core); the round trip is still sample sent -> reference
    arrived, by the kernel's receive time: not later than the host's send returned."""
    board = free_running
    host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        host.bind((LOOPBACK, 0))
        board.peer = host.getsockname()
        board.send_sample()
        seq = frames.decode(host.recv(2 * frames.FRAME_SIZE)).seq
        host.sendto(frames.encode(frames.KIND_COMMAND, seq, seq * T_S, None,
                                  board.calibration.currents_raw(holding_currents(RTP1)),
                                  frames.COMMAND_ENABLE), (LOOPBACK, board.port))
        answered = time.monotonic() - board.sent_at[seq % len(board.sent_at)]
        time.sleep(0.05)                          # the board reads it later
        read = time.monotonic() - board.sent_at[seq % len(board.sent_at)]
        board.poll()
        assert board.command_seq == seq and len(board.round_trip_s) == 1
        assert 0.0 < board.round_trip_s[0] <= answered + 1e-4 < read, (board.round_trip_s,
                                                                          answered, read)
    finally:
        host.close()


class _Clock:
    """A test's own clock for `BoardEmulator.run`: sleeping moves it on, and so does each
    reading, by 1 us (what the board's spin before its instants waits for)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def test_a_free_running_board_stretches_its_clock_over_its_own_computing_only(free_running):
    """A period the plant model takes longer than T_S to compute (bearing contacts: 1-30 ms
    here) stretches the board's clock by the excess: the next instant comes when it ends, with
    nothing integrated late to catch up (a real board computes no plant). A stall of the board's process
    elsewhere does not: the periods it missed are integrated and sent at once, late. On the
    test's own clock (`_Clock`): the model's 4 ms and the stall's 4 ms are steps of that clock."""
    board, clock = free_running, _Clock()
    for _ in range(emulator.START_STEPS):     # its start: a step per answer, then the clock
        _command(board, board.seq, holding_currents(RTP1))
    starts = []
    period, step, poll = board.period, board.plant.step, board.poll

    def timed_period():
        starts.append(clock.now)
        period()

    def slow_step(*args, **kwargs):           # the plant's period after instant 10 takes 4 ms
        if len(starts) == 11:
            clock.sleep(0.004)
        step(*args, **kwargs)

    board.period, board.plant.step = timed_period, slow_step
    board.run(lambda: len(starts) >= 30, clock, clock.sleep)
    gaps = np.diff(starts)
    assert gaps[10] == pytest.approx(0.004, abs=5e-5), gaps     # at the end of the slow one
    assert np.abs(np.delete(gaps, 10) - T_S).max() < 5e-5, gaps
    assert board.counts["missed_periods"] == 0 and board.counts["stretched_periods"] == 1
    assert board.counts["stretched_s"] == pytest.approx(0.004 - T_S, abs=5e-5)

    stalled = []

    def stalled_poll():                       # the process stalls 4 ms once, not the plant
        if len(starts) == 40 and not stalled:
            stalled.append(clock.now)
            clock.sleep(0.004)
        poll()

    board.plant.step, board.poll = step, stalled_poll
    board.run(lambda: len(starts) >= 60, clock, clock.sleep)
    # (in the spin before instant 40) the instant 3.5 ms late: its 7 missed periods and its
    # own at once
    assert board.counts["missed_periods"] == 7 and board.counts["stretched_periods"] == 1
    assert 0.004 < starts[40] - starts[39] < 0.004 + T_S
    assert np.diff(starts[40:48]).max() < 5e-5


def test_a_free_running_board_started_landed_has_settled_on_its_bearings():
    """At power-up the rotor rests: on the lower bearings, and pulled onto the radial ones by
    the magnets (the slide's contact events happen before the clock runs).  The test mode keeps
    the simulator's landed pose, sample for sample."""
    settled = BoardEmulator(RTP1, HardwareConfig(), landed=True)
    stepped = BoardEmulator(RTP1, HardwareConfig(), landed=True, step_mode=True)
    try:
        plant = settled.plant
        assert np.all(np.abs(plant.dq) < 1e-6), plant.dq
        assert plant.q[2] == pytest.approx(RTP1.landed_q_m[2], abs=2e-6)
        assert np.all(np.abs(plant.q[:2]) > 0.5 * RTP1.clearance_q_m[:2]), plant.q
        reference = Plant(RTP1, PlantOptions(seed=0))
        reference.reset(landed=True)
        assert_array_equal(stepped.plant.x, reference.x)
    finally:
        settled.close()
        stepped.close()
