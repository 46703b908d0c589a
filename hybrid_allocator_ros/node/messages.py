"""Conversions between the node's ROS messages and the allocator's arrays, with input checks.

Topic names and QoS profiles live here too, so the node, the tests, the bag tools and the
documentation agree on them (msg_conventions.md describes each).
"""

from array import array
import math

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import check_fault_bounds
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
    if not all(math.isfinite(v) for v in fields):
        raise ValueError(f'non-finite wrench {fields!r}')
    ty, tn = f.y / force_scale, t.z / torque_scale
    if _flips(body_frame):
        # 0.0 - x rather than -x: a zero stays +0.0, so both frames give bit-identical tau.
        ty, tn = 0.0 - ty, 0.0 - tn
    tau = (f.x / force_scale, ty, tn)
    if not all(math.isfinite(v) for v in tau):
        raise ValueError(f'wrench {fields!r} overflows after normalisation')
    return tau


def tau_to_wrench(tau, force_scale=1.0, torque_scale=1.0, body_frame=FRD):
    """Return the geometry_msgs/Wrench (in wrench_cmd's units and axes) of a normalised tau.

    The inverse of :func:`wrench_to_tau` for the same scales and ``body_frame``.
    """
    sign = -1.0 if _flips(body_frame) else 1.0
    msg = Wrench()
    msg.force.x = float(tau[0]) * force_scale
    msg.force.y = sign * float(tau[1]) * force_scale
    msg.torque.z = sign * float(tau[2]) * torque_scale
    return msg


def parse_fault_bounds(msg, n):
    """Return the s_i of a std_msgs/Float64MultiArray fault message as a numpy array.

    Raises ValueError unless it holds exactly ``n`` finite values in [0, 1]: the core's own
    check of fault bounds (``allocation.check_fault_bounds``), named for the topic.
    """
    try:
        return check_fault_bounds(msg.data, n)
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


class OutputMessages:
    """The node's per-wrench output messages, built once and refilled for every wrench.

    Building a message runs every field's Python setter (tens of microseconds for these);
    refilling an ``array`` field is one type check. rclpy serialises on ``publish``, so
    reusing the object is safe.
    """

    def __init__(self, n):
        """Build the messages for ``n`` thrusters."""
        layout = thruster_layout(n)
        self.setpoints = Int16MultiArray(layout=layout)
        self.demands = Float64MultiArray(layout=layout)
        self.forces = Float64MultiArray(layout=layout)
        self.achieved = Wrench()

    def fill_forces(self, forces):
        """Refill thruster_forces from a list of Python floats [N]; return the message."""
        self.forces.data = array('d', forces)
        return self.forces

    def fill(self, setpoints, u=None, tau=None, force_scale=1.0, torque_scale=1.0,
             body_frame=FRD):
        """Refill from lists of Python numbers; return the three messages.

        ``tau`` (normalised, the paper's axes) goes into the Wrench as :func:`tau_to_wrench`
        writes it.
        """
        self.setpoints.data = array('h', setpoints)
        if u is not None:
            self.demands.data = array('d', u)
            sign = -1.0 if _flips(body_frame) else 1.0
            a = self.achieved
            a.force.x = tau[0] * force_scale
            a.force.y = sign * tau[1] * force_scale
            a.torque.z = sign * tau[2] * torque_scale
        return self.setpoints, self.demands, self.achieved
