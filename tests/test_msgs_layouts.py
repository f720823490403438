"""Layouts: round trip, and each kind of malformed message refused with a telling error."""

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from amb_msgs_py import (
    ALL_LAYOUTS,
    COMMAND,
    DISTURBANCE,
    POSITION,
    Arrival,
    LabelError,
    LayoutError,
    LengthError,
    NonFiniteError,
    SequenceMonitor,
)


@pytest.mark.parametrize("layout", ALL_LAYOUTS, ids=lambda layout: layout.name)
def test_round_trip(layout):
    values = np.linspace(-1.0, 1.0, layout.size)
    msg = layout.pack(values, seq=42, t_sample=0.021, t_origin_wall=1.7e9)
    sample = layout.unpack(msg)
    assert (sample.seq, sample.t_sample, sample.t_origin_wall) == (42, 0.021, 1.7e9)
    np.testing.assert_array_equal(sample.values, values)
    assert msg.layout.dim[0].size == len(msg.data) == layout.size + 3


def test_labels_name_every_element_with_unit():
    assert POSITION.label.startswith("seq[1],t_sample[s],t_origin_wall[s],dx[m],dy[m],dz[m]")
    assert "phi_y[rad]" in POSITION.label and "v_phi_y[rad/s]" in POSITION.label
    assert DISTURBANCE.names == ("Fx", "Fy", "Fz", "Mx", "My")
    assert COMMAND.names == ("Fx", "Fy", "Fz", "Mx", "My", "landing_currents")


def test_wrong_length_is_refused_with_expected_and_actual():
    msg = DISTURBANCE.pack(np.zeros(5), 1, 0.0, 0.0)
    msg.data = msg.data[:-1]
    with pytest.raises(LengthError, match="expected 8 elements .* got 7"):
        DISTURBANCE.unpack(msg)


def test_other_layout_is_refused():
    msg = DISTURBANCE.pack(np.zeros(5), 1, 0.0, 0.0)
    msg.layout = MultiArrayLayout(dim=[MultiArrayDimension(label="x,y", size=8, stride=8)])
    with pytest.raises(LabelError, match="expected layout label"):
        DISTURBANCE.unpack(msg)
    with pytest.raises(LabelError, match="no dim"):
        DISTURBANCE.unpack(Float64MultiArray(data=list(msg.data)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_refused_and_named(bad):
    values = np.zeros(5)
    values[2] = bad
    with pytest.raises(NonFiniteError, match="Fz"):
        DISTURBANCE.unpack(DISTURBANCE.pack(values, 1, 0.0, 0.0))


def test_pack_checks_shape():
    with pytest.raises(LengthError, match="expected 5 payload values"):
        DISTURBANCE.pack(np.zeros(4), 1, 0.0, 0.0)


def test_sequence_monitor_classifies():
    mon = SequenceMonitor()
    arrivals = [mon.check(s) for s in (5, 6, 6, 9, 7, 10)]
    assert arrivals == [Arrival.NEXT, Arrival.NEXT, Arrival.REPEATED, Arrival.GAP,
                        Arrival.OUT_OF_ORDER, Arrival.NEXT]
    assert (mon.missed, mon.repeated, mon.out_of_order, mon.last) == (2, 1, 1, 10)


@pytest.mark.parametrize("layout", ALL_LAYOUTS, ids=lambda layout: layout.name)
def test_serialized_fast_path_is_the_standard_cdr(layout):
    from rclpy.serialization import deserialize_message, serialize_message
    values = np.linspace(-3.0, 3.0, layout.size)
    raw = layout.serialize(values, 12, 0.006, 123.5)
    standard = serialize_message(layout.pack(values, 12, 0.006, 123.5))
    assert len(raw) == len(standard)  # bytes differ only in (undefined) padding
    np.testing.assert_array_equal(layout.unpack_serialized(standard).values, values)
    sample = layout.unpack_serialized(raw)
    assert (sample.seq, sample.t_sample, sample.t_origin_wall) == (12, 0.006, 123.5)
    np.testing.assert_array_equal(sample.values, values)
    np.testing.assert_array_equal(deserialize_message(raw, Float64MultiArray).data[3:], values)


def test_serialized_path_reports_foreign_messages_precisely():
    from rclpy.serialization import serialize_message
    short = serialize_message(Float64MultiArray(data=[1.0, 2.0]))
    with pytest.raises(LengthError, match="expected 8 elements"):
        DISTURBANCE.unpack_serialized(short)
    other = Float64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension(
        label="x", size=8, stride=8)]), data=[0.0] * 8)
    with pytest.raises(LabelError):
        DISTURBANCE.unpack_serialized(serialize_message(other))
    with pytest.raises(LengthError):
        DISTURBANCE.unpack_serialized(serialize_message(POSITION.pack(np.zeros(10), 1, 0, 0)))
    with pytest.raises(NonFiniteError):
        DISTURBANCE.unpack_serialized(DISTURBANCE.serialize(np.array([0, 0, np.nan, 0, 0.]), 1, 0, 0))
    with pytest.raises(LayoutError):
        DISTURBANCE.unpack_serialized(b"\x00\x01garbage")


def test_the_same_bytes_are_checked_once_and_equal_bytes_again():
    """In one process a message reaches each subscription of its topic as the same bytes
    object: the second unpack gives the first's Sample (read-only values); equal bytes in
    another object, or a changed message, are checked again."""
    raw = POSITION.serialize(np.arange(10, dtype=float), 7, 0.5, 1.0)
    first = POSITION.unpack_serialized(raw)
    assert POSITION.unpack_serialized(raw) is first
    assert not first.values.flags.writeable
    again = POSITION.unpack_serialized(bytes(bytearray(raw)))
    assert again is not first and again.seq == 7
    bad = POSITION.serialize(np.full(10, np.nan), 8, 0.5, 1.0)
    with pytest.raises(NonFiniteError):
        POSITION.unpack_serialized(bad)
    with pytest.raises(NonFiniteError):
        POSITION.unpack_serialized(bad)
