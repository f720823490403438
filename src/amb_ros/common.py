"""What the four node adapters share: QoS, diagnostics, loop statistics, publisher pinning,
entry-point main."""

from __future__ import annotations

import collections
import contextlib
import signal
import struct
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from amb_ros.executor import ControlLoop

# Control path: reliable (lockstep must lose nothing) and shallow (a late sample is useless).
CONTROL_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
# ... and its publishers keep a deeper history (0.5 s at 2 kHz): a reliable reader that falls a
# few ms behind (`ros2 topic echo`, a recorder on a busy machine) gets every sample repeated
# instead of a "message lost"; keep-last never holds the writer back, and the control
# subscriptions still queue only the last 5.
CONTROL_PUBLISHER_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                                   reliability=ReliabilityPolicy.RELIABLE)
# Monitoring topics (state, truth): reliable, so recorders and best-effort tools both match;
# keep-last, so a slow subscriber never holds the publisher back; deep (0.5 s of truth at
# 2 kHz), so that a recorder a few ms behind still gets every sample repeated.
MONITOR_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
# State a late joiner must see at once (machine state, workpiece): the last message is kept.
LATCHED_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DEFAULT_NAMESPACE = "amb"
STEADY = Clock(clock_type=ClockType.STEADY_TIME)
_SMALLEST_NORMAL = float(np.finfo(np.float64).tiny)  # 2.2e-308


def flush_subnormals(values: np.ndarray) -> np.ndarray:
    """``values`` with every subnormal element (0 < |x| < 2.2e-308) set to 0, in place.

    A value that decays towards zero by a constant factor per sample (a filter's state, a
    shaped reference) ends as a subnormal where rounding holds it: 0.975 x rounds back to x
    below 20 ulp, so 1.0e-322 stays for ever.  Published, it reads as -1.0e-322 where 0 is
    meant; every element that small means zero.
    """
    values[np.abs(values) < _SMALLEST_NORMAL] = 0.0
    return values


class DeferredWork:
    """Work of a realtime node that must not hold up its control path: log lines (rclpy's
    logger took 0.38 ms p50 per line and up to 19 ms here, console and /rosout) and event-log
    records (a file append), asked for by a per-sample callback at a state change. Queued and
    done in the loop's next turn of the other entities (a timer every `period_s` on the steady
    clock, at most `per_turn` items a turn, so the turn stays short); done at once in lockstep
    (`realtime` False), where a sample waits for its answer anyway.

    Each item is a callable without arguments: a log call in a lambda keeps its own call site
    (rclpy refuses a second severity at one call site). At most `limit` items wait; beyond,
    the oldest are dropped and counted (`dropped`). :meth:`run_all` (before the node goes)
    leaves nothing behind."""

    def __init__(self, node: Node, realtime: bool, period_s: float = 0.01, per_turn: int = 8,
                 limit: int = 1000):
        self.realtime = bool(realtime)
        self.dropped = 0
        self._queue: collections.deque = collections.deque(maxlen=limit)
        self._per_turn = per_turn
        self._timer = None
        if self.realtime:   # armed only while work waits: an idle one would take a timer's
            # place in every bounded turn (the status line's 1 s timer came 3.8 s late)
            self._timer = node.create_timer(period_s, self.run, clock=STEADY)
            self._timer.cancel()

    def call(self, work: Callable[[], object]) -> None:
        if not self.realtime:
            work()
            return
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append(work)
        if self._timer.is_canceled():
            self._timer.reset()

    def run(self, items: int | None = None) -> None:
        """Up to `items` (default `per_turn`) of the waiting work, oldest first."""
        queue = self._queue
        for _ in range(self._per_turn if items is None else items):
            if not queue:
                break
            queue.popleft()()
        if not queue and self._timer is not None:
            self._timer.cancel()

    def run_all(self) -> None:
        self.run(len(self._queue))


