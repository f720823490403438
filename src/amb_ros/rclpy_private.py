"""The only place that touches rclpy's private API: the fast backend of the control loop.

Written and checked against rclpy 7.1.5 (ROS 2 Jazzy; the PyPI wheel ``ros-rclpy`` 7.1.6 ships
the rclpy 7.1.5 sources).  Accepted: rclpy ``>= 7.1.0, < 7.2.0`` (:data:`SUPPORTED`), the Jazzy
series, whose patch releases keep the C extension's interface.  Anything else makes
:func:`available` say no, and :class:`amb_ros.executor.ControlLoop` runs on public rclpy API
(``backend="public"``) instead; after checking a new rclpy release against this module, widen
:data:`SUPPORTED`.

What is private here (none of it is in rclpy's documented API):

- ``rclpy.impl.implementation_singleton.rclpy_implementation`` (the ``_rclpy`` C extension) and
  its ``WaitSet`` (built once, reused for every wait, instead of the executor's rebuild per spin);
- the ``.handle`` of contexts, subscriptions, guard conditions, timers, clients and services, and
  ``.pointer`` of handles (to tell which entity a wait found ready);
- ``Subscription.handle.take_message`` (take a message without an executor) and
  ``Subscription._callback_type`` (whether the callback takes the message info too);
- ``Timer.handle.call_timer`` and ``is_timer_canceled`` (run a ready timer without an executor,
  as the executor's ``_take_timer`` does) and ``time_until_next_call`` (whether, and for how
  long, a timer has been due, without a wait);
- the Waitable methods an executor calls on a QoS event handler (``add_to_wait_set``,
  ``is_ready``, ``take_data``: documented for executors, not for users) on that ``WaitSet``;
- ``Executor._tasks`` (the tasks an executor has to run: a future's done callback, a coroutine
  to resume, and the handlers of the entities it ran itself, until it next waits);
- ``rclpy.signals.SignalHandlerGuardCondition`` (undocumented; wakes the wait on rclpy's SIGINT).

The API the control loop uses: :func:`available`, :func:`check_version`, :func:`rclpy_version`,
:class:`FastWaitSets`, :func:`takers`, :func:`pointer`, :func:`timer_overdue_ns`,
:func:`call_timer` and :func:`executor_has_tasks`.
"""

from __future__ import annotations

import functools
import importlib.metadata
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from rclpy.exceptions import InvalidHandle

try:  # an rclpy without these names must not break the import: available() says why
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.signals import SignalHandlerGuardCondition
    _IMPORT_ERROR = ""
except Exception as err:  # noqa: BLE001 - any failure means "not available"
    _rclpy = None
    SignalHandlerGuardCondition = None
    _IMPORT_ERROR = f"{type(err).__name__}: {err}"

#: rclpy versions this module was written and checked for: ``(lowest, first excluded)``.
SUPPORTED = ((7, 1, 0), (7, 2, 0))
#: The rclpy version it was checked on (see the module docstring).
CHECKED_ON = "7.1.5"

# The WaitSet methods this module calls (checked by available()).
_WAIT_SET_METHODS = ("clear_entities", "add_subscription", "add_guard_condition", "add_timer",
                     "add_client", "add_service", "add_event", "is_ready", "wait",
                     "get_ready_entities")
#: QoS event handlers polled per `FastWaitSets.poll_events` (RTP1's composed graph has 76,
#: two per publisher and subscription, rclpy's default incompatible-QoS and -type warnings)
EVENT_CHUNK = 16
#: Other entities (subscriptions, guard conditions, timers, clients, services) polled by one
#: `FastWaitSets.others_ready`: a poll costs about 10 us plus 1 us an entity here (about 3 us
#: in the realtime composed process, whose 50 cost 0.15 ms together, more than most of its idle
#: times; a chunk there 29-35 us), so the loop polls them a chunk at a time, as many chunks as
#: a turn's idle time holds.
POLL_CHUNK = 16


def _range_text() -> str:
    low, high = SUPPORTED
    return f">={'.'.join(map(str, low))},<{'.'.join(map(str, high))}"


def _package_xml_version(path: Path) -> str | None:
    try:
        node = ET.parse(path).getroot().find("version")
    except (OSError, ET.ParseError):
        return None
    return node.text.strip() if node is not None and node.text else None


