"""The 2 kHz control path: a static wait set over the control-path subscriptions.

rclpy's default executor rebuilds its wait set on every spin, which caps a 4-node ring (four
nodes passing one Float64MultiArray on) at about 500 cycles/s on the project's 2-core
machines.  :class:`ControlLoop` has two backends:

- ``fast`` (the default where it is available): one wait set, built once, over

  - the control-path subscriptions (those created in a :class:`FastPathGroup`), whose messages it
    takes and hands to their callbacks itself, and
  - everything else the nodes wait on (services, including the parameter services behind
    ``ros2 param set``, timers, other subscriptions, guard conditions), which it polls: a ready
    subscription or timer with a plain callback it runs itself, as an executor does; for the
    rest (services, clients, guard conditions, coroutine callbacks) it lets an ordinary
    ``SingleThreadedExecutor`` handle it.

  So parameter and service traffic is answered while the loop runs, in the same thread as the
  control callbacks (no locks; a parameter change lands between two samples), and the loop costs
  one ``wait`` plus a ``take`` per message when nothing but control traffic is going on.  Between
  nodes of one loop (``--composed``) the control-path messages go within the process, as
  rclcpp's intra-process delivery does, and over DDS only while someone else subscribes
  (:class:`PublisherTap`): no wait and no take for them.  This needs rclpy's private API, which
  only :mod:`amb_ros.rclpy_private` touches; it checks the rclpy version it was written for
  (:func:`amb_ros.rclpy_private.available`).
- ``public``: public rclpy API alone.  A ``SingleThreadedExecutor`` runs every entity, the
  control path included (its :class:`FastPathGroup` s are made executable while the loop spins);
  pacing spins it with a timeout until the next deadline.  Same behaviour, a fraction of the rate
  (about the default executor's: a few hundred samples/s in lockstep).  Too slow for 2 kHz
  realtime: pacing still works (late deadlines skipped), but the control path falls behind (in a
  composed run here the plant ticked at about 1.4 kHz and a fault landed the rotor), so realtime
  needs ``fast``.

``backend="auto"`` (the default, or the environment variable ``AMB_EXECUTOR``) takes ``fast`` if
it is available and otherwise ``public``, with one logged warning that says why.
"""

from __future__ import annotations

import collections
import ctypes
import gc
import inspect
import math
import os
import time
import traceback
from collections.abc import Callable, Iterable

from rclpy.callback_groups import CallbackGroup
from rclpy.context import Context
from rclpy.event_handler import EventHandler
from rclpy.exceptions import InvalidHandle
from rclpy.executors import (
    ConditionReachedException,
    ExternalShutdownException,
    ShutdownException,
    SingleThreadedExecutor,
    TimeoutException,
)
from rclpy.guard_condition import GuardCondition
from rclpy.lifecycle.managed_entity import SimpleManagedEntity
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.serialization import serialize_message

from amb_ros import rclpy_private

_LOGGER = get_logger("amb_control_loop")
#: Pacing wakes this much before a deadline and spins the rest: a wait's timeout overshoots by
#: the thread's timer slack (Linux default 50 us) plus the wake-up. With the slack at 1 ns
#: (:func:`precise_timeouts`) the overshoot measured here was 29 us p50, 43 us p90 on a busy
#: 2-core machine (84 / 108 us with the default slack), so 60 us of spinning per period is
#: enough; every us spun is a us of CPU the other node processes do not get.
PACING_LEAD_S = 60e-6
#: Turns of the control path without a wait (a message of this process queued at each one:
#: composed lockstep) after which every control subscription is tried for a DDS message once.
UNWAITED_POLL = 4
#: Messages taken from one other subscription per turn of the other entities (in lockstep
#: every node's /clock brings several per turn).
SLOW_TAKES = 64
#: Executor spins (each followed by a poll) in one turn of the other entities at most.
SLOW_POLLS = 16
#: A forced turn of the other entities polls the chunk of them polled longest ago, and the
#: others not polled for this long (s): a request waits at most about this plus the forced
#: turns' interval for its answer while no idle time holds a poll.
POLL_MAX_AGE_S = 0.2
#: A sample instant this many periods after its deadline is late (`amb_ros.table_topics`
#: counts it); a forced turn ends before the next one would be.
LATE_AFTER_PERIODS = 0.5
#: A forced turn of the other entities (no idle time for `max_slow_wait_s`) ends its timers and
#: subscriptions, between two of them, this long (s) before the next tick would be late
#: (`LATE_AFTER_PERIODS`), and runs at least its first timer and for `FORCED_TURN_MIN_S`. It
#: comes after a period's control path (0.3 ms of the 0.5 here, more at the machine's slow
#: speed); a forced turn of up to 2 periods ended over T_S / 2 past the next tick 6-83 times in
#: 20 s runs of realtime composed, this one 8-71 (the machine's spread; docs/performance.md,
#: eleventh round).
FORCED_TURN_MARGIN_S = 2 * PACING_LEAD_S
FORCED_TURN_MIN_S = 1e-4
#: prctl(2) option: the calling thread's timer slack in ns.
_PR_SET_TIMERSLACK = 29
#: Backend names of :class:`ControlLoop` (``--executor`` of ``amb run``, ``AMB_EXECUTOR``).
BACKENDS = ("auto", "fast", "public")
#: Environment variable read when no backend is given (every node's entry point, ``amb run``).
BACKEND_ENV = "AMB_EXECUTOR"


