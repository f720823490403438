"""Where a ControlLoop's thread spends each period: `amb run` with its loop's pieces timed.

Usage: python bench/loop_budget.py AMB_RUN_ARGS...
  e.g. python bench/loop_budget.py --hardware udp --timing realtime --composed --nice -20 \
           --fifo-priority 5 --command-delay-samples 2 --duration 10 --no-status

Runs ``amb run`` in this process with the ControlLoop's callbacks, DDS takes, waits, periodic
tick and other entities' turn wrapped in timers, and prints at exit, per period (per tick in
realtime, per plant answer in lockstep), the thread CPU time and wall time of each piece and
how often it ran. ``spin_fast total`` is the loop's whole time; what the pieces leave of it is
the loop's own code. Each wrapped call costs about 1 us more than it would (the wrapper), so
compare pieces, and versions under the same wrapping (`PYTHONPATH=OLD/src`), not the totals
with `amb bench`.
"""

from __future__ import annotations

import atexit
import collections
import sys
import time

from amb_ros import executor

cpu: collections.Counter = collections.Counter()
wall: collections.Counter = collections.Counter()
calls: collections.Counter = collections.Counter()


def _timed(name: str, fn):
    thread_time, perf = time.thread_time, time.perf_counter

    def timed(*args):
        c0, w0 = thread_time(), perf()
        try:
            return fn(*args)
        finally:
            cpu[name] += thread_time() - c0
            wall[name] += perf() - w0
            calls[name] += 1
    return timed


def _entries(entries: list, what: str) -> list:
    out = []
    for take, msg_type, raw, callback, sub, with_info in entries:
        topic = sub.topic_name.rsplit("/", 2)
        topic = "/".join(topic[-2:])
        out.append((_timed(f"{what} take {topic}", take), msg_type, raw,
                    _timed(f"callback {topic} {callback.__qualname__}", callback), sub,
                    with_info))
    return out


_build = executor.ControlLoop._build


def _timed_build(self) -> None:
    _build(self)
    self._fast = _entries(self._fast, "first pass")
    self._ring = _entries(self._ring, "later pass")
    waits = self._waits
    if not getattr(waits, "_amb_timed", False):
        waits.wait_control = _timed("wait", waits.wait_control)
        waits._amb_timed = True


_set_periodic = executor.ControlLoop.set_periodic


def _timed_periodic(self, period_s, callback) -> None:
    _set_periodic(self, period_s, _timed("tick", callback))


def _report() -> None:
    periods = max(calls["tick"], max((n for k, n in calls.items() if "current_ref" in k
                                      and k.startswith("callback")), default=0), 1)
    print(f"--- per period ({periods} periods): thread CPU us, wall us, calls", file=sys.stderr)
    for name in sorted(cpu, key=lambda k: -cpu[k]):
        print(f"{name[:72]:72s} {cpu[name] / periods * 1e6:8.1f} "
              f"{wall[name] / periods * 1e6:8.1f} {calls[name] / periods:6.2f}", file=sys.stderr)


def main(argv: list[str]) -> int:
    executor.ControlLoop._build = _timed_build
    executor.ControlLoop.set_periodic = _timed_periodic
    executor.ControlLoop._service_slow = _timed("other entities' turn",
                                                executor.ControlLoop._service_slow)
    executor.ControlLoop._spin_fast = _timed("spin_fast total", executor.ControlLoop._spin_fast)
    atexit.register(_report)
    from amb_bringup.cli import main as amb
    return amb(["run", *argv])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
