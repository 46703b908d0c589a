"""The node's pre-serialised CDR (node.messages) against three independent serialisers.

References: rclpy's own typesupport (``rclpy.serialization.serialize_message``, the C code the
typed ``publish`` runs; it leaves alignment padding uninitialised, so those bytes are checked
against the two other references instead), the rosbags typestore's CDR serialiser (zeroed
padding) and what a typed publish actually puts on the wire (Fast DDS, received raw).
"""

from array import array
import itertools
import math
import struct
import time

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import check_fault_bounds, fault_bounds_list
from hybrid_allocator_ros.bag import bagio
from hybrid_allocator_ros.node import messages as rm
import numpy as np
import pytest
import rclpy
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, Int16MultiArray
from std_msgs.msg import MultiArrayDimension, MultiArrayLayout

INT16_MIN, INT16_MAX = -2 ** 15, 2 ** 15 - 1

#: Labels of every length mod 4 (and mod 8) for the alignment after the string.
LABELS = ['', 'a', 'ab', 'abc', 'abcd', 'thruster', 'thrusters', 'HT1_port', 'x' * 13]

FLOATS = [0.0, -0.0, 1.0, -1.0, 0.1, -1e-300, 5e-324, 1.7976931348623157e308, -2.5e-17,
          math.pi, float('inf'), float('-inf')]


def layout(dims, data_offset=0):
    """Return the rclpy MultiArrayLayout of (label, size, stride) dims."""
    return MultiArrayLayout(
        dim=[MultiArrayDimension(label=lb, size=sz, stride=st) for lb, sz, st in dims],
        data_offset=data_offset)


def typestore_cdr(msgtype, dims, data_offset, data):
    """Return the rosbags typestore's CDR of a MultiArray (zeroed padding)."""
    types = bagio.TYPESTORE.types
    dim = types['std_msgs/msg/MultiArrayDimension']
    lay = types['std_msgs/msg/MultiArrayLayout'](
        dim=[dim(label=lb, size=sz, stride=st) for lb, sz, st in dims], data_offset=data_offset)
    dtype = np.float64 if msgtype == bagio.FLOAT64_ARRAY else np.int16
    return bagio.serialize(types[msgtype](layout=lay, data=np.asarray(data, dtype=dtype)),
                           msgtype)


def check_against_references(ours, typed, reference):
    """Assert ``ours`` is the typestore's ``reference`` and rclpy's bytes but for padding.

    An empty float64 sequence is the exception: rclpy's serialize_message aligns to 8 after
    its length (4 bytes more), the wire and the typestore do not (the wire rules: see
    test_a_typed_publish_puts_these_bytes_on_the_wire).
    """
    assert ours == reference
    back = deserialize_message(ours, type(typed))
    assert back == typed
    if isinstance(typed, Float64MultiArray) and not typed.data:
        return
    theirs = serialize_message(typed)
    assert len(theirs) == len(ours)
    # rclpy's serialiser leaves padding uninitialised: where it differs, ours (the zero-padding
    # reference's) is 0, and the values and lengths it wrote agree everywhere else.
    for k, (a, b) in enumerate(zip(ours, theirs)):
        if a != b:
            assert a == 0, (k, ours.hex(), theirs.hex())


def dims_cases():
    """Yield dims tuples: none, the node's n = 3..6, odd labels, two dimensions."""
    yield ()
    for n in range(3, 7):
        yield rm.thruster_dims(n)
    for label in LABELS:
        yield ((label, 5, 7),)
    yield (('abc', 2, 6), ('thruster', 3, 3))
    yield (('', 0, 0), ('a' * 6, 2 ** 32 - 1, 1))


@pytest.mark.parametrize('n', [3, 4, 5, 6])
def test_int16_multiarray_matches_rclpy_and_the_typestore(n):
    """Setpoints (negative, zero, int16's extremes) and every layout encode as rclpy's."""
    values = [0, 1, -1, 100, -100, INT16_MAX, INT16_MIN, 7]
    for dims, data_offset in itertools.product(dims_cases(), (0, 3)):
        for start in range(0, len(values)):
            data = (values * 2)[start:start + n]
            ours = rm.int16_multiarray_cdr(data, dims, data_offset)
            typed = Int16MultiArray(layout=layout(dims, data_offset), data=array('h', data))
            check_against_references(
                ours, typed, typestore_cdr(bagio.INT16_ARRAY, dims, data_offset, data))