class FastPathGroup(CallbackGroup):
    """Callback group of control-path subscriptions.

    rclpy executors never execute its entities (``can_execute`` is False), so they are left out
    of their wait sets; a fast :class:`ControlLoop` takes their messages directly.  A public
    :class:`ControlLoop` sets ``executable`` while it spins, so its executor runs them.
    """

    def __init__(self) -> None:
        super().__init__()
        self.executable = False

    def can_execute(self, entity) -> bool:
        return self.executable

    def beginning_execution(self, entity) -> bool:
        return self.executable

    def ending_execution(self, entity) -> None:
        pass


def resolve_backend(backend: str | None = None) -> tuple[str, str]:
    """``(backend, reason)``: ``"fast"`` or ``"public"`` for ``auto``/``fast``/``public``.

    ``None`` reads :data:`BACKEND_ENV` (default ``auto``).  ``auto`` falls back to ``public``
    with one logged warning if the fast path is unavailable; ``fast`` then raises ValueError.
    """
    source = "" if backend is not None else f" (from {BACKEND_ENV})"
    requested = (os.environ.get(BACKEND_ENV, "") if backend is None else backend).strip().lower()
    requested = requested or "auto"
    if requested not in BACKENDS:
        raise ValueError(f"executor backend must be one of {', '.join(BACKENDS)}, "
                         f"got {requested!r}{source}")
    if requested == "public":
        return "public", f"public backend requested{source}"
    ok, reason = rclpy_private.available()
    if ok:
        return "fast", reason
    if requested == "fast":
        raise ValueError(f"executor backend 'fast'{source} unavailable: {reason}")
    _LOGGER.warning(f"rclpy private fast path unavailable ({reason}): the control loop runs on "
                    f"public rclpy API (a fraction of the rate); set {BACKEND_ENV}=public to "
                    f"silence this", once=True)
    return "public", reason