def rclpy_version() -> tuple[str | None, str]:
    """The version of the imported rclpy and where it was read: ``(version or None, source)``.

    In order: the ``package.xml`` that belongs to the imported package (``<prefix>/share/rclpy``
    next to ``<prefix>/lib/pythonX.Y/site-packages/rclpy``, as in /opt/ros/jazzy and in a venv
    of the PyPI wheels), then the ``rclpy`` distribution's metadata if its files include the
    imported module, then the wheels' distributions (``ros-rclpy``, ``ros-jazzy-rclpy``, whose
    own version may be a packaging revision ahead of the sources).
    """
    module = Path(rclpy.__file__).resolve()
    if len(module.parents) > 4:  # <prefix>/lib/pythonX.Y/site-packages/rclpy/__init__.py
        path = module.parents[4] / "share" / "rclpy" / "package.xml"
        version = _package_xml_version(path) if path.is_file() else None
        if version:
            return version, str(path)
    for name in ("rclpy", "ros-rclpy", "ros-jazzy-rclpy"):
        try:
            dist = importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            continue
        if name == "rclpy":
            try:
                if Path(dist.locate_file("rclpy/__init__.py")).resolve() != module:
                    continue  # metadata of another install than the one imported
            except (OSError, TypeError):
                continue
        return dist.version, f"distribution {name}"
    return None, "no package.xml or distribution metadata found"


def check_version(version: str | None) -> tuple[bool, str]:
    """Whether ``version`` (e.g. ``"7.1.5"``) is in :data:`SUPPORTED`; ``(ok, reason)``."""
    if not version:
        return False, "rclpy version unknown"
    match = re.match(r"^\s*(\d+)\.(\d+)\.(\d+)", str(version))
    if match is None:
        return False, f"rclpy version {version!r} not understood (expected X.Y.Z)"
    parsed = tuple(int(g) for g in match.groups())
    low, high = SUPPORTED
    if not low <= parsed < high:
        return False, (f"rclpy {version} is outside the range the private fast path was checked "
                       f"for ({_range_text()}, checked on {CHECKED_ON})")
    return True, f"rclpy {version} is in the checked range {_range_text()}"


def _missing_attributes() -> list[str]:
    missing = []
    if _rclpy is None:
        return [f"rclpy.impl.implementation_singleton ({_IMPORT_ERROR})"]
    for name in ("WaitSet", "Subscription", "register_sigint_guard_condition"):
        if not hasattr(_rclpy, name):
            missing.append(f"_rclpy.{name}")
    wait_set = getattr(_rclpy, "WaitSet", None)
    if wait_set is not None:
        missing += [f"_rclpy.WaitSet.{m}" for m in _WAIT_SET_METHODS if not hasattr(wait_set, m)]
    timer = getattr(_rclpy, "Timer", None)
    missing += [f"_rclpy.Timer.{m}" for m in ("call_timer", "is_timer_canceled",
                                              "time_until_next_call", "pointer")
                if not hasattr(timer, m)]
    subscription = getattr(_rclpy, "Subscription", None)
    if subscription is not None:
        missing += [f"_rclpy.Subscription.{m}" for m in ("take_message", "pointer")
                    if not hasattr(subscription, m)]
    service = getattr(_rclpy, "Service", None)
    missing += [f"_rclpy.Service.{m}" for m in ("service_take_request", "pointer")
                if not hasattr(service, m)]
    from rclpy.context import Context
    from rclpy.guard_condition import GuardCondition
    from rclpy.subscription import Subscription
    for cls in (Context, GuardCondition, Subscription):
        if not hasattr(cls, "handle"):
            missing.append(f"{cls.__module__}.{cls.__name__}.handle")
    if not hasattr(getattr(Subscription, "CallbackType", None), "WithMessageInfo"):
        missing.append("rclpy.subscription.Subscription.CallbackType.WithMessageInfo")
    return missing


