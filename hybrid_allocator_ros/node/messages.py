"""Conversions between the node's ROS messages and the allocator's arrays, with input checks.

Topic names and QoS profiles live here too, so the node, the tests, the bag tools and the
documentation agree on them (msg_conventions.md describes each).
"""

from array import array
import functools
import math
import struct
from typing import NamedTuple

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import fault_bounds_list
from rclpy.qos import DurabilityPolicy
from rclpy.qos import HistoryPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray
from std_msgs.msg import MultiArrayDimension
from std_msgs.msg import MultiArrayLayout

WRENCH_TOPIC = 'wrench_cmd'
FAULTS_TOPIC = 'thruster_faults'
SETPOINTS_TOPIC = 'thruster_setpoints'
FAULTS_IN_FORCE_TOPIC = 'thruster_faults_in_force'
DEMANDS_TOPIC = 'thruster_demands'
ACHIEVED_TOPIC = 'wrench_achieved'
FORCES_TOPIC = 'thruster_forces'
DESCRIPTION_TOPIC = 'robot_description'
DIAGNOSTICS_TOPIC = '/diagnostics'

#: Values of the body_frame parameter: the axes wrench_cmd and wrench_achieved are in. 'frd' is
#: the paper's body frame (x forward, y starboard, z down), in which tau is defined; 'flu' is
#: REP-103's base_link (x forward, y left, z up), where y and z, hence tau_Y and tau_N, flip.
FRD = 'frd'
FLU = 'flu'
BODY_FRAMES = (FRD, FLU)

#: Label of the single dimension of every per-thruster array (elements in allocation order,
#: thrusters.names; the two driver outputs in output.order when it is set).
THRUSTER_DIM_LABEL = 'thruster'

#: wrench_cmd: a best-effort subscription matches both best-effort and reliable publishers
#: (a reliable one would not match a best-effort publisher); volatile matches any durability.
WRENCH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

#: thruster_faults and thruster_faults_in_force: latched. A late-joining subscriber gets the
#: last message; the publisher must be reliable + transient local as well to match.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: thruster_faults subscription: deeper than the publisher's latch so that a burst of fault
#: messages (a bag replay) is processed one by one, not collapsed to the last.
FAULTS_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: robot_description subscription (thrusters.source urdf): robot_state_publisher latches it
#: as LATCHED_QOS does (reliable, transient local, depth 1), so a node that starts later
#: still gets the URDF.
DESCRIPTION_QOS = LATCHED_QOS

#: thruster_setpoints, thruster_forces, thruster_demands, wrench_achieved, /diagnostics.
OUTPUT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def _flips(body_frame):
    """Return True when ``body_frame`` has y and z opposite to the paper's (raise if unknown)."""
    if body_frame == FRD:
        return False
    if body_frame == FLU:
        return True
    raise ValueError(f'body_frame must be one of {", ".join(BODY_FRAMES)}, got {body_frame!r}')


def wrench_to_tau(msg, force_scale=1.0, torque_scale=1.0, body_frame=FRD):
    """Return the normalised tau = (tau_X, tau_Y, tau_N) of a geometry_msgs/Wrench.

    In the paper's axes (``body_frame`` 'frd'): tau_X = force.x / force_scale, tau_Y =
    force.y / force_scale, tau_N = torque.z / torque_scale. In REP-103 axes ('flu') tau_Y and
    tau_N are the negatives (y left is -y starboard, z up is -z down). force.z, torque.x and
    torque.y (vertical plane) are not used but must be finite too: a controller that sends NaN
    anywhere is broken. Raises ValueError.
    """
    f, t = msg.force, msg.torque
    fields = (f.x, f.y, f.z, t.x, t.y, t.z)
    if not all(map(math.isfinite, fields)):
        raise ValueError(f'non-finite wrench {fields!r}')
    ty, tn = f.y / force_scale, t.z / torque_scale
    if _flips(body_frame):
        # 0.0 - x rather than -x: a zero stays +0.0, so both frames give bit-identical tau.
        ty, tn = 0.0 - ty, 0.0 - tn
    tau = (f.x / force_scale, ty, tn)
    if not all(map(math.isfinite, tau)):
        raise ValueError(f'wrench {fields!r} overflows after normalisation')
    return tau


def tau_to_wrench(tau, force_scale=1.0, torque_scale=1.0, body_frame=FRD):
    """Return the geometry_msgs/Wrench (in wrench_cmd's units and axes) of a normalised tau.

    The inverse of :func:`wrench_to_tau` for the same scales and ``body_frame``.
    """
    msg = Wrench()
    msg.force.x, msg.force.y, msg.torque.z = wrench_components(
        tau, force_scale, torque_scale, body_frame)
    return msg


def wrench_components(tau, force_scale=1.0, torque_scale=1.0, body_frame=FRD):
    """Return (force.x, force.y, torque.z) of a normalised tau in wrench_cmd's units and axes.

    The one home of the inverse mapping: :func:`tau_to_wrench` and the node's wrench_achieved
    (:class:`OutputMessages`) both write these.
    """
    sign = -1.0 if _flips(body_frame) else 1.0
    return (float(tau[0]) * force_scale, sign * float(tau[1]) * force_scale,
            sign * float(tau[2]) * torque_scale)