def precise_timeouts() -> bool:
    """Set this thread's timer slack to 1 ns (Linux; inherited by threads and processes it
    starts), so that a wait's timeout ends when it is due instead of up to 50 us later.
    Returns False where prctl is not available (the pacing then spins longer)."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _entity_signature(nodes: Iterable[Node]) -> tuple:
    return tuple((len(list(n.subscriptions)), len(list(n.services)), len(list(n.timers)),
                  len(list(n.clients)), len(list(n.guards)), len(list(n.waitables)))
                 for n in nodes)


class PublisherTap:
    """In-process delivery for one control-path publisher, as rclcpp's intra-process delivery
    does it: put on a publisher that a fast :class:`ControlLoop` runs together with raw control
    subscriptions of its topic, and kept for the publisher's life (:meth:`of`).

    While a loop has given it its subscriptions' queues (:meth:`deliver_to`: the topic's one
    publisher in that loop, raw subscriptions only), a message goes into those queues
    (keep-last, each subscription's depth), and over DDS instead while the publisher has more
    matched subscriptions than the loop's own (``ros2 topic echo``, a recorder, a node in
    another process): each message one way, the same CDR bytes either way. The loop counts the
    matched subscriptions at each turn of its other entities and at each spin's start
    (:meth:`recount`; a count costs 1-4 us, once per publish was 5 % of a realtime period), so
    a subscriber gets the messages from the next such turn after it matched (10 ms; 50 ms at
    most while the loop overruns). What went over DDS
    lately is kept, so that a subscription in this process can tell this publisher's DDS
    messages from another participant's (:meth:`marker`). Its messages, queued or over DDS,
    carry the tap in their message info as ``local_publisher`` (a publisher identity, which
    rclpy's message info lacks: `amb_ros.common.PublisherPin` follows it).
    """

    def __init__(self, publisher) -> None:
        self.topic_name = publisher.topic_name
        self.queues: dict[int, collections.deque] = {}
        self._queues: tuple = ()
        self._dds_sent: dict[int, list] = {}
        self._local_count = 0
        self._others = False        # more matched subscriptions than the loop's: over DDS
        # what went over DDS lately (a subscription holds at most its depth of them)
        self.sent: collections.deque = collections.deque(maxlen=16)
        self._count = publisher.get_subscription_count
        self._publish_dds = type(publisher).publish.__get__(publisher)
        self.info = {"publication_sequence_number": None, "local_publisher": self}
        # a lifecycle publisher publishes only while active (rclpy drops the message otherwise)
        self._managed = publisher if isinstance(publisher, SimpleManagedEntity) else None
        publisher.publish = self.publish          # the nodes' calls come here

    @classmethod
    def of(cls, publisher) -> PublisherTap:
        """The publisher's tap, put on at the first call."""
        tap = publisher.__dict__.get("_amb_tap")
        if tap is None:
            tap = publisher.__dict__["_amb_tap"] = cls(publisher)
        return tap

    def deliver_to(self, subscriptions) -> None:
        """Queue the messages for these subscriptions of a loop (none: over DDS alone); what
        queues of the same subscriptions hold is kept."""
        old = self.queues
        self.queues = {}
        for sub in subscriptions:
            ptr = rclpy_private.pointer(sub)
            queue = collections.deque(old.get(ptr, ()), maxlen=sub.qos_profile.depth)
            self.queues[ptr] = queue
        self._queues = tuple(self.queues.values())
        self._dds_sent = {ptr: [True] for ptr in self.queues}
        self._local_count = len(self._queues)
        self.recount()

    def recount(self) -> None:
        """Count the publisher's matched subscriptions again (see the class); a publisher
        destroyed meanwhile (a lifecycle node's cleanup) has none until the loop rebuilds."""
        try:
            self._others = self._count() > self._local_count
        except InvalidHandle:
            self._others = False

    def publish(self, msg) -> None:
        data = msg if type(msg) is bytes else serialize_message(msg)
        if self._managed is not None and not self._managed.is_activated:
            self._publish_dds(data)               # which drops it, as rclpy does
            return
        if not self._queues or self._others:
            self.sent.append(data)
            for flag in self._dds_sent.values():
                flag[0] = True
            self._publish_dds(data)
            return
        for queue in self._queues:
            queue.append(data)

    def pending(self) -> bool:
        return any(self._queues)

    def marker(self, take):
        """`take` whose DDS messages from this publisher carry ``local_publisher``."""
        sent = self.sent

        def marked(msg_type, raw):
            info = take(msg_type, raw)
            if info is not None and info[0] in sent:
                info[1]["local_publisher"] = self
            return info
        return marked

    def taker(self, subscription, take, dds_ready: set) -> Callable:
        """``take`` of one of the subscriptions it delivers to: a DDS message before a queued
        one (it is older) while this publisher has sent over DDS since that subscription's last
        empty DDS take, or while the loop's `dds_ready` holds the subscription (its wait saw a
        message there: another participant's); else the queue alone (an empty DDS take costs
        2-3 us here, once per subscription and pass)."""
        ptr = rclpy_private.pointer(subscription)
        queue, dds_sent, marked = self.queues[ptr], self._dds_sent[ptr], self.marker(take)
        local = self.info

        def taker(msg_type, raw):
            if dds_sent[0] or ptr in dds_ready:
                taken = marked(msg_type, raw)
                if taken is not None:
                    return taken
                dds_sent[0] = False
                dds_ready.discard(ptr)
            return (queue.popleft(), local) if queue else None
        return taker


def _dds_gated(take: Callable, ptr: int, dds_ready: set) -> Callable:
    """``take`` of a subscription fed from other processes only: tried while `dds_ready` holds
    it (the loop's wait saw a message, or the loop ran `UNWAITED_POLL` passes without a wait)."""
    def gated(msg_type, raw):
        if ptr not in dds_ready:
            return None
        info = take(msg_type, raw)
        if info is None:
            dds_ready.discard(ptr)
        return info
    return gated


def _rotated(ready: set, turn: int) -> list:
    """The pointers of `ready`, sorted, starting at the turn-th (modulo their number)."""
    order = sorted(ready)
    if len(order) > 1:
        k = turn % len(order)
        order = order[k:] + order[:k]
    return order


class ControlLoop:
    """Run nodes with a lean wait set for their control path.

    Parameters
    ----------
    nodes : the nodes of this process (one, or all of them with ``--composed``).
    context : their rclpy context.
    slow_period_s : how often the other entities (services, timers, ...) are checked; bounds the
        extra latency of a ``ros2 param set`` answer (fast backend; the public backend's wait
        timeout when nothing else bounds it).
    backend : ``"auto"``, ``"fast"`` or ``"public"`` (module docstring); None reads
        ``AMB_EXECUTOR``.  The one in use is :attr:`backend`, and why :attr:`backend_reason`.
    local_delivery : fast backend: control-path messages between nodes of this loop go within
        the process, over DDS only while someone else subscribes (:class:`PublisherTap`).

    With pacing (:meth:`set_periodic`, fast backend) the other entities run in the idle time
    before the next period, but never wait longer than :attr:`max_slow_wait_s` (50 ms) once due:
    a loop that overruns every period still answers parameters and services and serves its
    timers, with a forced turn between two periods (counted in :attr:`slow_forced`).
    """

    def __init__(self, nodes: list[Node], context: Context, slow_period_s: float = 0.01,
                 backend: str | None = None, local_delivery: bool = True):
        self.backend, self.backend_reason = resolve_backend(backend)
        self.local_delivery = bool(local_delivery) and self.backend == "fast"
        self._taps: list[PublisherTap] = []   # of the topics its control subscriptions take
        self._local: list[PublisherTap] = []  # ... that queue for them
        self._nodes = list(nodes)
        self._context = context
        # fast: handles the other entities; public: runs everything.
        self._slow = SingleThreadedExecutor(context=context)
        for node in self._nodes:
            self._slow.add_node(node)
        self._slow_period = slow_period_s
        self._stop = GuardCondition(None, None, context=context)
        self._waits = (rclpy_private.FastWaitSets(context, self._stop)
                       if self.backend == "fast" else None)
        self._stopping = False
        self._signature = None
        self._direct: dict = {}
        self._direct_timers: list = []
        self._undone_since: float | None = None   # a turn left ready work since (monotonic s)
        self._poll_s: list[float] = []   # what each chunk's poll costs (s, `_service_slow`)
        self._polled_at: list[float] = []   # when each chunk was polled last (monotonic s)
        self._next_chunk = 0     # the chunk the next turn's poll starts with
        self._ready_subs: set[int] = set()   # other subscriptions a poll found with messages
        self._timer_s: dict = {}   # what each timer's callback costs (s, `_run_timers`)
        self._direct_services: dict = {}
        self._fast: list = []
        self._executor_waitables = False   # a waitable only the executor runs (`_build`)
        self._ring: list = []
        # the control subscriptions where a DDS take may find a message: the ones the last
        # wait saw ready, all of them after `UNWAITED_POLL` passes without a wait
        self._dds_ready: set[int] = set()
        self._dds_pointers: list[int] = []
        self._periodic: tuple[float, Callable[[], None]] | None = None
        self.iterations = 0
        self.slow_spins = 0
        self.slow_forced = 0  # turns of the other entities taken from a late control path
        self._slow_turns = 0
        self.max_slow_wait_s = 0.05
        self.max_passes = 4
        self._frozen = False
        self.callback_errors = 0

    def stop(self) -> None:
        """Ask :meth:`spin` to return (thread-safe, wakes the wait)."""
        self._stopping = True
        self._stop.trigger()
        if self.backend == "public":
            self._slow.wake()

    def _stop_requested(self) -> bool:
        return self._stopping

    def set_periodic(self, period_s: float, callback: Callable[[float], None]) -> None:
        """Call ``callback(deadline_monotonic_s)`` every ``period_s`` of wall time (pacing).

        The callback gets its deadline so it can tell how late it runs; a deadline missed by
        more than a period is skipped (the callback sees the next one), never bunched.  It may
        return a shift (s, within half a period) of its next deadline, to follow a clock that is
        not this host's (an I/O board's samples); None keeps the period.  The calling thread
        (the one that spins) gets precise timeouts (:func:`precise_timeouts`).
        """
        self._periodic = (period_s, callback)
        precise_timeouts()

    def _build(self) -> None:
        fast, slow_subs, services, timers, clients, guards = [], [], [], [], [], []
        waitables = []
        for node in self._nodes:
            for sub in node.subscriptions:
                (fast if isinstance(sub.callback_group, FastPathGroup) else slow_subs).append(sub)
            services.extend(node.services)
            timers.extend(node.timers)
            clients.extend(node.clients)
            guards.extend(node.guards)
            waitables.extend(node.waitables)
        # The QoS event handlers (two per publisher and subscription: rclpy's incompatible-QoS
        # and -type warnings) are polled by the loop, a chunk at each rebuild check; an executor
        # spin for them cost 0.15-1.7 ms (its wait set of every entity rebuilt in Python), one
        # every 0.5 s, and 3 ms at this machine's slow speed, six periods: a sensor-watchdog
        # fault across UDP. Only another kind of waitable still needs the executor's spin.
        events = [w for w in waitables if isinstance(w, EventHandler)
                  and not inspect.iscoroutinefunction(w.callback)]
        self._executor_waitables = len(events) < len(waitables)
        # The timers with plain callbacks are run here as the executor would (its wait-set
        # rebuild per spin cost about 0.45 ms on the 2-core machines: 13 % of a core for the
        # silence watches' 2 ms timers in realtime), checked without a wait, before the poll
        # (`_service_slow`); the executor's are in the poll.
        self._direct_timers = [t for t in timers if not inspect.iscoroutinefunction(t.callback)]
        self._timer_s = {t: self._timer_s[t] for t in self._direct_timers if t in self._timer_s}
        executor_timers = [t for t in timers if inspect.iscoroutinefunction(t.callback)]
        self._fast = self._waits.build(fast, slow_subs, guards, executor_timers, clients,
                                       services, events)
        self._poll_s = [0.0] * self._waits.others_chunks
        self._polled_at = [-math.inf] * self._waits.others_chunks
        self._next_chunk = 0
        self._ready_subs.clear()
        self._dds_pointers[:] = [rclpy_private.pointer(sub) for sub in fast]
        publishers = collections.defaultdict(list)
        for node in self._nodes:
            for pub in node.publishers:
                publishers[pub.topic_name].append(pub)
        self._tap_publishers(publishers)
        # The control subscriptions whose topic a node of this loop publishes get a message
        # during a pass (a publish in one process is delivered at once) and are taken on every
        # pass; the others (CNC references, excitation, ...) only come from other processes:
        # they are taken on the first pass of each turn (after its wait, if it waited).
        self._ring = [entry for entry in self._fast if entry[4].topic_name in publishers]
        # The other subscriptions with plain callbacks (every node's /clock in lockstep,
        # operator and CNC inputs) too: 26 us per lockstep sample for /clock alone through the
        # executor; coroutine callbacks are left to it.
        direct = [s for s in slow_subs if not inspect.iscoroutinefunction(s.callback)]
        self._direct = {rclpy_private.pointer(s): entry
                        for s, entry in zip(direct, rclpy_private.takers(direct))}
        # ... and the services (parameters, the nodes' commands): an executor spin costs 1-1.7
        # ms here (its wait set rebuilt, one entity run per spin, its own timers first), a
        # request took two of them, and the realtime graph missed that many periods (a
        # `levitate` across UDP: a 3.9 ms turn, 10-13 samples, a sensor-watchdog fault);
        # answered here, a request costs its callback
        self._direct_services = {rclpy_private.pointer(srv): srv for srv in services
                                 if not inspect.iscoroutinefunction(srv.callback)}
        self._signature = _entity_signature(self._nodes)

    def _tap_publishers(self, publishers: dict) -> None:
        """In-process delivery (`PublisherTap`): a tap on every publisher of a topic that the
        control subscriptions take; it queues for them where it is the topic's one publisher
        here and they are raw, and marks its DDS messages for all of them. Sets the entries of
        `_fast` to take through the taps, a DDS take only where a message may be there
        (`_dds_ready`); a topic published here over DDS alone is taken on every pass."""
        by_topic = collections.defaultdict(list)
        for entry in self._fast:
            by_topic[entry[4].topic_name].append(entry[4])
        before = self._local
        self._taps, self._local = [], []
        if self.local_delivery:
            for topic, subs in by_topic.items():
                taps = [PublisherTap.of(pub) for pub in publishers.get(topic, ())]
                self._taps += taps
                if len(taps) == 1 and all(sub.raw for sub in subs):
                    taps[0].deliver_to(subs)      # keeps what their queues hold
                    self._local.append(taps[0])
        for tap in before:
            if tap not in self._local:
                tap.deliver_to(())
        dds_ready = self._dds_ready
        dds_ready.update(self._dds_pointers)
        for i, (take, msg_type, raw, callback, sub, with_info) in enumerate(self._fast):
            ptr = rclpy_private.pointer(sub)
            taps = [tap for tap in self._taps if tap.topic_name == sub.topic_name]
            if sub.topic_name not in publishers:   # fed from other processes only
                take = _dds_gated(take, ptr, dds_ready)
            for tap in taps:
                take = (tap.taker(sub, take, dds_ready) if ptr in tap.queues
                        else tap.marker(take))
            self._fast[i] = (take, msg_type, raw, callback, sub, with_info)

    def _service_slow(self, deadline: float | None = None, forced: bool = False) -> bool:
        """The other entities' turn: the due timers, most overdue first, then a poll of the
        rest, a chunk (`rclpy_private.POLL_CHUNK` entities) at a time: each ready service's
        request and each ready subscription's messages (at most `SLOW_TAKES` each), then, if a
        client, guard condition or executor's timer is ready, an entity the loop does not run
        itself (a coroutine callback), or the executor has a task of its own (a service
        answer's done callback), one executor spin and the chunk's next poll, at most
        `SLOW_POLLS` times. Bounded, so a flood cannot hold the control path up.

        With a `deadline` (monotonic s: the next period's, or a forced turn's, before the next
        tick would be late: `FORCED_TURN_MARGIN_S`) the timers and subscriptions end there,
        between two of them (a timer also where what it cost before does not fit: `_run_timers`);
        what is left is the next turn's, where the timers left longest come first and the
        subscriptions a poll found ready are taken before any poll, one further on, so none
        starves (a subscription whose messages waited for its chunk's next poll got 3 of
        10 a second at a 0.45-period idle time and 300 services). The timers come before the
        poll: a poll of all the rest cost more than a short idle time (0.2 ms against 0.15 ms in
        the realtime composed process), which left the timers no turn for seconds. A chunk is
        polled only if the time left holds what its poll costs (an average of the last ones),
        else it waits for the next turn, which starts with it, or for the `forced` turn, which
        polls the chunk polled longest ago and every other one not polled for `POLL_MAX_AGE_S`,
        whatever they cost (all of them cost 0.2 ms after a period's control path: a late
        sample every forced turn), so that an idle time is not overrun by a poll; once
        polled, the executor's work does not wait: a parameter or service request is answered
        at once whatever the timers cost. Returns whether it left ready work for a later turn:
        a timer, a subscription's messages, or the poll (no chunk polled at all; the chunks a
        turn had no time for are the next turn's)."""
        clock = time.monotonic
        self._slow_turns += 1
        undone = self._run_timers(deadline, forced) | self._take_ready(deadline)
        chunks, first = self._waits.others_chunks, self._next_chunk
        for polled in range(chunks):
            chunk = (first + polled) % chunks     # the one polled longest ago
            if deadline is None:
                later = False
            elif forced:                          # the oldest, and those not polled lately
                later = polled > 0 and clock() - self._polled_at[chunk] < POLL_MAX_AGE_S
            else:                                 # those whose poll fits before the deadline
                later = clock() + self._poll_s[chunk] > deadline
            if later:
                self._next_chunk = chunk
                return undone or forced or polled == 0   # the rest: a later turn's
            if self._poll_chunk(chunk, deadline):
                undone = True
            self._polled_at[chunk] = clock()
            if forced and deadline is not None:   # a forced turn's time is the timers' and
                deadline += self._poll_s[chunk]   # messages'
        return undone

    def _poll_chunk(self, chunk: int, deadline: float | None) -> bool:
        """One chunk of the other entities' poll (`_service_slow`): what is ready in it, run;
        whether it left a subscription's messages for a later turn."""
        clock = time.monotonic
        direct, direct_services = self._direct, self._direct_services
        undone = False
        for polls in range(SLOW_POLLS):
            start = clock()
            ready_subs, ready_services, others = self._waits.others_ready(chunk)
            if polls == 0:        # what the chunk's poll costs: an exponential average
                self._poll_s[chunk] += 0.1 * (clock() - start - self._poll_s[chunk])
            for ptr in ready_services:    # answered at once, whatever the deadline
                srv = direct_services.get(ptr)
                if srv is None:
                    others = True
                else:
                    rclpy_private.call_service(srv)
            for ptr in ready_subs:
                if ptr in direct:
                    self._ready_subs.add(ptr)
                else:
                    others = True
            undone = self._take_ready(deadline)
            if not (others or rclpy_private.executor_has_tasks(self._slow)):
                break
            self._slow.spin_once(timeout_sec=0.0)
            self.slow_spins += 1
        return undone

    def _take_ready(self, deadline: float | None) -> bool:
        """The messages of the subscriptions a poll found ready (`_ready_subs`, kept from
        turn to turn until a take finds one empty or destroyed), at most `SLOW_TAKES` each,
        until the `deadline` (between two messages; each turn starts one subscription further
        on); whether it left some for a later turn."""
        ready = self._ready_subs
        if not ready:
            return False
        clock = time.monotonic
        for ptr in (_rotated(ready, self._slow_turns) if deadline is not None else list(ready)):
            take, msg_type, raw, callback, _, with_info = self._direct[ptr]
            for _ in range(SLOW_TAKES):
                if deadline is not None and clock() >= deadline:
                    return True
                try:
                    info = take(msg_type, raw)
                except InvalidHandle:     # destroyed since its poll (the next rebuild drops it)
                    info = None
                if info is None:
                    ready.discard(ptr)
                    break
                if with_info:
                    callback(info[0], info[1])
                else:
                    callback(info[0])
        return False

    def _run_timers(self, deadline: float | None, forced: bool = False) -> bool:
        """The due timers the loop runs itself, most overdue first, until the `deadline`;
        whether it left one due. A timer starts only if what it cost before (an exponential
        average, `_timer_s`) fits before the deadline, except the first of an idle turn (while
        the deadline is ahead) and, in a `forced` turn, the first if it has been due for
        `max_slow_wait_s` already. A node's /diagnostics (0.3-0.4 ms in one callback) started
        with little of the idle time left was the longest piece before 31 of 70 late samples
        in a 20 s realtime composed run. One left is more overdue in the next turn."""
        due = []
        for timer in self._direct_timers:
            overdue = rclpy_private.timer_overdue_ns(timer)
            if overdue is not None:
                due.append((overdue, timer))
        due.sort(key=lambda item: item[0], reverse=True)
        clock, costs = time.monotonic, self._timer_s
        overdue_ns = self.max_slow_wait_s * 1e9
        for n, (overdue, timer) in enumerate(due):
            start = clock()
            if deadline is not None:
                first = n == 0 and (overdue >= overdue_ns if forced else start < deadline)
                if not first and (start >= deadline or start + costs.get(timer, 0.0) > deadline):
                    return True
            rclpy_private.call_timer(timer)
            cost = costs.get(timer)
            took = clock() - start
            costs[timer] = took if cost is None else cost + 0.25 * (took - cost)
        return False

    def spin(self, until: Callable[[], bool] | None = None,
             rebuild_check_period_s: float = 0.5) -> None:
        """Process the control path until :meth:`stop` or ``until()`` returns True.

        Raises ExternalShutdownException if the context is shut down meanwhile (for example by
        rclpy's own SIGINT handler; the project's processes use ``stop_on_signals`` instead).
        """
        if self.backend == "fast":
            self._build()
        if self._periodic and not self._frozen:
            # Realtime: what exists now lives as long as the loop; keeping it out of the cyclic
            # collector makes its pauses shorter (once per loop, not per spin call).
            gc.freeze()
            self._frozen = True
        if self.backend == "public":
            self._spin_public(until, rebuild_check_period_s)
        else:
            self._spin_fast(until, rebuild_check_period_s)

    def _spin_fast(self, until: Callable[[], bool] | None, rebuild_check_period_s: float) -> None:
        wait, ready = self._waits.wait_control, self._waits.control_ready
        now = time.monotonic()
        next_slow = now + self._slow_period
        next_check = now + rebuild_check_period_s
        next_tick = now + (self._periodic[0] if self._periodic else 0.0)
        dds_ready, dds_pointers, unwaited = self._dds_ready, self._dds_pointers, 0
        running = self._context.ok()   # then once a turn, after its wait (2 us a call)
        while running and not self._stopping:
            now = time.monotonic()
            timeout = next_slow - now
            if self._periodic:  # wake a little early: waits overshoot by about 100 us
                to_tick = next_tick - PACING_LEAD_S - now
                if timeout <= 0 and not (self._idle(now, next_tick)
                                         or -timeout >= self.max_slow_wait_s):
                    # the other entities are due but wait for idle time after the next tick
                    # (or their forced turn): sleep until the tick, do not spin on them
                    timeout = to_tick
                else:
                    timeout = min(timeout, to_tick)
            # No wait while a message of this process is queued (it cannot wake one, and a
            # wait that finds nothing costs about 70 us here even with a zero timeout); a DDS
            # take only where the wait saw a message (`_dds_ready`), or every `UNWAITED_POLL`.
            if not any(topic.pending() for topic in self._local):
                wait(max(0, int(timeout * 1e9)))
                dds_ready.clear()
                dds_ready.update(ready())
                unwaited = 0
            else:   # another process's message waits for the next wait, or this many passes
                unwaited += 1
                if unwaited >= UNWAITED_POLL:
                    dds_ready.update(dds_pointers)
                    unwaited = 0
            self.iterations += 1
            running = self._context.ok()
            if not running:
                break
            # One message per subscription per pass, until a pass finds nothing (bounded, so the
            # slow path and the pacing get their turn): in one process a publish is delivered at
            # once, so a whole ring of hops runs in one pass, and a queue of several messages
            # is taken over several passes in order. (Taking each queue until it is empty cost
            # two takes per message, the second one empty: 12 empty takes per composed sample.)
            entries = self._fast
            for _ in range(self.max_passes):
                took = False
                for take, msg_type, raw, callback, sub, with_info in entries:
                    info = take(msg_type, raw)
                    if info is None:
                        continue
                    took = True
                    try:
                        if with_info:
                            callback(info[0], info[1])
                        else:
                            callback(info[0])
                    except Exception:  # noqa: BLE001 - last resort, the loop must go on
                        self._callback_failed(sub.topic_name, traceback.format_exc())
                if not took:
                    break
                entries = self._ring
            now, next_tick, ticked = self._pace(next_tick)
            # With pacing, the other entities get only the idle time between the control path
            # and the next period (a parameter answer waits, a sample does not).
            # ... but never less than once per `max_slow_wait_s`: an overrunning loop still
            # answers parameters, services and the status (the forced turns are counted).
            # A forced turn waits for the turn after a tick (the sample the tick published has
            # gone round the control path by then, its answer is out): one right after the tick
            # held that sample's answer up by the turn (up to 1 ms, every 50 ms, realtime
            # across UDP: a burst of late references each time); only a loop that ticks in
            # every turn (overrunning) gets one after a tick, at twice the wait.
            # ... and a turn that left ready work (a timer, the poll, a subscription's messages:
            # an idle time shorter than they take) counts as not taken: a forced turn comes
            # `max_slow_wait_s` after the first such turn, however many idle ones came since.
            idle = not ticked and self._idle(now, next_tick)
            due = next_slow if self._undone_since is None else min(next_slow, self._undone_since)
            forced = now - due >= self.max_slow_wait_s * (2.0 if ticked else 1.0)
            if now >= next_slow and (idle or forced):
                self.slow_forced += forced
                next_slow = now + self._slow_period
                # in the idle time only; a forced turn until the next tick would be late (a
                # turn run whole, the tick being late anyway, took a status monitor's backlog
                # of 64 state messages, 4 ms, and made the late loop later still)
                if not self._periodic:
                    deadline = None
                elif forced:          # the least from now: the tick may have taken long
                    deadline = max(next_tick + LATE_AFTER_PERIODS * self._periodic[0]
                                   - FORCED_TURN_MARGIN_S, time.monotonic() + FORCED_TURN_MIN_S)
                else:
                    deadline = next_tick - PACING_LEAD_S
                if not self._service_slow(deadline, forced):
                    self._undone_since = None
                elif self._undone_since is None or forced:   # the next forced turn is
                    self._undone_since = now                  # `max_slow_wait_s` on
                for tap in self._local:
                    tap.recount()
                if now >= next_check:
                    next_check = now + rebuild_check_period_s
                    self._serve_events()
                    if self._executor_waitables:   # not in the loop's sets: the executor's
                        self._slow.spin_once(timeout_sec=0.0)
                        self.slow_spins += 1
                    if _entity_signature(self._nodes) != self._signature:
                        self._build()
            if until is not None and until():
                return
        if not self._context.ok() and not self._stopping:
            raise ExternalShutdownException()

    def _serve_events(self) -> None:
        """The next chunk of QoS event handlers: each one with an event runs its callback (what
        its ``execute`` does for a plain callback)."""
        for handler, data in self._waits.poll_events():
            try:
                handler.callback(data)
            except Exception:  # noqa: BLE001 - last resort, the loop must go on
                self._callback_failed(f"QoS event {handler.event_type!r}",
                                      traceback.format_exc())

    def _idle(self, now: float, next_tick: float) -> bool:
        """Enough of the period is left before the next tick for the other entities."""
        return not self._periodic or next_tick - now > 0.4 * self._periodic[0]

    def _pace(self, next_tick: float) -> tuple[float, float, bool]:
        """Realtime pacing after a wait: spin the last few tens of us to the deadline, call the
        periodic callback when it is due (skipping whole missed periods, never bunching).
        Returns (now, the next deadline, whether it ticked)."""
        now = time.monotonic()
        if not self._periodic:
            return now, next_tick, False
        if 0.0 < next_tick - now <= PACING_LEAD_S:
            while time.monotonic() < next_tick:  # bounded: at most PACING_LEAD_S
                pass
            now = time.monotonic()
        if now < next_tick:
            return now, next_tick, False
        period, tick = self._periodic
        if now - next_tick > period:  # missed whole periods: skip, do not bunch
            next_tick += period * int((now - next_tick) / period)
        shift = tick(next_tick)
        if shift is not None:
            next_tick += min(max(shift, -0.5 * period), 0.5 * period)
        return now, next_tick + period, True

    def _fast_groups(self) -> set[FastPathGroup]:
        groups = set()
        for node in self._nodes:
            for entities in (node.subscriptions, node.timers, node.clients, node.services,
                             node.guards, node.waitables):
                for entity in entities:
                    if isinstance(entity.callback_group, FastPathGroup):
                        groups.add(entity.callback_group)
        return groups

    def _set_fast_groups_executable(self, executable: bool) -> None:
        for group in self._fast_groups():
            group.executable = executable

    def _spin_public(self, until: Callable[[], bool] | None,
                     rebuild_check_period_s: float) -> None:
        self._set_fast_groups_executable(True)
        try:
            now = time.monotonic()
            next_check = now + rebuild_check_period_s
            next_tick = now + (self._periodic[0] if self._periodic else 0.0)
            while not self._stopping and self._context.ok():
                if self._periodic:  # wake a little early, as the fast backend does
                    timeout = max(0.0, next_tick - PACING_LEAD_S - time.monotonic())
                else:  # constant: the executor keeps its generator of ready callbacks
                    timeout = self._slow_period
                self._run_one_public(timeout)
                self.iterations += 1
                if not self._context.ok():
                    break
                now, next_tick, _ = self._pace(next_tick)
                if now >= next_check:  # groups of entities created since
                    next_check = now + rebuild_check_period_s
                    self._set_fast_groups_executable(True)
                if until is not None and until():
                    return
            if not self._context.ok() and not self._stopping:
                raise ExternalShutdownException()
        finally:
            self._set_fast_groups_executable(False)

    def _run_one_public(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for one ready callback and run it (what ``spin_once`` does),
        counting a control-path callback's exception as the fast backend does."""
        try:
            handler, entity, _ = self._slow.wait_for_ready_callbacks(
                timeout_s, None, self._stop_requested)
        except (TimeoutException, ShutdownException, ConditionReachedException):
            return
        handler()
        error = handler.exception()
        if error is None:
            return
        if isinstance(getattr(entity, "callback_group", None), FastPathGroup):
            name = getattr(entity, "topic_name", type(entity).__name__)
            self._callback_failed(name, "".join(traceback.format_exception(error)))
        else:
            raise error

    def _callback_failed(self, topic: str, details: str) -> None:
        """A control-path callback raised: count it, log it (throttled), keep running.

        Nodes handle the errors they expect (bad messages, refused values) themselves and keep
        their last safe output; this only keeps an unexpected bug from stopping the process.
        """
        self.callback_errors += 1
        _LOGGER.error(f"callback of {topic} raised (keeping the last output):\n{details}",
                      throttle_duration_sec=1.0)

    def destroy(self) -> None:
        for tap in self._taps:
            tap.deliver_to(())
        self._taps, self._local = [], []
        if self._waits is not None:
            self._waits.destroy()
        self._stop.destroy()
        self._slow.shutdown(timeout_sec=0.0)