class LoopStatistics:
    """Rate, per-sample compute time (p50/p99 over a window) and fault counters of one node."""

    def __init__(self, window: int = 4000):
        self._compute = np.zeros(window)
        self._n = 0
        self.samples = 0
        self.counters: dict[str, int] = {}
        self._rate_t0 = time.monotonic()
        self._rate_n0 = 0
        self.rate_hz = 0.0

    def record_compute(self, seconds: float) -> None:
        self._compute[self._n % self._compute.size] = seconds
        self._n += 1
        self.samples += 1

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def compute_percentiles_us(self) -> tuple[float, float]:
        """p50, p99 (us) of the window: numpy's default (linear) percentile, from one
        partition (np.percentile took about 0.1 ms for 4,000 values here, in the idle time of
        a realtime period)."""
        if self._n == 0:
            return float("nan"), float("nan")
        window = self._compute[:min(self._n, self._compute.size)]
        last = window.size - 1
        ranks = [(q * last, int(q * last)) for q in (0.5, 0.99)]
        kth = sorted({k for _, lo in ranks for k in (lo, min(lo + 1, last))})
        part = np.partition(window, kth)
        return tuple(1e6 * float(part[lo] + (part[min(lo + 1, last)] - part[lo]) * (r - lo))
                     for r, lo in ranks)

    def update_rate(self) -> float:
        now = time.monotonic()
        dt = now - self._rate_t0
        if dt > 0:
            self.rate_hz = (self.samples - self._rate_n0) / dt
        self._rate_t0, self._rate_n0 = now, self.samples
        return self.rate_hz

    def key_values(self) -> list[tuple[str, str]]:
        """(key, value) of a diagnostic status: rate, samples, compute p50 / p99, counters."""
        p50, p99 = self.compute_percentiles_us()
        return [("rate_hz", f"{self.update_rate():.1f}"), ("samples", str(self.samples)),
                ("compute_p50_us", f"{p50:.1f}"), ("compute_p99_us", f"{p99:.1f}"),
                *((k, str(v)) for k, v in sorted(self.counters.items()))]


def _cdr_string(out: bytearray, text: str) -> None:
    data = text.encode()
    out += bytes(-len(out) % 4)               # uint32 length, 4-aligned after the header
    out += struct.pack("<I", len(data) + 1)
    out += data
    out += b"\0"


def diagnostic_array_cdr(stamp_ns: int, statuses) -> bytes:
    """A ``diagnostic_msgs/DiagnosticArray`` as rclpy serialises it (CDR, little endian), built
    from `statuses`: ``(level, name, message, hardware_id, [(key, value), ...])`` each, level
    a DiagnosticStatus constant (bytes) or an int; the header's stamp from `stamp_ns`, its
    frame_id empty. (The message objects and rclpy's serialisation of them took 0.14-0.18 ms
    per node in the realtime composed process, where they run once a second with cold caches;
    these bytes about 0.05.)"""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    out = bytearray(b"\0\x01\0\0")             # encapsulation: CDR, little endian
    out += struct.pack("<iI", sec, nanosec)
    _cdr_string(out, "")                      # header.frame_id
    out += bytes(-len(out) % 4)
    out += struct.pack("<I", len(statuses))
    for level, name, message, hardware_id, values in statuses:
        out += level if isinstance(level, bytes) else bytes((level,))
        for text in (name, message, hardware_id):
            _cdr_string(out, text)
        out += bytes(-len(out) % 4)
        out += struct.pack("<I", len(values))
        for key, value in values:
            _cdr_string(out, key)
            _cdr_string(out, value)
    return bytes(out)


class Diagnostics:
    """Publishes ``/diagnostics`` once per `period_s` of steady time for one node; `status`, if
    given, returns ``(level, message, [(key, value), ...])`` (level: a DiagnosticStatus
    constant).

    In three steps a third of the period apart, each a turn of the loop's timers of its own:
    the node's statistics (and the stamp), then its status and the message's bytes, then the
    publish. In the realtime composed process each step took 0.1-0.2 ms, the whole 0.3-0.46
    ms (code run once a second is cold there: 3-8x what it costs in a loop), and such a job
    started late in a period's idle time made a late sample."""

    STEPS = 3

    def __init__(self, node: Node, stats: LoopStatistics,
                 status: Callable[[], tuple[bytes, str, list[tuple[str, str]]]] | None = None,
                 period_s: float = 1.0):
        self._node = node
        self._stats = stats
        self._status = status
        self._name = node.get_fully_qualified_name()
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._step = 0
        self._stamp_ns = 0
        self._values: list[tuple[str, str]] = []
        self._data = b""
        self._timer = node.create_timer(period_s / self.STEPS, self.step, clock=STEADY)

    def step(self) -> None:
        """The next of the three steps (the class docstring)."""
        step, self._step = self._step, (self._step + 1) % self.STEPS
        if step == 0:
            self._stamp_ns = self._node.get_clock().now().nanoseconds
            self._values = self._stats.key_values()
        elif step == 1:
            level, message, extra = (self._status() if self._status
                                     else (DiagnosticStatus.OK, "running", []))
            self._data = diagnostic_array_cdr(
                self._stamp_ns,
                [(level, self._name, message, "amb_rotary_table", self._values + extra)])
        else:
            self._pub.publish(self._data)


