"""The actuator side of the loop, composed once (no rclpy): allocation, landing currents and the
controller watchdog.

`ActuatorSide` is what the ``actuators`` node runs and what every offline loop (`amb_loop`)
runs, per sample k::

    on_position(k, q)            -> landing currents while the controller is silent, else None
    on_command(k, F_q, landing)  -> i_ref (10,) for sample k, or None (no answer)

The current for command k is allocated at the pose of position sample k (the one the command was
computed from), kept by sequence number, whichever of the two messages arrives first.

Watchdog: once armed by the first command, a position sample more than `timeout_samples` past
the newest command means the controller is silent: the open-loop landing currents
(`LandingCurrents`) take over. Silence is counted in samples, never on a wall clock: in lockstep
the samples stop while a node stalls, so a stall is not a fault there. A command whose
``landing`` flag is set (the controller no longer trusts its estimate) starts them as well.
While they run, every position sample is answered with them (whatever the controller does with
the sample) and commands that still ask for them get no answer of their own; a command without
the flag hands the coils back to the controller.

Hand-over: the landing currents start from the force that held the rotor, the mean command of the
last `HOLD_BLOCK_SAMPLES` samples the rotor levitated within `HOLD_BAND` of the z clearance of
q = 0 (`hold_force_q`; the model's holding force until there is one).

A failed coil pair (README "A failed coil pair"): ``on_currents(k, i_meas)`` with the currents
the amplifiers measured at sample k feeds the current residual (`CoilMonitor`); a pair found
failed is left out of the allocation from the next command on (minimum norm over the others,
current limits respected, its measured current's force accounted for), and `coil_health` says
whether the others can still hold the table (`force_envelope`); the controller lands it if not.
"""

from __future__ import annotations

import numpy as np

from amb_model import TableModel, holding_force_q
from amb_msgs_py.sequence import Arrival, SequenceMonitor

from .coil_fault import CoilFaultSettings, CoilHealth, CoilMonitor, force_envelope
from .core import ActuatorAllocator
from .landing import LandingCurrents

__all__ = ["BACK", "ActuatorSide"]

#: `ActuatorSide.on_command`'s note when commands take over from the landing currents again
BACK = "commands are back: following the controller again"

_POSES_KEPT = 8  # position samples kept by seq for the allocation of their command
#: Commands averaged into the holding force the landing currents start from (32 ms at 2 kHz:
#: many periods of the loop's noise, short against a workpiece change).
HOLD_BLOCK_SAMPLES = 64
#: |z| within this share of the z clearance counts as levitating at q = 0 for that mean.
HOLD_BAND = 0.1


