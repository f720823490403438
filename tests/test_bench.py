"""`amb bench` runs briefly and prints every field it promises (a benchmark, not a test: no
wall-clock figure is judged here)."""

import json
import subprocess
import sys

import pytest

from amb_bringup import bench

TARGETS = {"control path compute p99 (no DDS)", "controller node's share p99 (no DDS)",
           "composed lockstep / in-process static wait-set ring",
           "realtime late samples, worst run",
           "realtime samples without a fresh command, worst run",
           "realtime samples per second, worst run", "processes lockstep",
           "processes lockstep / process ring floor", "amb sim, one scenario, full plant",
           "many scenarios together"}


@pytest.mark.timeout(240)
def test_amb_bench_prints_floors_spreads_targets_and_the_machine():
    proc = subprocess.run(
        [sys.executable, "-m", "amb_bringup.cli", "bench", "--seconds", "0.3",
         "--realtime-seconds", "0.5", "--repeats", "1", "--sim-seconds", "0.05",
         "--samples", "200"],
        check=False, capture_output=True, text=True, timeout=220)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["cpu_count"] >= 1 and report["cpu_model"]
    for name in ("ring_static_wait_set", "ring_control_loop", "ring_default_executor",
                 "ring_processes", "sim_s_per_wall_s"):
        assert set(report[name]) == {"min", "median", "max", "runs"}, name
        assert report[name]["min"] <= report[name]["median"] <= report[name]["max"]
    for name in ("lockstep_composed", "lockstep_composed_default_executor",
                 "lockstep_composed_public_backend", "lockstep_processes"):
        assert set(report[name]["cycles_per_s"]) == {"min", "median", "max", "runs"}, name
    realtime = report["realtime_composed"]
    for key in ("late_share", "no_fresh_command_share", "rate_hz"):
        assert key in realtime, key
    assert "p99" in realtime["lateness_us"]
    assert {"control_path_us_p99", "controller_us_p99"} <= set(report["control_path_compute"])
    transport = report["udp_transport"]
    for key in ("round_trip_us_p50", "round_trip_us_p99", "period_lateness_us_p50",
                "period_lateness_us_p99", "late_or_lost_sample_share", "command_missing_share"):
        assert set(transport[key]) == {"min", "median", "max", "runs"}, key
    assert transport["periods"]["median"] > 0
    assert "UDP transport to the board emulator (medians): round trip" in proc.stderr
    assert {t["target"] for t in report["targets"]} == TARGETS
    for target in report["targets"]:
        assert {"reached", "goal", "ratio", "met", "note"} <= set(target)
    # the targets as a table on stderr, with the machine
    assert "| target | reached | goal | ratio | met | note |" in proc.stderr
    assert f"{report['cpu_count']} cores" in proc.stderr


def test_spread_is_min_median_max_of_the_runs():
    assert bench.spread([3.0, 1.0, 2.0]) == {"min": 1.0, "median": 2.0, "max": 3.0,
                                             "runs": [3.0, 1.0, 2.0]}


def test_targets_judge_ratios_in_the_right_direction():
    report = {"control_path_compute": {"control_path_us_p99": {"median": 200.0},
                                       "control_path_us_p50": {"median": 150.0},
                                       "controller_us_p99": {"median": 25.0},
                                       "controller_us_p50": {"median": 20.0}},
              "sim_s_per_wall_s": {"median": 40.0}}
    by_name = {t["target"]: t for t in bench.targets(report)}
    assert by_name["control path compute p99 (no DDS)"]["ratio"] == pytest.approx(0.5)
    assert not by_name["control path compute p99 (no DDS)"]["met"]
    assert by_name["controller node's share p99 (no DDS)"]["met"]
    assert by_name["amb sim, one scenario, full plant"]["ratio"] == pytest.approx(2.0)
    assert not by_name["many scenarios together"]["met"]


def test_every_target_is_listed_also_when_its_measurement_is_missing():
    listed = bench.targets({})
    assert {t["target"] for t in listed} == TARGETS
    assert not any(t["met"] for t in listed)


def test_a_floor_that_went_round_not_once_is_not_measured():
    """A short window on a slow start can leave a floor ring at 0 cycles/s (the fresh-clone
    suite's `--seconds 0.3` run of the process ring did): its ratio is not measured, not a
    division by zero."""
    zero = bench.spread([0.0, 0.0, 0.0])
    report = {"ring_static_wait_set": zero, "ring_processes": zero,
              "lockstep_composed": {"cycles_per_s": bench.spread([3000.0])},
              "lockstep_processes": {"cycles_per_s": bench.spread([1000.0])}}
    by_name = {t["target"]: t for t in bench.targets(report)}
    for name in ("composed lockstep / in-process static wait-set ring",
                 "processes lockstep / process ring floor"):
        assert by_name[name]["ratio"] is None and not by_name[name]["met"], name
        assert by_name[name]["note"] == "not measured", name
    assert by_name["processes lockstep"]["reached"] == 1000.0