class PublisherPin:
    """Only the publisher a subscription first heard drives it (these wheels have no DDS
    security, so any participant may publish on any topic).

    rclpy's message info carries no publisher GID, but it carries the writer's
    ``publication_sequence_number``, which counts every message of one DDS writer from 1. The
    pin follows the writer of the first message: a message is accepted if its number is above
    the last accepted one by at most `window` (a keep-last queue may drop some in between);
    another writer's numbers are its own count and are refused, with the reason. If a message
    is refused while the topic has one publisher only, the followed writer has gone and a new
    one took its place (a restarted node): the pin moves to it. An rmw without writer numbers
    (None) pins nothing.

    An equivalent of pinning to the matched publisher's GID for accidental publishers (a
    ``ros2 topic pub``, a stray test node, a second graph in the same domain); a participant
    that copies the writer's count is stopped only by DDS security (README).
    """

    def __init__(self, node: Node, topic: str, stats: LoopStatistics, counter: str,
                 window: int = 64):
        self._node = node
        self.topic = node.resolve_topic_name(topic)
        self._stats = stats
        self._counter = counter
        self._window = int(window)
        self._last: int | None = None
        self._tap = None          # the in-process publisher followed, if any

    def refused(self, info) -> bool:
        """True (counted in `counter`, logged) if the message must be dropped (`refusal`)."""
        why = self.refusal(info)
        if why is None:
            return False
        self._stats.count(self._counter)
        self._node.get_logger().warning(f"message dropped: {why}", throttle_duration_sec=1.0)
        return True

    def refusal(self, info) -> str | None:
        """None if the message with this message info may drive the node, else the reason."""
        n = info["publication_sequence_number"]
        # A publisher in this process marks its messages (`amb_ros.executor.PublisherTap`):
        # the pin follows the first one it heard, and once it follows one, only its messages.
        tap = info.get("local_publisher")
        last = self._last
        if tap is not None:
            if self._tap is None or tap is self._tap:
                self._tap = tap
                self._last = last if n is None else n
                return None
        elif self._tap is None and (n is None or last is None or last < n <= last + self._window):
            self._last = n
            return None
        publishers = self._node.get_publishers_info_by_topic(self.topic)
        if len(publishers) <= 1:          # the followed writer was replaced
            self._tap, self._last = tap, n
            return None
        names = ", ".join(sorted(f"{p.node_namespace.rstrip('/')}/{p.node_name}"
                                 for p in publishers))
        return (f"from a publisher other than the one {self.topic} follows (its message {n}, "
                f"the followed writer's last {last}; publishers: {names})")


#: What the graph's own nodes match on the control path: (topic, subscribers, publishers) seen
#: from the node that owns the table's clock (plant_sim or the hardware node): the sensors on
#: the gaps; the controller and the actuators on the position; the actuators on the command;
#: the clock's owner itself on the current references.
CONTROL_PATH = (("plant_sim/gaps", 1, 1), ("sensors/position", 2, 1),
                ("controller/command", 1, 1), ("actuators/current_ref", 1, 1))


class StartGate:
    """The one start gate of the node that owns the table's clock (plant_sim, hardware).

    It opens once every topic of `topics` has at least its number of subscribers (plus
    `extra_subscribers`: a recorder that must see sample 0) and of publishers matched, and
    `condition()` holds (for example "the controller said it runs"; `condition_text` names it in
    what is still missing). The graph queries cost, so :meth:`poll` asks them at most every
    `period_s` of wall time; while the gate is shut it logs what it still waits for every
    `log_every_s`. It stays open once it has opened (until :meth:`shut`).
    """

    def __init__(self, node: Node, topics=CONTROL_PATH, extra_subscribers: int = 0,
                 condition: Callable[[], bool] | None = None, condition_text: str = "",
                 period_s: float = 0.05, log_every_s: float = 5.0):
        self._node = node
        self._needs = tuple((node.resolve_topic_name(topic), int(subs) + int(extra_subscribers),
                             int(pubs)) for topic, subs, pubs in topics)
        self._condition = condition
        self._condition_text = condition_text
        self._period_s = float(period_s)
        self._log_every_s = float(log_every_s)
        self._next_poll = 0.0
        self._next_log = time.monotonic() + self._log_every_s
        self.is_open = False
        self.polls = 0

    def missing(self) -> list[str]:
        """What the gate still waits for (empty: it may open)."""
        node = self._node
        out = []
        for topic, subs, pubs in self._needs:
            have_subs, have_pubs = node.count_subscribers(topic), node.count_publishers(topic)
            if have_subs < subs:
                out.append(f"{topic}: {have_subs} of {subs} subscribers")
            if have_pubs < pubs:
                out.append(f"{topic}: {have_pubs} of {pubs} publishers")
        if self._condition is not None and not self._condition():
            out.append(self._condition_text or "the start condition")
        return out

    def poll(self) -> bool:
        """True once the gate is open; asks the graph at most every `period_s`."""
        if self.is_open:
            return True
        now = time.monotonic()
        if now < self._next_poll:
            return False
        self._next_poll = now + self._period_s
        self.polls += 1
        missing = self.missing()
        if not missing:
            self.is_open = True
            return True
        if now >= self._next_log:
            self._next_log = now + self._log_every_s
            self._node.get_logger().info("start gate: waiting for " + "; ".join(missing))
        return False

    def shut(self) -> None:
        """Close the gate again (it reopens on the next poll that finds everything matched)."""
        self.is_open = False
        self._next_poll = 0.0


