"""Issue 16, part 2: a paced ControlLoop whose control work overruns its period still answers
parameter and service requests and serves its timers within bounded time. Real rclpy nodes on the
fast backend.

No speed is asserted. The bounds are behaviour: a parameter answered within 1 s (the issue's
"within one second"; the loop forces a turn of the other entities every ``max_slow_wait_s``,
50 ms) and a 10 Hz timer served at least 5 times a second.
"""

import os
import time

import numpy as np
import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from amb_ros import rclpy_private
from amb_ros.common import STEADY, LoopStatistics
from amb_ros.executor import ControlLoop

PERIOD_S = 0.0005

pytestmark = pytest.mark.skipif(not rclpy_private.available()[0],
                                reason="the fast backend is not available for this rclpy")


def _busy(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _nodes(context):
    namespace = f"amb_rtexec_{os.getpid()}"
    server = rclpy.create_node("server", namespace=namespace, context=context)
    server.declare_parameter("gain", 1.0)
    client_node = rclpy.create_node("client", namespace=namespace, context=context)
    client = client_node.create_client(SetParameters, f"/{namespace}/server/set_parameters")
    return server, client_node, client


@pytest.mark.parametrize("extra_services", [0, 600])
def test_an_overrunning_loop_still_answers_parameters_and_serves_timers(context, extra_services):
    """No idle time at all: the other entities get forced turns only, each of which polls the
    chunk of them polled longest ago and those not polled for 0.2 s. With 600 services more
    (39 chunks: one a forced turn would take 4 s to come round) the answer is still within
    the second."""
    server, client_node, client = _nodes(context)
    for i in range(extra_services):
        server.create_service(SetParameters, f"extra_{i}", lambda request, response: response)
    fired = []
    server.create_timer(0.1, lambda: fired.append(time.monotonic()), clock=STEADY)
    loop = ControlLoop([server, client_node], context, backend="fast")
    ticks = []

    def overrun(deadline):      # each period's work takes 1.9 periods: the loop never idles
        ticks.append(deadline)  # (the next deadline is 0.1 periods on, less than an idle turn)
        _busy(1.9 * PERIOD_S)

    try:
        deadline = time.monotonic() + 30.0
        loop.spin(until=lambda: client.service_is_ready() or time.monotonic() > deadline)
        assert client.service_is_ready(), "no parameter service within 30 s (discovery)"
        loop.set_periodic(PERIOD_S, overrun)
        request = SetParameters.Request(
            parameters=[Parameter("gain", value=2.0).to_parameter_msg()])
        t0, sent = time.monotonic(), []

        def until():   # overrunning for 1 s first, then the request, in one spin (a new spin
            now = time.monotonic()    # rebuilds the loop's sets, its first turn polls all)
            if not sent and now > t0 + 1.0:
                sent.append((now, client.call_async(request)))
            return bool(sent) and (sent[0][1].done() or now > sent[0][0] + 10.0)

        loop.spin(until=until)
        answered, future = time.monotonic() - sent[0][0], sent[0][1]
        t1 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() > t1 + 2.0)
        assert future.done() and future.result().results[0].successful
        assert answered <= 1.0, f"parameter answered after {answered:.3f} s"
        assert server.get_parameter("gain").value == 2.0
        timer_rate = sum(1 for t in fired if t > t1) / 2.0
        assert timer_rate >= 5.0, f"10 Hz timer served {timer_rate:.1f} times a second"
        assert loop.slow_forced > 0, "the other entities never had a forced turn"
        assert ticks, "the periodic callback never ran"
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()