class ActuatorSide:
    """Allocator + landing currents + controller watchdog (module docstring).

    Parameters
    ----------
    model : TableModel
        With the workpiece the table carries (sizes the landing currents).
    timeout_samples : int
        Position samples without a newer command before the controller counts as silent.
    linear : bool
        Linear current law i = F_A / k_i (the ideal plant (16)) instead of inverting (8).
    """

    def __init__(self, model: TableModel, timeout_samples: int = 4, *, linear: bool = False,
                 coil_fault_settings: CoilFaultSettings | None = None):
        if int(timeout_samples) < 1:
            raise ValueError(f"timeout_samples: expected >= 1, got {timeout_samples!r}")
        self.allocator = ActuatorAllocator(model, linear=linear)
        self.coil_monitor = CoilMonitor(model, coil_fault_settings)
        self.coil_health = CoilHealth()
        self._model = model
        self.landing = LandingCurrents(model)
        self.timeout_samples = int(timeout_samples)
        self.sequence = SequenceMonitor()
        self.counts: dict[str, int] = {}
        self.landing_since: int | None = None   # seq at which the landing currents started
        self.asked = False                      # ... because the controller asked for them
        self.last_currents: np.ndarray | None = None
        self.saturated = np.zeros(10, bool)
        self._none_saturated = bytes(self.allocator.force_pair_n.size)   # all False
        self._poses: dict[int, np.ndarray] = {}
        self._q = np.zeros(5)
        self._position_seq = -1
        self._command_seq = -1
        self._hold_sum = np.zeros(5)
        self._forget_hold(model)
        self._last_f_q = np.zeros(5)                    # the newest command applied

    @property
    def landing_active(self) -> bool:
        return self.landing_since is not None

    def set_model(self, model: TableModel) -> None:
        """The workpiece changed: allocation and landing currents for the new weight."""
        self._model = model
        self.allocator.set_model(model)
        if self.coil_health.failed:
            self.allocator.set_failed(model, self.coil_health.failed_pairs)
        self.landing = self.landing.replaced(model)
        self._forget_hold(model)   # the mean was of the old weight

    def _forget_hold(self, model: TableModel) -> None:
        """No holding-force mean (yet) for `model`'s weight."""
        self._hold_z_m = HOLD_BAND * float(model.clearance_q_m[2])
        self._hold_sum[:] = 0.0
        self._hold_n = 0
        self.hold_force_q: np.ndarray | None = None   # mean command levitating near q = 0

    def _mean_hold(self, f_q, q) -> None:
        """Adds command f_q at pose q to the holding-force mean (contiguous blocks near q = 0)."""
        if -self._hold_z_m < q[2] < self._hold_z_m:
            self._hold_sum += f_q
            self._hold_n += 1
            if self._hold_n == HOLD_BLOCK_SAMPLES:
                self.hold_force_q = self._hold_sum / HOLD_BLOCK_SAMPLES
                self._hold_sum[:] = 0.0
                self._hold_n = 0
        elif self._hold_n:
            self._hold_sum[:] = 0.0
            self._hold_n = 0

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def _landing_currents(self, seq: int) -> np.ndarray:
        elapsed = (seq - self.landing_since) * self.landing.model.sample_time_s
        self.last_currents = self.landing.current_ref(max(elapsed, 0.0))
        self.coil_monitor.sent(seq, self.last_currents)
        return self.last_currents

    def _start_landing(self, seq: int, why: str, asked: bool) -> str:
        if self.hold_force_q is not None:
            # a silent controller's last command was held for the samples after it: the
            # landing starts with the pulse that takes its push back out of the rotor
            held = 0 if asked else max(seq - self._command_seq - 1, 0)
            self.landing = self.landing.replaced(
                hold_force_q=self.hold_force_q, kick_q=self._last_f_q - self.hold_force_q,
                kick_s=held * self.landing.model.sample_time_s)
        self.landing_since = seq
        self.asked = asked
        self._count("landing_currents")
        return why

    def _watchdog(self, seq: int) -> str | None:
        if (not self.landing_active and self._command_seq >= 0
                and seq > self._command_seq + self.timeout_samples):
            return self._start_landing(
                seq, f"no command for {seq - self._command_seq} samples", asked=False)
        return None

    def on_position(self, seq: int, q) -> tuple[np.ndarray | None, str | None]:
        """Position sample `seq`. Returns (landing currents or None, reason if the watchdog
        fired now)."""
        seq = int(seq)
        fired = self._watchdog(seq)
        if seq > self._position_seq:
            self._position_seq = seq
            # a copy of the caller's array (ndarray.copy costs a third of np.array)
            self._q = (q.copy() if type(q) is np.ndarray and q.dtype == np.float64
                       else np.array(q, dtype=float))
            poses = self._poses
            poses[seq] = self._q
            if len(poses) > _POSES_KEPT:
                # seqs enter in increasing order: the first key is the oldest (no min())
                del poses[next(iter(poses))]
        if self.landing_active:
            return self._landing_currents(seq), fired
        return None, fired

    def check_silence(self, expected_seq: int) -> tuple[np.ndarray | None, str | None]:
        """The own sample clock says sample `expected_seq` is due and nothing came (realtime):
        the same watchdog as `on_position`, and the landing currents for that sample."""
        fired = self._watchdog(int(expected_seq))
        if self.landing_active:
            return self._landing_currents(int(expected_seq)), fired
        return None, fired

    def on_command(self, seq: int, f_q, landing: bool = False) -> tuple[np.ndarray | None, str]:
        """Command of sample `seq`. Returns (i_ref (10,) or None for no answer, note) where the
        note says what changed ("" if nothing)."""
        seq = int(seq)
        arrival = self.sequence.check(seq)
        self._command_seq = max(self._command_seq, seq)
        note = ""
        if arrival is Arrival.OUT_OF_ORDER:
            self._count("command_out_of_order")
            return None, note
        if arrival is Arrival.REPEATED:
            return self.last_currents, note
        if landing:
            if self.landing_active:  # answered on the position samples (the same fall goes on)
                self.asked = True
                return None, note
            note = self._start_landing(seq, "the controller asks for them", asked=True)
            return self._landing_currents(seq), note
        if self.landing_active:
            self.landing_since = None
            self.asked = False
            self._count("controller_back")
            note = BACK
        q = self._poses.get(seq)
        if q is None:  # the command overtook its position sample: the newest pose
            self._count("pose_not_matched")
            q = self._q
        if self.allocator.failed:
            currents, self.saturated = self.allocator.currents_with_failed(
                f_q, q, self.coil_monitor.current_a)
        else:
            currents, self.saturated = self.allocator.currents(f_q, q)
        self.coil_monitor.sent(seq, currents)
        self._mean_hold(f_q, q)
        self._last_f_q[:] = f_q
        # any coil saturated: the bytes of the bool array against all-false (a numpy
        # reduction costs twenty times as much)
        if self.saturated.tobytes() != self._none_saturated:
            self._count("current_saturated")
        self.last_currents = currents
        return currents, note

    # -- a failed coil pair (module docstring) -----------------------------------------------------
    def on_currents(self, seq: int, i_meas, ref_seq: int | None = None) -> CoilHealth | None:
        """Currents M1..M10 (A) the amplifiers measured at sample `seq` (and the seq of the
        reference they followed before it, where the plant says; `CoilMonitor.measured`).
        Returns the new `coil_health` when a pair was found failed at this sample, else None."""
        new = self.coil_monitor.measured(seq, i_meas, ref_seq)
        if not new:
            return None
        monitor = self.coil_monitor
        failed = tuple(sorted(monitor.failed.items()))
        pairs = tuple(j for j, _ in failed)
        self.allocator.set_failed(self._model, pairs)
        self.landing = self.landing.replaced(failed_pairs=pairs)   # if they are needed later
        hold = self.hold_force_q if self.hold_force_q is not None else holding_force_q(self._model)
        possible, uncontrollable, share = force_envelope(
            self._model, pairs, monitor.current_a, hold, monitor.settings.hold_share)
        names = self._model.actuator_names
        what = ", ".join(f"{names[j]} {'open circuit' if kind == 'open' else 'stuck current'}"
                         f" ({monitor.current_a[j]:.1f} A)" for j, kind in failed)
        if uncontrollable:
            why = f"{', '.join(uncontrollable)} no longer controllable"
        elif not possible:
            why = (f"the other {10 - len(pairs)} pairs cannot hold the table within "
                   f"{monitor.settings.hold_share:.0%} of their force range")
        else:
            why = (f"{10 - len(pairs)} pairs carry it, the holding force takes {share:.0%} of "
                   f"the most loaded one's range")
        self.coil_health = CoilHealth(failed=failed, levitation_possible=possible,
                                      uncontrollable=uncontrollable,
                                      reason=f"{what}: {why}", seq=int(seq))
        self._count("coil_failed")
        return self.coil_health