class StreamWatch:
    """Watches one control-path input stream of a node for silence and for loss.

    - Silence (realtime only, i.e. ``use_sim_time`` false): every `period_s` of wall time,
      once no sample has come for `timeout_s`, confirmed by the next check (so that a sample
      that waited while the node itself was busy is taken first), the sample the wall clock
      says is due, ``last seq + elapsed / T_S``, is handed to ``on_silence(due_seq)``. The
      time-out is longer than a few samples on purpose: a late plant period is not a silent
      sensor. In lockstep
      (sim time) the samples stop while any node stalls and simulated time stands still with
      them, so there is no silence to detect: nothing is checked on the wall clock there.
    - Loss (both timings): once a second, if the topic had a publisher and has none now (its
      process died), ``on_lost(topic)`` is called once, until a publisher is back.

    Armed by the first sample (`arrived`), so start-up is not silence.
    """

    def __init__(self, node: Node, topic: str, sample_time_s: float, timeout_s: float,
                 on_silence: Callable[[int], None], on_lost: Callable[[str], None],
                 period_s: float = 0.002):
        self._node = node
        self.topic = node.resolve_topic_name(topic)
        self._t_s = float(sample_time_s)
        self._timeout_s = float(timeout_s)
        self._on_silence = on_silence
        self._on_lost = on_lost
        self.realtime = not node.get_parameter("use_sim_time").value
        self.last_seq: int | None = None
        self._last_wall = 0.0
        self._had_publisher = False
        self._suspect = False
        self.lost = False
        if self.realtime:
            node.create_timer(period_s, self._check_silence, clock=STEADY)
        node.create_timer(1.0, self._check_publishers, clock=STEADY)

    def arrived(self, seq: int) -> None:
        """A sample of the stream arrived (call from the callback; cheap)."""
        self.last_seq = seq
        self._last_wall = time.monotonic()
        self._had_publisher = True
        self._suspect = False

    def _check_silence(self) -> None:
        if self.last_seq is None:
            return
        silent_s = time.monotonic() - self._last_wall
        if silent_s < self._timeout_s:
            return
        if not self._suspect:  # confirm after the loop has taken what is waiting
            self._suspect = True
            return
        self._on_silence(self.last_seq + int(silent_s / self._t_s))

    def _check_publishers(self) -> None:
        count = self._node.count_publishers(self.topic)
        if count:
            self._had_publisher, self.lost = True, False
        elif self._had_publisher and not self.lost:
            self.lost = True
            self._on_lost(self.topic)


@contextlib.contextmanager
def stop_on_signals(loop: ControlLoop) -> Iterator[None]:
    """SIGINT and SIGTERM ask ``loop`` to stop after the current sample (restored on exit).

    Processes init rclpy with ``signal_handler_options=NO`` and use this instead: rclpy's own
    handler shuts the context down at once, in the middle of a sample, so the last publishes fail.
    """
    handler = lambda signum, frame: loop.stop()
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run_node(factory: Callable[..., Node], args=None,
             on_loop: Callable[[ControlLoop, Node], None] | None = None) -> int:
    """Entry point of one node: init, build, spin the control loop, clean up (Jazzy style).

    ``on_loop(loop, node)`` may attach pacing to the loop before it spins.  The loop's backend
    comes from ``AMB_EXECUTOR`` (``auto``, ``fast``, ``public``: :mod:`amb_ros.executor`); an
    unknown or unavailable one is refused like a bad configuration (exit code 2).
    """
    return run_nodes([factory], args,
                     None if on_loop is None else lambda loop, nodes: on_loop(loop, nodes[0]))


def run_nodes(factories, args=None,
              on_loop: Callable[[ControlLoop, list], None] | None = None) -> int:
    """`run_node` for several nodes in this process, on one control loop (in this order)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[Node] = []
    loop = None
    try:
        for factory in factories:
            nodes.append(factory())
        loop = ControlLoop(nodes, nodes[0].context)
        if on_loop is not None:
            on_loop(loop, nodes)
        with stop_on_signals(loop):
            loop.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as err:  # configuration refused: say why, exit non-zero
        name = nodes[-1].get_name() if nodes else "amb"
        print(f"{name}: {err}", file=sys.stderr)
        return 2
    finally:
        if loop is not None:
            loop.destroy()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
