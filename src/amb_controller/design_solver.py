"""Observer designs solved in a process of their own, for a controller in realtime.

A new T_sigma or mode needs the observer's Kalman design for it (a Riccati equation, 7-11 ms
on the 2-core machines). Solved in the loop's thread, in the parameter callback or in the
sample that switches, that is 14-22 periods without an answer: across a board, a sensor
watchdog fault (README "Changing T_sigma and the mode while it levitates"). A thread does not
help (the GIL: a loop sleeping 0.2 ms per turn next to a thread solving designs woke up to
4-7.6 ms late). `DesignSolver` sends the design's arguments (`observer.solve_design`) to a
spawned process and takes the solved designs back into `observer._DESIGNS` when they are
there (`poll`, a non-blocking look at a pipe); the controller side takes the new settings at
the first sample after they are (`ControllerSide`'s `design_solver`). Lockstep and offline runs
have none: there the design is solved where the settings are given, and they are taken at the
next sample, as logged.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal

from amb_controller import observer

__all__ = ["DesignSolver", "retune_niceness", "worker_low_priority"]

#: the lowest niceness there is
LOWEST_NICE = 19
#: niceness steps between a realtime node and its worker processes (harmonic retunes, designs):
#: 20 below the node, at most 19 (at the realtime -20 a worker runs as an ordinary process, at
#: 0 as the lowest; at an absolute 19 behind ordinary busy processes its second of imports took
#: minutes)
RETUNE_NICE_STEPS = 20


def retune_niceness(node_niceness: int) -> int:
    return min(LOWEST_NICE, node_niceness + RETUNE_NICE_STEPS)


def worker_low_priority(parent_pid: int, niceness: int) -> None:
    """In a node's worker process before its first task: `niceness`, and an end with the
    node's process however that ends."""
    os.setpriority(os.PRIO_PROCESS, 0, niceness)
    # PR_SET_PDEATHSIG = 1 ...
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)
    if os.getppid() != parent_pid:   # ... also when that ended while this one started
        os._exit(0)


class DesignSolver:
    """One spawned process that solves observer designs in order (`request`, `poll`)."""

    def __init__(self) -> None:
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        niceness = retune_niceness(os.getpriority(os.PRIO_PROCESS, 0))
        self._process = context.Process(target=_serve, args=(child, os.getpid(), niceness),
                                        daemon=True, name="amb-design-solver")
        self._process.start()
        child.close()
        self._waiting: dict[tuple, object] = {}   # key -> the model it is for
        self.errors: list[str] = []                # designs the process could not solve

    def request(self, kalman: observer.KalmanObserver, model, tuning) -> None:
        """Have the design of (model, tuning) for `kalman` solved, unless it is or will be."""
        key = kalman.design_key(model, tuning)
        if key in self._waiting or kalman.prepared(model, tuning) or not self.alive:
            return
        self._waiting[key] = model
        self._conn.send((key, kalman.design_arguments(model, tuning)))

    def poll(self) -> None:
        """Take the designs solved since the last call into `observer._DESIGNS`."""
        try:
            while self._conn.poll():
                key, design, error = self._conn.recv()
                model = self._waiting.pop(key, None)
                if error:
                    self.errors.append(error)
                elif model is not None:
                    observer.store_design(key, design._replace(model=model))
        except (EOFError, OSError):     # the process ended: nothing more will come
            self._waiting.clear()

    @property
    def waiting(self) -> bool:
        """Whether a requested design has not come back yet (`poll` takes those that did)."""
        return bool(self._waiting)

    @property
    def pid(self) -> int | None:
        """The solver process's pid."""
        return self._process.pid

    @property
    def alive(self) -> bool:
        """False once the process has ended (the caller then solves where it is)."""
        return self._process.is_alive()

    def close(self) -> None:
        """End the process (and wait for it, at most 2 s)."""
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=2.0)
        self._conn.close()


def _serve(conn, parent_pid: int, niceness: int) -> None:
    """The solver process: `(key, arguments)` in, `(key, design without its model, error)`
    out, until None."""
    worker_low_priority(parent_pid, niceness)
    while True:
        try:
            request = conn.recv()
        except EOFError:
            return
        if request is None:
            return
        key, arguments = request
        try:
            design = observer.solve_design(*arguments)._replace(model=None)
            conn.send((key, design, ""))
        except Exception as err:  # noqa: BLE001 - reported to the caller, the process goes on
            conn.send((key, None, f"{type(err).__name__}: {err}"))
