"""``sim_controller``: guidance and speed/heading control, one wrench per vehicle state.

Subscribes ``sim/state`` and publishes ``wrench_cmd`` (geometry_msgs/Wrench: force.x = tau_X,
force.y = tau_Y, torque.z = tau_N; the paper's vehicle: the normalised tau, the allocator node's
default force_scale = torque_scale = 1; a vehicle with a geometry: N and N m in the vehicle
file's body_frame, as the allocator reads them). Exactly one wrench per state it answers: a
running state (phase 1) gets the wrench of its step (a state of a step already answered gets the
same wrench again without updating the integrators; the vehicle never sends one, but a second
vehicle on the domain might); a warm-up probe (phase 0) gets `PROBE_TAU` and the sync state
(phase 3) a zero wrench, which the vehicle tells apart by their setpoints (see vehicle_node.py);
neither touches the controller. It keeps no clock of its own: the step index in the state is its
time.

Parameters: ``scenario`` (arc_ccw | arc_cw | square), ``duration`` (s, 0: the scenario's; an
integer is accepted), ``vehicle`` ('' the paper's X, else a config/vehicles/ name), ``side``
(the square's side in m, 0: the scenario's).
"""

import sys

from geometry_msgs.msg import Wrench
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from . import scenarios
from . import vehicles
from .loop import ClosedLoop
from .ros_common import declare_float, parse_state, PROBE_TAU
from .ros_common import RELIABLE_QOS, RUNNING, STATE_TOPIC, SYNC, WARMUP
from ..node.messages import tau_to_wrench
from ..process import interrupted


class ControllerNode(Node):
    """Wraps `ClosedLoop.command` (guidance + `SpeedHeadingController`) in a node."""

    def __init__(self, **kwargs):
        """Declare the parameters and build the loop; ``kwargs`` go to rclpy's Node."""
        super().__init__('sim_controller', **kwargs)
        name = self.declare_parameter('scenario', 'arc_ccw').value
        duration = declare_float(self, 'duration', 0.0, 'simulated seconds, 0: the scenario')
        vehicle = self.declare_parameter('vehicle', '').value
        side = declare_float(self, 'side', 0.0, 'square side (m), 0: the scenario')
        self.scenario = scenarios.get(name, duration if duration > 0.0 else None,
                                      vehicle=vehicle, **({'side': side} if side > 0 else {}))
        self.loop = ClosedLoop(self.scenario)
        self.body_frame = vehicles.allocator_values(self.scenario, True)['body_frame']
        self.pub = self.create_publisher(Wrench, 'wrench_cmd', RELIABLE_QOS)
        self.create_subscription(Float64MultiArray, STATE_TOPIC, self._on_state, RELIABLE_QOS)
        self.last_step = None
        self.last_wrench = None
        self.probe_wrench = self._wrench(self.loop.params.allocator_units(PROBE_TAU))

    def _wrench(self, tau):
        return tau_to_wrench(tau, 1.0, 1.0, self.body_frame)

    def _on_state(self, msg):
        try:
            s = parse_state(msg)
        except ValueError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=5.0)
            return
        if s['phase'] == WARMUP:
            self.pub.publish(self.probe_wrench)
            return
        if s['phase'] == SYNC:
            self.pub.publish(Wrench())
            return
        if s['phase'] != RUNNING:
            return
        step = int(s['step'])
        if step != self.last_step:
            state6 = [s['x'], s['y'], s['psi'], s['u'], s['v'], s['r']]
            self.last_wrench = self._wrench(self.loop.command(state6))
            self.last_step = step
        self.pub.publish(self.last_wrench)


def main(args=None):
    """Run the controller until Ctrl-C (the trial stops it with SIGINT)."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = ControllerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # noqa: B902 - Ctrl-C re-raised by a C extension: see interrupted
        if interrupted(exc):
            pass
        elif isinstance(exc, ValueError):
            print(f'sim_controller: {exc}', file=sys.stderr)
            code = 1
        else:
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == '__main__':
    main()