@pytest.mark.parametrize('n', [0, 1, 3, 4, 5, 6])
def test_float64_multiarray_matches_rclpy_and_the_typestore(n):
    """Demands / forces / fault states: alignment to 8 after any layout, extreme values."""
    for dims, data_offset in itertools.product(dims_cases(), (0, 1)):
        for start in range(0, len(FLOATS)):
            data = (FLOATS * 2)[start:start + n]
            ours = rm.float64_multiarray_cdr(data, dims, data_offset)
            typed = Float64MultiArray(layout=layout(dims, data_offset), data=array('d', data))
            check_against_references(
                ours, typed, typestore_cdr(bagio.FLOAT64_ARRAY, dims, data_offset, data))


def test_wrench_matches_rclpy_and_the_typestore():
    """Six doubles, no padding, in the field order force x y z, torque x y z."""
    for start in range(len(FLOATS)):
        f = (FLOATS * 2)[start:start + 6]
        ours = rm.wrench_cdr(*f)
        typed = Wrench()
        (typed.force.x, typed.force.y, typed.force.z,
         typed.torque.x, typed.torque.y, typed.torque.z) = f
        assert ours == bytes(serialize_message(typed))
        assert ours == bagio.serialize(bagio.TYPESTORE.deserialize_cdr(ours, bagio.WRENCH),
                                       bagio.WRENCH)
        assert deserialize_message(ours, Wrench) == typed
    assert rm.wrench_cdr() == serialize_message(Wrench())


def test_out_of_range_setpoints_are_refused_not_wrapped():
    """An int16 overflow raises instead of publishing a wrapped setpoint."""
    for bad in (INT16_MAX + 1, INT16_MIN - 1):
        with pytest.raises(struct.error):
            rm.int16_multiarray_cdr([0, bad, 0], rm.thruster_dims(3))


def test_output_messages_are_the_typed_messages_the_node_published():
    """OutputMessages.fill gives the bytes of the typed messages (tau_to_wrench for achieved)."""
    for n, frame in itertools.product((3, 4, 5, 6), rm.BODY_FRAMES):
        out = rm.OutputMessages(n)
        sp = [(-1) ** k * 37 * k for k in range(n)]
        u = [FLOATS[k] for k in range(n)]
        tau = [0.25, -0.5, 0.0]
        sp_raw, u_raw, tau_raw = out.fill(sp, u, tau, 2.0, 8.0, frame)
        lay = rm.thruster_layout(n)
        assert deserialize_message(sp_raw, Int16MultiArray) == rm.setpoints_message(sp, lay)
        assert deserialize_message(u_raw, Float64MultiArray) == \
            rm.float_array_message(u, lay)
        assert deserialize_message(tau_raw, Wrench) == rm.tau_to_wrench(tau, 2.0, 8.0, frame)
        assert out.fill(sp)[1:] == (None, None)
        assert rm.setpoints_cdr(sp) == sp_raw
        assert rm.thruster_array_cdr(u) == u_raw
        assert out.fill_forces(u) == u_raw


def test_output_problem_refuses_what_must_not_be_published():
    """No NaN or infinity in u or tau_achieved, no setpoint beyond full scale, n values."""
    ok = ([10, -10, 0, 100], [0.1, -0.1, 0.0, 1.0])
    assert rm.output_problem(*ok, 4, 100) is None
    assert rm.output_problem(*ok, 4, 100, [0.0, 1.0, -1.0]) is None
    assert rm.output_problem(ok[0], [0.1, float('nan'), 0.0, 1.0], 4, 100)
    assert rm.output_problem(ok[0], [0.1, float('inf'), 0.0, 1.0], 4, 100)
    assert rm.output_problem([10, -10, 0, 101], ok[1], 4, 100)
    assert rm.output_problem([10, -101, 0, 0], ok[1], 4, 100)
    assert rm.output_problem(ok[0][:3], ok[1], 4, 100)
    assert rm.output_problem(*ok, 4, 100, [0.0, float('nan'), 0.0])