def output_problem(setpoints, u, n, full_scale, achieved=None):
    """Return why an allocation's outputs must not be published (None when they may).

    The node publishes no NaN, no infinity and no setpoint beyond full scale: such a result
    is the core's internal error. ``achieved`` (tau_achieved as a list) is checked when given
    (it is computed only for wrench_achieved).
    """
    if (len(setpoints) != n or not all(map(math.isfinite, u))
            or any(v > full_scale or v < -full_scale for v in setpoints)):
        return f'setpoints {setpoints!r}, u {u!r}'
    if achieved is not None and not all(map(math.isfinite, achieved)):
        return f'tau_achieved {achieved!r}'
    return None


def parse_fault_bounds(msg, n):
    """Return the s_i of a std_msgs/Float64MultiArray fault message as a list of floats.

    Raises ValueError unless it holds exactly ``n`` finite values in [0, 1]: the core's own
    check of fault bounds (``allocation.fault_bounds_list``), named for the topic.
    """
    try:
        return fault_bounds_list(msg.data, n)
    except ValueError as e:
        raise ValueError(f'thruster_faults: {e}') from None


def fault_bounds_from_cdr(raw, n):
    """Return the s_i of a thruster_faults message from its CDR bytes, as ``parse_fault_bounds``.

    Raises ValueError for bytes that are no Float64MultiArray as for a message that holds no
    valid fault bounds (both named for the topic).
    """
    data = unpack_float64_multiarray_data(raw)
    if data is None:
        from rclpy.serialization import deserialize_message
        try:
            data = deserialize_message(raw, Float64MultiArray).data
        except Exception as exc:  # noqa: B902 - rclpy's decoder raises assorted errors
            raise ValueError(f'thruster_faults: {len(raw)} bytes that do not decode as a '
                             f'Float64MultiArray ({exc!r})') from None
    try:
        return fault_bounds_list(data, n)
    except ValueError as e:
        raise ValueError(f'thruster_faults: {e}') from None


def thruster_layout(n):
    """Return the labelled one-dimensional MultiArrayLayout of an n-thruster array."""
    return MultiArrayLayout(
        dim=[MultiArrayDimension(label=THRUSTER_DIM_LABEL, size=n, stride=n)], data_offset=0)


def setpoints_message(setpoints, layout):
    """Return a std_msgs/Int16MultiArray of integer setpoints."""
    return Int16MultiArray(layout=layout, data=array('h', [int(v) for v in setpoints]))


def float_array_message(values, layout):
    """Return a std_msgs/Float64MultiArray of per-thruster values."""
    return Float64MultiArray(layout=layout, data=array('d', [float(v) for v in values]))


# Pre-serialised CDR -------------------------------------------------------------------
#
# rclpy's Publisher.publish takes bytes (rcl_publish_serialized_message): a few microseconds,
# where a typed message costs its Python-to-C conversion and serialisation (about 15 us for
# each of these). The layouts below are what rmw_fastrtps writes on the wire: a little-endian
# plain CDR (XCDR1) encapsulation header, then each field aligned to its own size relative to
# the end of the header, alignment padding zeroed, nothing after the last element (checked
# byte for byte against rclpy's serialiser, the typestore's and the wire in
# test/test_node_cdr.py).

#: Encapsulation header of a little-endian plain CDR payload (CDR_LE, options 0).
CDR_LE = b'\x00\x01\x00\x00'

_WRENCH_CDR = struct.Struct('<6d')


def thruster_dims(n):
    """Return the (label, size, stride) dims of an n-thruster array's layout (thruster_layout)."""
    return ((THRUSTER_DIM_LABEL, n, n),)


@functools.lru_cache(maxsize=256)
def _multiarray_head(dims, data_offset, count, align):
    """Return the CDR of a MultiArray up to its first element (header, layout, length, padding).

    ``dims``: tuple of (label, size, stride); ``align``: the element size (no padding before
    an empty sequence, as on the wire). Cached: the node's layouts never change, so each is
    built once.
    """
    body = bytearray(struct.pack('<I', len(dims)))
    for label, size, stride in dims:
        text = label.encode() + b'\x00'
        body += struct.pack('<I', len(text)) + text
        body += bytes(-len(body) % 4)
        body += struct.pack('<II', size, stride)
    body += struct.pack('<II', data_offset, count)
    if count:
        body += bytes(-len(body) % align)
    return CDR_LE + bytes(body)


@functools.lru_cache(maxsize=64)
def _elements(code, count):
    return struct.Struct(f'<{count}{code}')


def int16_multiarray_cdr(data, dims=(), data_offset=0):
    """Return the CDR bytes of a std_msgs/Int16MultiArray (struct.error outside int16).

    ``dims``: tuple of (label, size, stride), the layout's dimensions.
    """
    count = len(data)
    return _multiarray_head(dims, data_offset, count, 2) + _elements('h', count).pack(*data)