def test_timers_are_served_when_every_idle_time_is_shorter_than_the_poll(context):
    """Each period leaves an idle time of 0.45 periods (the other entities' turn runs there),
    and the poll of the other entities costs more than that (300 services here: about 0.4 ms;
    the realtime composed process's 43 services cost 0.2 ms against its 0.15 ms of idle
    time). A 10 Hz timer is still served at least 5 times a second: the timers come before
    the poll. The timer publishes a message to a subscription of the loop, which a turn can
    take only after the poll: it gets at least 5 a second too, as a turn that leaves work
    makes a later one a forced turn. (With the timers after the poll, and a turn counted as
    taken whatever it left, neither was served at all, and the realtime status line came
    seconds late.)"""
    server, client_node, _ = _nodes(context)
    for i in range(300):
        server.create_service(SetParameters, f"extra_{i}", lambda request, response: response)
    fired, received = [], []
    publisher = server.create_publisher(Float64MultiArray, "ticks", 10)

    def fire():
        fired.append(time.monotonic())
        publisher.publish(Float64MultiArray(data=[fired[-1]]))

    server.create_timer(0.1, fire, clock=STEADY)
    client_node.create_subscription(Float64MultiArray, "ticks",
                                    lambda msg: received.append(time.monotonic()), 10)
    loop = ControlLoop([server, client_node], context, backend="fast")
    loop.set_periodic(PERIOD_S, lambda deadline: _busy(0.55 * PERIOD_S))
    try:
        t0 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() > t0 + 0.5)
        t1 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() > t1 + 2.0)
        timer_rate = sum(1 for t in fired if t > t1) / 2.0
        assert timer_rate >= 5.0, f"10 Hz timer served {timer_rate:.1f} times a second"
        taken_rate = sum(1 for t in received if t > t1) / 2.0
        assert taken_rate >= 5.0, f"{taken_rate:.1f} messages a second taken of 10"
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def test_a_poll_longer_than_the_idle_time_is_taken_in_chunks_without_forced_turns(context):
    """The idle time is 0.7 periods (about 0.29 ms to the deadline), a poll of all 600 services
    costs far more (2.4 ms here), one chunk of `rclpy_private.POLL_CHUNK` far less (0.05 ms):
    the idle turns poll the chunks in turn, so the other entities need few forced turns
    (0 a second here; a whole poll that waits for the forced turn made 16 a second), and a
    service request is still answered."""
    server, client_node, _ = _nodes(context)
    for i in range(600):
        server.create_service(SetParameters, f"extra_{i}", lambda request, response: response)
    client = client_node.create_client(SetParameters, f"{server.get_namespace()}/extra_0")
    loop = ControlLoop([server, client_node], context, backend="fast")
    try:
        deadline = time.monotonic() + 30.0
        loop.spin(until=lambda: client.service_is_ready() or time.monotonic() > deadline)
        assert client.service_is_ready(), "no service within 30 s (discovery)"
        loop.set_periodic(PERIOD_S, lambda deadline: _busy(0.3 * PERIOD_S))
        t0 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() > t0 + 0.5)   # the poll costs averaged
        forced, t1 = loop.slow_forced, time.monotonic()
        future = client.call_async(SetParameters.Request())
        loop.spin(until=lambda: time.monotonic() > t1 + 2.0)
        assert future.done(), "the service request was not answered in 2 s"
        forced_rate = (loop.slow_forced - forced) / 2.0
        # at most 20 a second can come (one every `max_slow_wait_s`): 0 here quiet and beside
        # two CPU hogs, 6 once in a whole suite beside them; a whole poll that waits for the
        # forced turn made 16
        assert forced_rate < 10.0, f"{forced_rate:.1f} forced turns a second"
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def _slow_timers(node, n: int, busy_s: float) -> list[int]:
    """`n` timers of 1 ms on `node`, timer i appending i to the list returned, then busy for
    `busy_s`."""
    fired: list[int] = []

    def slow(i):
        fired.append(i)
        _busy(busy_s)

    for i in range(n):
        node.create_timer(0.001, lambda i=i: slow(i), clock=STEADY)
    return fired