def test_a_typed_publish_puts_these_bytes_on_the_wire():
    """What Fast DDS sends for the typed messages (received raw) is our bytes, padding too."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node('cdr_wire_test', context=context, start_parameter_services=False)
    qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_ALL,
                     reliability=ReliabilityPolicy.RELIABLE)
    cases = []
    for n, label in ((3, 'abcde'), (5, 'ab'), (4, 'thruster'), (6, 'abc')):
        dims = ((label, n, n),)
        data_i = [(-1) ** k * (k * 9001 % INT16_MAX) for k in range(n)]
        data_f = [FLOATS[(k + n) % 10] for k in range(n)]
        cases.append((Int16MultiArray(layout=layout(dims), data=array('h', data_i)),
                      rm.int16_multiarray_cdr(data_i, dims)))
        cases.append((Float64MultiArray(layout=layout(dims), data=array('d', data_f)),
                      rm.float64_multiarray_cdr(data_f, dims)))
    # Empty: no alignment after the length (16 bytes; rclpy's serialize_message writes 20).
    cases.append((Float64MultiArray(), rm.float64_multiarray_cdr([])))
    w = Wrench()
    w.force.x, w.torque.z = -3.5, 1e-9
    cases.append((w, rm.wrench_cdr(-3.5, 0.0, 0.0, 0.0, 0.0, 1e-9)))
    try:
        received = {}
        pubs = {}
        for kind in (Int16MultiArray, Float64MultiArray, Wrench):
            topic = f'/cdr_wire_{kind.__name__}'
            pubs[kind] = node.create_publisher(kind, topic, qos)
            node.create_subscription(kind, topic,
                                     lambda raw, k=kind: received.setdefault(k, []).append(raw),
                                     qos, raw=True)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while (any(p.get_subscription_count() == 0 for p in pubs.values())
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.05)
        for typed, _ in cases:
            pubs[type(typed)].publish(typed)
        expected = {}
        for typed, ours in cases:
            expected.setdefault(type(typed), []).append(ours)
        while (any(len(received.get(k, [])) < len(v) for k, v in expected.items())
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.05)
        assert {k: [bytes(r) for r in v] for k, v in received.items()} == expected
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_wrench_from_cdr_reads_what_rclpy_reads():
    """Wrench bytes: unpacked directly when little-endian plain CDR, else rclpy decodes them."""
    for start in range(len(FLOATS)):
        f = (FLOATS * 2)[start:start + 6]
        typed = Wrench()
        (typed.force.x, typed.force.y, typed.force.z,
         typed.torque.x, typed.torque.y, typed.torque.z) = f
        ours = rm.wrench_from_cdr(serialize_message(typed))
        assert isinstance(ours, rm.WrenchFields)
        assert (tuple(ours.force), tuple(ours.torque)) == (
            (typed.force.x, typed.force.y, typed.force.z),
            (typed.torque.x, typed.torque.y, typed.torque.z))
        vector3 = bagio.TYPESTORE.types['geometry_msgs/msg/Vector3']
        big = bytes(bagio.TYPESTORE.serialize_cdr(bagio.TYPESTORE.types[bagio.WRENCH](
            force=vector3(*f[:3]), torque=vector3(*f[3:])), bagio.WRENCH, little_endian=False))
        assert rm.unpack_wrench_cdr(big) is None
        assert rm.wrench_from_cdr(big) == typed
    assert rm.unpack_wrench_cdr(rm.CDR_LE + bytes(40)) is None
    with pytest.raises(Exception):  # noqa: B017 - rclpy's decoder raises its own error types
        rm.wrench_from_cdr(rm.CDR_LE + bytes(20))


def _bit_list(values):
    return [struct.pack('<d', float(v)) for v in values]


def _bounds_or_error(fn, *args):
    try:
        return _bit_list(fn(*args))
    except ValueError as exc:
        return str(exc)


@pytest.mark.parametrize('n', [0, 1, 3, 4, 6])
def test_fault_bounds_from_cdr_reads_what_rclpy_reads(n):
    """thruster_faults bytes: the data unpacked directly, else rclpy decodes; checks alike.

    Every layout (labels of each length mod 8, two dimensions, a data offset), values in and
    out of [0, 1], the wire's bytes (ours), rclpy's serialiser's and big-endian ones: the
    fast path reads the data rclpy's decoder reads, bit for bit, or declines (None); the
    result or refusal is parse_fault_bounds' of the typed message.
    """
    fast = 0
    values = [0.0, -0.0, 1.0, 0.25, 5e-324, 1.0 - 2 ** -53, 0.7, 1.5, -0.1]
    for dims, data_offset in itertools.product(dims_cases(), (0, 1)):
        for start in range(0, len(values), 2):
            data = (values * 2)[start:start + n]
            typed = Float64MultiArray(layout=layout(dims, data_offset), data=array('d', data))
            big = bytes(bagio.TYPESTORE.serialize_cdr(bagio.TYPESTORE.types[bagio.FLOAT64_ARRAY](
                layout=bagio.TYPESTORE.types['std_msgs/msg/MultiArrayLayout'](
                    dim=[bagio.TYPESTORE.types['std_msgs/msg/MultiArrayDimension'](
                        label=lb, size=sz, stride=st) for lb, sz, st in dims],
                    data_offset=data_offset),
                data=np.asarray(data, dtype=np.float64)), bagio.FLOAT64_ARRAY,
                little_endian=False))
            for raw in (rm.float64_multiarray_cdr(data, dims, data_offset),
                        serialize_message(typed), big):
                back = deserialize_message(raw, Float64MultiArray)
                got = rm.unpack_float64_multiarray_data(raw)
                if got is not None:
                    fast += 1
                    assert _bit_list(got) == _bit_list(back.data), (dims, data, raw.hex())
                # The reference: the core's NumPy check of the typed message's data.
                want = _bounds_or_error(lambda d, k: check_fault_bounds(d, k).tolist(),
                                        back.data, len(data))
                if isinstance(want, str):
                    want = f'thruster_faults: {want}'
                assert _bounds_or_error(rm.parse_fault_bounds, back, len(data)) == want
                assert _bounds_or_error(rm.fault_bounds_from_cdr, raw, len(data)) == want
            assert rm.unpack_float64_multiarray_data(big) is None
            assert rm.unpack_float64_multiarray_data(rm.float64_multiarray_cdr(
                data, dims, data_offset)) is not None
    assert fast > 0


def test_fault_bounds_from_cdr_refuses_damaged_bytes_with_a_value_error():
    """Truncated or foreign bytes: a ValueError naming the topic, nothing else.

    Trailing bytes are not the fast path's (None) but rclpy's decoder reads the message.
    """
    good = rm.thruster_array_cdr([1.0, 0.5, 1.0, 1.0])
    assert rm.fault_bounds_from_cdr(good, 4) == [1.0, 0.5, 1.0, 1.0]
    assert rm.unpack_float64_multiarray_data(good + bytes(8)) is None
    assert rm.fault_bounds_from_cdr(good + bytes(8), 4) == [1.0, 0.5, 1.0, 1.0]
    for raw in (good[:-1], good[:9], b'', b'\x00\x01', rm.CDR_LE + b'\xff\xff\xff\xff',
                rm.wrench_cdr(1.0, 2.0)):
        assert rm.unpack_float64_multiarray_data(raw) is None
        with pytest.raises(ValueError, match='thruster_faults'):
            rm.fault_bounds_from_cdr(raw, 4)


def test_fault_bounds_list_checks_as_check_fault_bounds():
    """The float path (arrays of doubles, lists of floats) and the NumPy check agree."""
    cases = [[1.0, 0.5, 0.0, 1.0], [1, 0.5, 0, 1], (1.0, 0.5, 0.0, 1.0), [1.0, 0.5, 0.0],
             [1.0, 0.5, 0.0, 1.0, 1.0], [1.0, float('nan'), 0.0, 1.0], [1.0, 1.5, 0.0, 1.0],
             [-0.0, 0.5, 1.0, 1.0], [-1e-300, 0.5, 1.0, 1.0], [[1.0, 0.5], [0.0, 1.0]],
             ['a', 1.0, 1.0, 1.0], np.array([0.25, 0.5, 0.75, 1.0])]
    for values in cases:
        for given in (values, array('d', values) if _doubles(values) else values):
            want = _bounds_or_error(lambda v: check_fault_bounds(v, 4).tolist(), given)
            assert _bounds_or_error(lambda v: fault_bounds_list(v, 4), given) == want, given
    given = [1.0, 0.5, 0.0, 1.0]
    assert fault_bounds_list(given, 4) is not given


def _doubles(values):
    try:
        array('d', values)
    except (TypeError, ValueError):
        return False
    return True