def float64_multiarray_cdr(data, dims=(), data_offset=0):
    """Return the CDR bytes of a std_msgs/Float64MultiArray.

    ``dims``: tuple of (label, size, stride), the layout's dimensions.
    """
    count = len(data)
    return _multiarray_head(dims, data_offset, count, 8) + _elements('d', count).pack(*data)


def wrench_cdr(fx=0.0, fy=0.0, fz=0.0, tx=0.0, ty=0.0, tz=0.0):
    """Return the CDR bytes of a geometry_msgs/Wrench (force x y z, torque x y z)."""
    return CDR_LE + _WRENCH_CDR.pack(fx, fy, fz, tx, ty, tz)


class Vector3Fields(NamedTuple):
    """A geometry_msgs/Vector3 decoded by :func:`unpack_wrench_cdr` (the message's fields)."""

    x: float
    y: float
    z: float


class WrenchFields(NamedTuple):
    """A geometry_msgs/Wrench decoded by :func:`unpack_wrench_cdr` (the message's fields)."""

    force: Vector3Fields
    torque: Vector3Fields


_WRENCH_FROM_CDR = struct.Struct('<4x6d')


def unpack_wrench_cdr(raw):
    """Return the WrenchFields of a little-endian plain CDR Wrench, None for any other bytes.

    52 bytes behind CDR_LE is the only layout unpacked here (what rmw_fastrtps and rosbag2
    write, about 40 times faster than a typed take or the typestore's decoder); the callers
    hand anything else to a full decoder (big-endian, another encapsulation, damage).
    """
    if len(raw) != 52 or raw[:4] != CDR_LE:
        return None
    fx, fy, fz, tx, ty, tz = _WRENCH_FROM_CDR.unpack(raw)
    return WrenchFields(Vector3Fields(fx, fy, fz), Vector3Fields(tx, ty, tz))


_U32 = struct.Struct('<I')


def unpack_float64_multiarray_data(raw):
    """Return the data of a little-endian plain CDR Float64MultiArray (an array of doubles).

    None for any other bytes (another encapsulation, damage, trailing bytes): the callers hand
    them to a full decoder. The layout is read only to be skipped (a fault message is its
    data). About 20 times cheaper than rclpy's typed take, which builds the layout's Python
    objects too.
    """
    if raw[:4] != CDR_LE:
        return None
    try:
        pos = 4
        (ndims,) = _U32.unpack_from(raw, pos)
        pos += 4
        for _ in range(ndims):
            (length,) = _U32.unpack_from(raw, pos)
            # The label's bytes, then padding to 4 (offsets count from the header's end).
            pos += 4 + length
            pos += -(pos - 4) % 4 + 8
        count = _U32.unpack_from(raw, pos + 4)[0]
        pos += 8
        if count:
            pos += -(pos - 4) % 8
        if len(raw) != pos + 8 * count:
            return None
        return list(_elements('d', count).unpack_from(raw, pos))
    except struct.error:
        return None


def wrench_from_cdr(raw):
    """Return a Wrench's fields from its CDR bytes (rclpy's decoder for an unusual layout).

    Raises whatever rclpy's deserialisation raises for bytes that are no Wrench.
    """
    fields = unpack_wrench_cdr(raw)
    if fields is not None:
        return fields
    from rclpy.serialization import deserialize_message
    return deserialize_message(raw, Wrench)


def setpoints_cdr(setpoints):
    """Return the CDR bytes of the thruster_setpoints message of integer ``setpoints``."""
    return int16_multiarray_cdr([int(v) for v in setpoints], thruster_dims(len(setpoints)))


def thruster_array_cdr(values):
    """Return the CDR bytes of a per-thruster Float64MultiArray (demands, forces, faults)."""
    return float64_multiarray_cdr([float(v) for v in values], thruster_dims(len(values)))


class OutputMessages:
    """The node's per-wrench output messages as CDR bytes, ready for ``Publisher.publish``.

    Every value goes in as a Python number of the message's type (the core's plain lists);
    the layouts are the n-thruster ones (thruster_layout).
    """

    def __init__(self, n):
        """Prepare the encoders for ``n`` thrusters."""
        self.n = n
        self.dims = thruster_dims(n)

    def fill_forces(self, forces):
        """Return thruster_forces of a list of Python floats [N]."""
        return float64_multiarray_cdr(forces, self.dims)

    def fill(self, setpoints, u=None, tau=None, force_scale=1.0, torque_scale=1.0,
             body_frame=FRD):
        """Return (setpoints, demands, achieved) CDR bytes; the last two None without ``u``.

        ``setpoints``: ints; ``u``: floats; ``tau`` (normalised, the paper's axes) goes into the
        Wrench as :func:`tau_to_wrench` writes it (:func:`wrench_components`).
        """
        sp = int16_multiarray_cdr(setpoints, self.dims)
        if u is None:
            return sp, None, None
        fx, fy, tz = wrench_components(tau, force_scale, torque_scale, body_frame)
        return sp, float64_multiarray_cdr(u, self.dims), wrench_cdr(fx, fy, 0.0, 0.0, 0.0, tz)