def test_a_bounded_turn_runs_the_timer_due_longest_first_so_none_starves(context):
    """Each timer here outlasts the turn's deadline, so a bounded turn runs one of them: the
    next turns run the one due longest, and within as many turns as there are timers each has
    run (a fixed order ran the first one only, turn after turn)."""
    server, client_node, _ = _nodes(context)
    fired = _slow_timers(server, 3, 0.01)
    loop = ControlLoop([server, client_node], context, backend="fast")
    try:
        loop._build()
        time.sleep(0.01)                          # every timer is due, and stays due
        for _ in range(3):
            loop._service_slow(deadline=time.monotonic() + 0.005)
        assert len(fired) == 3 and sorted(fired) == [0, 1, 2], fired
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def test_a_timer_that_cost_more_than_the_time_left_waits_for_the_next_turn(context):
    """After the turn's first timer, a timer starts only if what it cost before fits before the
    deadline: two timers of 5 ms each and a turn of 7 ms run one, and say they left the other,
    which the next turn runs. A forced turn runs its first timer, past the deadline, only if it
    has been due for `max_slow_wait_s`."""
    server, client_node, _ = _nodes(context)
    fired = _slow_timers(server, 2, 0.005)
    loop = ControlLoop([server, client_node], context, backend="fast")
    try:
        loop._build()
        time.sleep(0.01)
        assert not loop._service_slow(deadline=None), "work left, it says"   # costs learnt
        assert sorted(fired) == [0, 1], fired
        fired.clear()
        time.sleep(0.01)
        assert loop._service_slow(deadline=time.monotonic() + 0.007), "no work left, it says"
        assert len(fired) == 1, fired
        assert not loop._service_slow(deadline=None)
        assert len(fired) == 3 and sorted(fired[1:]) == [0, 1], fired
        fired.clear()
        loop.max_slow_wait_s = 10.0             # due for less than that: it waits
        time.sleep(0.01)
        assert loop._service_slow(deadline=time.monotonic() - 1.0, forced=True)
        assert fired == [], fired
        loop.max_slow_wait_s = 0.005            # due for longer: the first runs
        assert loop._service_slow(deadline=time.monotonic() - 1.0, forced=True)
        assert len(fired) == 1, fired
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def test_the_other_entities_turn_ends_at_its_deadline_and_leaves_the_rest_ready(context):
    """`_service_slow(deadline)`: between two entities, a passed deadline ends the turn, which
    says it left work; the timers not yet run are still ready at the next turn, which runs
    them (no time measured: the deadline is already past, or there is none)."""
    server, client_node, _ = _nodes(context)
    fired = []
    for i in range(3):
        server.create_timer(0.001, lambda i=i: fired.append(i), clock=STEADY)
    loop = ControlLoop([server, client_node], context, backend="fast")
    try:
        loop._build()
        time.sleep(0.01)                          # every timer is due
        assert loop._service_slow(deadline=time.monotonic()), "no work left, it says"
        assert fired == [], "a turn whose deadline had passed ran a timer"
        assert not loop._service_slow(deadline=None), "work left, it says"
        assert sorted(fired) == [0, 1, 2], fired
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def test_the_executor_is_spun_for_its_tasks_not_for_its_own_wake_up(context):
    """A parameter answered through the executor (the service, and the client's answer: a
    task of the executor's own, which the loop finds without the executor's wake-up guard
    condition), then only a plain 2 ms timer, which the loop runs itself: no more executor
    spins. (The realtime graph's case, where the guard kept the executor spinning, is in
    tests/test_realtime_run.py.)"""
    server, client_node, client = _nodes(context)
    fired = []
    server.create_timer(0.002, lambda: fired.append(1), clock=STEADY)
    loop = ControlLoop([server, client_node], context, backend="fast")
    try:
        deadline = time.monotonic() + 30.0
        loop.spin(until=lambda: client.service_is_ready() or time.monotonic() > deadline)
        assert client.service_is_ready(), "no parameter service within 30 s (discovery)"
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter("gain", value=3.0).to_parameter_msg()]))
        loop.spin(until=lambda: future.done() or time.monotonic() > deadline)
        assert future.done() and future.result().results[0].successful
        assert loop.slow_spins > 0               # the answer went through the executor
        spins, before = loop.slow_spins, len(fired)
        t0 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() > t0 + 1.0)
        assert len(fired) - before > 50, "the 2 ms timer was not served"
        assert loop.slow_spins - spins <= 2, (
            f"{loop.slow_spins - spins} executor spins in 1 s with no task of its own")
    finally:
        loop.destroy()
        server.destroy_node()
        client_node.destroy_node()