@functools.lru_cache(maxsize=1)
def available() -> tuple[bool, str]:
    """Whether the private fast path can be used here: ``(ok, reason)``.

    True only if the imported rclpy's version is in :data:`SUPPORTED` and every private name this
    module calls exists.  Cached: the answer does not change within a process.
    """
    version, source = rclpy_version()
    ok, reason = check_version(version)
    if not ok:
        return False, f"{reason} [version from {source}]"
    missing = _missing_attributes()
    if missing:
        return False, f"rclpy {version}: private API missing: {', '.join(missing)}"
    return True, f"{reason} [version from {source}]; private API present"


def takers(subscriptions: Sequence) -> list[tuple[Callable, type, bool, Callable, object]]:
    """One ``(take, msg_type, raw, callback, subscription, with_info)`` per subscription, where
    ``take(msg_type, raw)`` returns ``(msg, info)`` or None and `with_info` says that the
    callback takes ``(msg, info)``: what an executor does for a ready subscription, without it."""
    from rclpy.subscription import Subscription

    with_info = Subscription.CallbackType.WithMessageInfo
    return [(s.handle.take_message, s.msg_type, s.raw, s.callback, s,
             s._callback_type is with_info) for s in subscriptions]


def pointer(entity) -> int:
    """The address a wait set reports for a ready `entity` (a subscription, a timer)."""
    return entity.handle.pointer


def executor_has_tasks(executor) -> bool:
    """Whether an rclpy executor has a task not done yet: a future's done callback (a service
    answer's), a coroutine to resume. (Its wake-up guard condition says less: every handler
    of an entity the executor ran triggers it too, so a loop that spun the executor whenever
    the guard was set spun it again at every turn, about 0.8 ms each on the 2-core machines.)"""
    return any(not task.done() for task, _, _ in list(getattr(executor, "_tasks", ())))


def timer_overdue_ns(timer) -> int | None:
    """How long `timer` has been due, in ns of its clock (0 or more), or None: not due yet,
    cancelled or destroyed. What a wait set would find ready, without a wait (0.5 us a timer
    here; a wait set's poll cost 0.2 ms in the realtime composed process)."""
    try:
        with timer.handle:
            left = timer.handle.time_until_next_call()
    except InvalidHandle:
        return None
    return None if left is None or left > 0 else -left


def call_timer(timer) -> None:
    """Run a ready `timer` as an executor does: mark it called (its next period starts), then
    its callback; nothing if it was cancelled or destroyed since the wait saw it ready."""
    try:
        with timer.handle:
            if timer.handle.is_timer_canceled():
                return
            timer.handle.call_timer()
    except InvalidHandle:
        return
    timer.callback()


def call_service(service) -> None:
    """Answer a ready `service` as an executor does (take the request, run the callback, send
    its response); nothing if the request was taken or the service destroyed since the wait
    saw it ready. For a plain (not coroutine) callback."""
    try:
        with service.handle:
            request, header = service.handle.service_take_request(service.srv_type.Request)
    except InvalidHandle:
        return
    if header is None:
        return
    service.send_response(service.callback(request, service.srv_type.Response()), header)


