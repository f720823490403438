"""`amb_ros.common.diagnostic_array_cdr`: the bytes the nodes publish on /diagnostics are as
long as rclpy's own serialisation of the same DiagnosticArray and rclpy reads them back to that
message, for every string length modulo 4 (the CDR alignment), empty and non-ASCII strings,
several statuses and any number of values. (rclpy's bytes differ in the alignment padding
alone, which it does not clear; these are zeros.)"""

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message, serialize_message

from amb_ros.common import diagnostic_array_cdr

LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
          DiagnosticStatus.STALE)


def _text(rng) -> str:
    return "".join(rng.choice(list("abcXYZ_09 .:;/µ°Ω")) for _ in range(rng.integers(0, 13)))


def _message(stamp_ns, statuses) -> DiagnosticArray:
    msg = DiagnosticArray(status=[
        DiagnosticStatus(level=level if isinstance(level, bytes) else bytes((level,)), name=name,
                         message=message, hardware_id=hardware_id,
                         values=[KeyValue(key=k, value=v) for k, v in values])
        for level, name, message, hardware_id, values in statuses])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return msg


@pytest.mark.parametrize("seed", range(20))
def test_diagnostic_bytes_are_rclpys_serialisation_of_the_same_message(seed):
    rng = np.random.default_rng(seed)
    stamp_ns = int(rng.integers(0, 2**31)) * 1_000_000_000 + int(rng.integers(0, 10**9))
    statuses = [(LEVELS[rng.integers(4)] if rng.random() < 0.5 else int(rng.integers(4)),
                 _text(rng), _text(rng), _text(rng),
                 [(_text(rng), _text(rng)) for _ in range(rng.integers(0, 6))])
                for _ in range(rng.integers(0, 4))]
    expected = _message(stamp_ns, statuses)
    data = diagnostic_array_cdr(stamp_ns, statuses)
    assert len(data) == len(serialize_message(expected))
    assert deserialize_message(data, DiagnosticArray) == expected