def test_loop_statistics_percentiles_are_numpys_linear_percentiles():
    """`LoopStatistics.compute_percentiles_us` (one partition) against np.percentile (within
    1e-12: its interpolation rounds differently): windows of 1 to 4,000 values (300 of 1-39),
    a window that has wrapped, and many ties (values on a grid of 8)."""
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 7, 100, 3999, 4000, 9000, *rng.integers(1, 40, size=300)):
        for values in (rng.exponential(1e-5, size=n), 1e-6 * rng.integers(0, 8, size=n)):
            stats = LoopStatistics(window=4000)
            for v in values:
                stats.record_compute(v)
            window = stats._compute[:min(n, 4000)]
            assert np.allclose(stats.compute_percentiles_us(),
                               1e6 * np.percentile(window, [50, 99]), rtol=1e-12, atol=0.0), n


def test_a_periodic_callback_moves_its_next_deadline_by_the_shift_it_returns(context):
    """A clock that is not the host's (an I/O board's samples): the callback's returned shift
    moves its next deadline, clipped to half a period; None keeps the period. Deadlines are
    computed, not measured, so each step is the period plus the shift, or whole periods more
    where the loop skipped some (a busy machine)."""
    node = rclpy.create_node("pacer", namespace=f"amb_rtshift_{os.getpid()}", context=context)
    loop = ControlLoop([node], context, backend="fast")
    shifts = [None, 0.2 * PERIOD_S, -0.3 * PERIOD_S, 2.0 * PERIOD_S, -2.0 * PERIOD_S]
    deadlines = []

    def tick(deadline):
        deadlines.append(deadline)
        return shifts[len(deadlines) % len(shifts)]

    try:
        loop.set_periodic(PERIOD_S, tick)
        loop.spin(until=lambda: len(deadlines) >= 200)
    finally:
        loop.destroy()
        node.destroy_node()
    steps = np.diff(deadlines)
    applied = np.array([0.0 if s is None else np.clip(s, -0.5 * PERIOD_S, 0.5 * PERIOD_S)
                        for s in (shifts[(i + 1) % len(shifts)]
                                  for i in range(len(steps)))])
    periods = (steps - applied) / PERIOD_S
    assert np.allclose(periods, np.round(periods), atol=1e-6), periods
    assert np.all(np.round(periods) >= 1)


