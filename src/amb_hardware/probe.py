"""The example transport's timing without ROS (no rclpy): the board emulator free-running on
its own clock and a host loop that answers every sample at once (`Hardware` over `UdpBoard`).

``python -m amb_hardware.probe [--seconds 10] [--config rtp1] [--fifo-priority P]`` prints one
JSON object: the host's fault report (lost, late, duplicated, out of order, corrupted) and the
board's summary (periods, overruns, missed periods, references that came after their period,
period lateness and the round trip sample -> reference, p50 / p99 / max in us).  Both watchdogs
are set to 1 s, so that a stall of the machine shows in the figures instead of ending the run.
A benchmark, not a test: the figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from amb_actuators.landing import landing_currents
from amb_model import load_table
from amb_model.config import load_parameters
from amb_model.configs import DEFAULT_CONFIG, config_path

from . import emulator
from .interface import Hardware, HardwareConfig
from .udp import UdpBoard

WATCHDOG_S = 1.0


def measure(config: str | Path = DEFAULT_CONFIG, seconds: float = 10.0,
            fifo_priority: int = 0) -> dict:
    """Run the probe (module docstring) and return its figures."""
    path = config_path(config)
    model = load_table(path)
    params = load_parameters(path)
    params["hardware.watchdog_s"] = WATCHDOG_S
    with tempfile.TemporaryDirectory(prefix="amb_probe_") as directory:
        board_config = Path(directory) / "board.yaml"
        board_config.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
            k: v if isinstance(v, (str, bool, int, float)) else list(v)
            for k, v in params.items()}}}))
        proc, port = emulator.spawn(board_config, landed=True, fifo_priority=fifo_priority)
        try:
            hw = Hardware(UdpBoard(port))
            hw.configure(model, HardwareConfig.from_parameters(params), landing_currents(model))
            try:
                for _ in range(100):       # bounded: the board answers the hello
                    if hw.read(0.1) is not None:
                        break
                    hw.driver.hello()
                hw.enable()
                answered = 0
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    reading = hw.read(0.01)
                    if reading is not None:
                        hw.write(np.zeros(10), reading.seq)
                        answered += 1
                report = hw.fault_report()
            finally:
                hw.close()
        finally:
            board = emulator.stop(proc)
    return {"seconds": seconds, "fifo_priority": fifo_priority, "answered": answered,
            "host": report.counters(), "board": board}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m amb_hardware.probe",
                                     description="UDP transport timing against the emulator")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--fifo-priority", type=int, default=0, metavar="P",
                        help="this process and the emulator under SCHED_FIFO at priority P")
    args = parser.parse_args(argv)
    if args.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo_priority))
        except (OSError, ValueError) as err:
            print(f"amb_hardware.probe: SCHED_FIFO {args.fifo_priority} refused: {err}",
                  file=sys.stderr)
            return 2
    print(json.dumps(measure(args.config, args.seconds, args.fifo_priority), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