class FastWaitSets:
    """The fast backend's static wait sets.

    - the control wait set: the control-path subscriptions plus a stop guard condition and rclpy's
      SIGINT guard condition; the loop waits on it and takes messages itself;
    - the probe wait sets: everything else the nodes wait on (other subscriptions, guard
      conditions, clients, services, and the timers the loop leaves to an executor), in chunks
      of at most `POLL_CHUNK`, each only polled (timeout 0) to tell what is ready;
    - the events wait set: a chunk of the QoS event handlers at a time (:meth:`poll_events`).

    rcl_wait clears the entries of entities that were not ready, so each set is refilled before
    every wait (cheap: a few pointer copies).
    """

    def __init__(self, context, stop_guard) -> None:
        ok, reason = available()
        if not ok:
            raise RuntimeError(f"rclpy private fast path unavailable: {reason}")
        self._context = context
        self._sigint = SignalHandlerGuardCondition(context)
        self._guard_handles = (stop_guard.handle, self._sigint.handle)
        self._control_handles: tuple = ()
        self._others: list[tuple] = []

    def build(self, control: Sequence, slow_subs: Sequence, guards: Sequence,
              timers: Sequence, clients: Sequence, services: Sequence, events: Sequence = ()
              ) -> list[tuple[Callable, type, bool, Callable, object]]:
        """(Re)build the sets; returns one ``(take, msg_type, raw, callback, subscription,
        with_info)`` per control subscription (:func:`takers`). `timers`: those an executor
        runs (the loop checks its own with :func:`timer_overdue_ns`). `events`: the QoS event
        handlers (`rclpy.event_handler.EventHandler`) that :meth:`poll_events` polls."""
        kinds = ([(0, s.handle) for s in slow_subs] + [(1, g) for g in guards]
                 + [(2, t.handle) for t in timers] + [(3, c.handle) for c in clients]
                 + [(4, s.handle) for s in services])
        with self._context.handle:
            self._control_ws = _rclpy.WaitSet(len(control), len(self._guard_handles), 0, 0, 0, 0,
                                              self._context.handle)
            self._others = []
            for first in range(0, len(kinds), POLL_CHUNK):
                chunk = [tuple(e for kind, e in kinds[first:first + POLL_CHUNK] if kind == k)
                         for k in range(5)]
                self._others.append((_rclpy.WaitSet(*map(len, chunk), 0, self._context.handle),
                                     *chunk))
            self._events_ws = _rclpy.WaitSet(0, 0, 0, 0, 0, min(len(events), EVENT_CHUNK),
                                             self._context.handle)
        self._events = tuple(events)
        self._next_event = 0
        self._control_handles = tuple(s.handle for s in control)
        return takers(control)

    @property
    def others_chunks(self) -> int:
        """How many chunks :meth:`others_ready` polls the other entities in (0: none)."""
        return len(self._others)

    def wait_control(self, timeout_ns: int) -> None:
        """Wait until a control subscription has a message, stop/SIGINT, or the timeout."""
        ws = self._control_ws
        ws.clear_entities()
        for handle in self._control_handles:
            ws.add_subscription(handle)
        for handle in self._guard_handles:
            ws.add_guard_condition(handle)
        ws.wait(timeout_ns)

    def control_ready(self) -> list[int]:
        """The pointers (:func:`pointer`) of the control subscriptions the last
        :meth:`wait_control` found with a message."""
        return self._control_ws.get_ready_entities("subscription")

    def others_ready(self, chunk: int) -> tuple[set, set, bool]:
        """Poll chunk `chunk` (below :attr:`others_chunks`) of the other entities: ``(pointers
        of its ready subscriptions, of its ready services, whether a client, guard condition or
        timer of it is ready)``.

        A guard condition is consumed by the wait that saw it, so a ready one is triggered again
        for the executor.
        """
        ws, subs, guards, timers, clients, services = self._others[chunk]
        ws.clear_entities()
        for handle in subs:
            ws.add_subscription(handle)
        for guard in guards:
            ws.add_guard_condition(guard.handle)
        for handle in timers:
            ws.add_timer(handle)
        for handle in clients:
            ws.add_client(handle)
        for handle in services:
            ws.add_service(handle)
        ws.wait(0)
        ready_guards = ws.get_ready_entities("guard_condition") if guards else ()
        for guard in guards:
            if guard.handle.pointer in ready_guards:
                guard.trigger()
        return (set(ws.get_ready_entities("subscription")) if subs else set(),
                set(ws.get_ready_entities("service")) if services else set(),
                bool(ready_guards or (clients and ws.get_ready_entities("client"))
                     or (timers and ws.get_ready_entities("timer"))))

    def poll_events(self) -> list[tuple[object, object]]:
        """Poll the next `EVENT_CHUNK` QoS event handlers (in turn: each is polled once every
        ``len(events) / EVENT_CHUNK`` calls; an event stays ready until it is taken):
        ``[(handler, its event's data)]`` for those that had one, the data taken, as an
        executor does before it runs ``handler.execute(data)``."""
        events = self._events
        if not events:
            return []
        first = self._next_event % len(events)
        chunk = [events[(first + i) % len(events)] for i in range(min(EVENT_CHUNK, len(events)))]
        self._next_event = first + len(chunk)
        ws = self._events_ws
        ws.clear_entities()
        for handler in chunk:
            handler.add_to_wait_set(ws)
        ws.wait(0)
        taken = []
        for handler in chunk:
            if handler.is_ready(ws):
                data = handler.take_data()
                if data:
                    taken.append((handler, data))
        return taken

    def destroy(self) -> None:
        self._sigint.destroy()