def test_requests_from_outside_are_answered_by_the_loop_without_an_executor_spin(context):
    """A parameter set and a Trigger request from another participant, while the loop is paced
    at T_S: the loop answers both itself (the services' plain callbacks), with no executor spin
    (1-1.7 ms each on the 2-core machines, a request took two to four: that many periods)."""
    import threading

    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    namespace = f"amb_rtsrv_{os.getpid()}"
    server = rclpy.create_node("server", namespace=namespace, context=context)
    server.declare_parameter("gain", 1.0)
    calls = []

    def trigger(request, response):
        calls.append(time.monotonic())
        response.success, response.message = True, "done"
        return response

    server.create_service(Trigger, "~/levitate", trigger)
    outside = rclpy.Context()
    rclpy.init(context=outside, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    client_node = rclpy.create_node("cnc", namespace=namespace, context=outside)
    set_params = client_node.create_client(SetParameters, f"/{namespace}/server/set_parameters")
    levitate = client_node.create_client(Trigger, f"/{namespace}/server/levitate")
    client_exec = SingleThreadedExecutor(context=outside)
    client_exec.add_node(client_node)
    client_thread = threading.Thread(target=client_exec.spin, daemon=True)
    client_thread.start()
    loop = ControlLoop([server], context, backend="fast")
    loop.set_periodic(PERIOD_S, lambda deadline: None)
    try:
        deadline = time.monotonic() + 30.0
        loop.spin(until=lambda: (set_params.service_is_ready() and levitate.service_is_ready())
                  or time.monotonic() > deadline)
        assert set_params.service_is_ready() and levitate.service_is_ready(), "discovery"
        spins = loop.slow_spins
        answers = [set_params.call_async(SetParameters.Request(
            parameters=[Parameter("gain", value=2.0).to_parameter_msg()])),
            levitate.call_async(Trigger.Request())]
        deadline = time.monotonic() + 10.0
        loop.spin(until=lambda: all(f.done() for f in answers) or time.monotonic() > deadline)
        assert all(f.done() for f in answers), "a request was not answered within 10 s"
        assert answers[0].result().results[0].successful and server.get_parameter(
            "gain").value == 2.0
        assert answers[1].result().success and len(calls) == 1
        assert loop.slow_spins == spins, f"{loop.slow_spins - spins} executor spins"
    finally:
        loop.destroy()
        server.destroy_node()
        client_exec.shutdown()
        client_thread.join(timeout=5.0)
        client_node.destroy_node()
        rclpy.shutdown(context=outside)


def test_deferred_work_waits_for_the_turn_in_realtime_and_not_in_lockstep(context):
    """`DeferredWork`: a per-sample callback's log lines and records. Realtime: queued, done in
    order by the node's steady timer, a few a turn, the oldest dropped beyond the limit, all
    of it before the node goes; lockstep: at once."""
    from amb_ros.common import DeferredWork

    node = rclpy.create_node("deferred", namespace=f"amb_defer_{os.getpid()}",
                             context=context)
    try:
        timers = len(list(node.timers))
        done = []
        at_once = DeferredWork(node, realtime=False)
        at_once.call(lambda: done.append("lockstep"))
        assert done == ["lockstep"] and len(list(node.timers)) == timers
        work = DeferredWork(node, realtime=True, per_turn=3, limit=5)
        assert len(list(node.timers)) == timers + 1          # its turn: a steady timer
        for i in range(7):
            work.call(lambda i=i: done.append(i))
        assert done == ["lockstep"] and work.dropped == 2    # 0 and 1 dropped: the oldest
        work.run()
        assert done == ["lockstep", 2, 3, 4]
        loop = ControlLoop([node], context, backend="fast")
        try:
            t0 = time.monotonic()
            loop.spin(until=lambda: len(done) == 6 or time.monotonic() > t0 + 10.0)
        finally:
            loop.destroy()
        assert done == ["lockstep", 2, 3, 4, 5, 6], "the timer did not run the rest"
        timer = list(node.timers)[-1]
        assert timer.is_canceled(), "an idle queue's timer stays armed"
        work.call(lambda: done.append("last"))
        assert not timer.is_canceled()                       # armed while work waits
        work.run_all()
        assert done[-1] == "last" and timer.is_canceled()
    finally:
        node.destroy_node()


def test_qos_events_reach_their_callbacks_without_an_executor_spin(context):
    """A publisher whose QoS a subscription cannot take (best effort offered, reliable
    requested): both QoS events reach their callbacks from the paced loop itself, and rclpy's
    default warnings of every other entity are polled too, with no executor spin (0.15-1.7 ms
    each on the 2-core machines, one every 0.5 s before: six periods at the machine's slow
    speed)."""
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    node = rclpy.create_node("qos_events", namespace=f"amb_rtqos_{os.getpid()}",
                             context=context)
    seen = {"requested": [], "offered": []}
    node.create_subscription(
        Float64MultiArray, "~/topic", lambda msg: None,
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
        event_callbacks=SubscriptionEventCallbacks(
            incompatible_qos=lambda info: seen["requested"].append(info.last_policy_kind)))
    node.create_publisher(
        Float64MultiArray, "~/topic",
        QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
        event_callbacks=PublisherEventCallbacks(
            incompatible_qos=lambda info: seen["offered"].append(info.last_policy_kind)))
    for k in range(10):   # more handlers than one poll takes: the chunks go round
        node.create_publisher(Float64MultiArray, f"~/other_{k}", 1)
    loop = ControlLoop([node], context, backend="fast")
    loop.set_periodic(PERIOD_S, lambda deadline: None)
    spins, spin_once = [], loop._slow.spin_once

    def counted(timeout_sec=None):    # the real executor's spin, counted
        spins.append(timeout_sec)
        return spin_once(timeout_sec=timeout_sec)

    loop._slow.spin_once = counted
    try:
        deadline = time.monotonic() + 20.0
        loop.spin(until=lambda: (seen["requested"] and seen["offered"])
                  or time.monotonic() > deadline)
        assert seen["requested"] and seen["offered"], f"QoS events within 20 s: {seen}"
        assert len(list(node.waitables)) > rclpy_private.EVENT_CHUNK
        assert not spins and loop.slow_spins == 0, f"{len(spins)} executor spins"
    finally:
        loop.destroy()
        node.destroy_node()
