"""The node on a real vehicle over DDS: newtons in, thrusts and ordered setpoints out.

A params file keyed /** under a namespace, N and N m in FLU, thruster_forces, the driver's
output order, and a URDF on the latched robot_description topic.

Each test starts its own node (console script, as ros2 run does) in a private domain.
"""

import math
import os
import time

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.node import parameters as ros_parameters
from hybrid_allocator_ros.process import NodeProcess
from hybrid_allocator_ros.process import ros_environment
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray
from std_msgs.msg import String

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULTS = os.path.join(ROOT, 'config', 'hybrid_allocator.yaml')
BLUEROV = os.path.join(ROOT, 'config', 'vehicles', 'bluerov2_heavy.yaml')
URDF_FILE = os.path.join(ROOT, 'test', 'data', 'urdf', 'bluerov2_heavy.urdf')
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Peer:
    """Publishers and subscriptions on the node's topics, in ``namespace``."""

    def __init__(self, proc, domain, namespace=''):
        self.proc = proc
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('vehicle_test_peer', namespace=namespace,
                                      context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.wrench = self.node.create_publisher(Wrench, 'wrench_cmd', 10)
        self.setpoints, self.forces, self.in_force = [], [], []
        self.node.create_subscription(Int16MultiArray, 'thruster_setpoints',
                                      self.setpoints.append, 100)
        self.node.create_subscription(Float64MultiArray, 'thruster_forces',
                                      self.forces.append, 100)
        self.node.create_subscription(Float64MultiArray, 'thruster_faults_in_force',
                                      self.in_force.append, LATCHED)

    def spin_until(self, predicate, timeout=15.0):
        """Spin until ``predicate()``; return whether it came true in time."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            assert self.proc.running(), 'the node process died'
            self.executor.spin_once(timeout_sec=0.01)
        return predicate()

    def connected(self):
        """Wait until the node hears the wrench publisher and publishes to us."""
        assert self.spin_until(lambda: self.wrench.get_subscription_count() >= 1
                               and self.node.count_publishers('thruster_forces') >= 1
                               and self.node.count_subscribers('thruster_forces') >= 1)
        self.spin_until(lambda: False, timeout=0.3)

    def send(self, fx, fy, mz):
        """Publish a wrench; return (setpoints, forces) of the answer."""
        before = len(self.setpoints), len(self.forces)
        msg = Wrench()
        msg.force.x, msg.force.y, msg.torque.z = float(fx), float(fy), float(mz)
        self.wrench.publish(msg)
        assert self.spin_until(lambda: len(self.setpoints) > before[0]
                               and len(self.forces) > before[1]), 'no answer'
        return list(self.setpoints[-1].data), list(self.forces[-1].data)

    def close(self):
        """Shut the peer down."""
        self.node.destroy_node()
        self.context.try_shutdown()


def started(tmp_path, ros_args, domain, namespace=''):
    """Return (NodeProcess, domain) for the installed node with ``ros_args`` in ``domain``."""
    args = list(ros_args) + (['-r', f'__ns:={namespace}'] if namespace else [])
    return NodeProcess('hybrid_allocator', ros_args=args, env=ros_environment(domain_id=domain),
                       log_path=tmp_path / 'node.log'), domain


def expected(values, tau_flu):
    """Return (setpoints, forces) in output order, from the core built by hand."""
    alloc, settings = ros_parameters.build(values)
    fx, fy, mz = tau_flu
    r = alloc.allocate((fx, -fy, -mz))   # FLU -> FRD
    return settings.to_output(r.setpoints.tolist()), settings.to_output(settings.forces(r.u))


def test_bluerov2_under_a_namespace(tmp_path, private_domain):
    """-r __ns:=/rov with files keyed /**: the vehicle applies; N in, ArduSub order out."""
    values = ros_parameters.values_from_files(DEFAULTS, BLUEROV)
    # The watchdog off: on a loaded machine its zeros may come before the first answer.
    proc, domain = started(tmp_path, ['--params-file', DEFAULTS, '--params-file', BLUEROV,
                                      '-p', 'input_timeout:=0.0'], private_domain,
                           namespace='/rov')
    with proc:
        peer = Peer(proc, domain, namespace='/rov')
        try:
            peer.connected()
            # 40 N of sway to port (FLU +y) and a little surge and yaw: inside Phi, exact.
            for tau in [(0.0, 40.0, 0.0), (30.0, -20.0, 3.0), (-60.0, 0.0, -5.0)]:
                setpoints, forces = peer.send(*tau)
                want_sp, want_f = expected(values, tau)
                assert setpoints == want_sp, tau
                np.testing.assert_allclose(forces, want_f, rtol=1e-12, atol=1e-12)
            # Pure sway of 40 N: the thrusts' sway component in FLU sums to 40 N.
            _, forces = peer.send(0.0, 40.0, 0.0)
            order = ['front_right', 'front_left', 'rear_right', 'rear_left']
            angle = dict(zip(values['thrusters.names'], values['thrusters.angle']))
            sway = sum(f * math.sin(angle[n]) for n, f in zip(order, forces))
            assert sway == pytest.approx(40.0, abs=1e-9)
        finally:
            peer.close()
        assert proc.stop() == 0, (tmp_path / 'node.log').read_text()[-2000:]


def test_urdf_from_the_latched_topic(tmp_path, private_domain):
    """thrusters.source urdf and no parameter: wrenches wait for robot_description, then go."""
    with open(URDF_FILE) as f:
        xml = f.read()
    proc, domain = started(tmp_path, [
        '--params-file', DEFAULTS, '-p', 'thrusters.source:=urdf', '-p', 'body_frame:=flu',
        '-p', 'thrusters.max_forward:=[50.01, 50.01, 50.01, 50.01]',
        '-p', 'thrusters.max_reverse:=[40.21, 40.21, 40.21, 40.21]'], private_domain)
    with proc:
        peer = Peer(proc, domain)
        try:
            assert peer.spin_until(lambda: peer.wrench.get_subscription_count() >= 1)
            peer.wrench.publish(Wrench())
            peer.spin_until(lambda: False, timeout=0.5)
            assert peer.setpoints == [], 'allocated before the URDF came'
            # robot_state_publisher's QoS: reliable, transient local (latched).
            pub = peer.node.create_publisher(String, 'robot_description', LATCHED)
            pub.publish(String(data=xml))
            assert peer.spin_until(lambda: len(peer.in_force) >= 1), 'no fault state echoed'
            peer.connected()
            values = dict(ros_parameters.values_from_files(DEFAULTS), **{
                'thrusters.source': 'urdf', 'body_frame': 'flu', 'robot_description': xml,
                'thrusters.max_forward': [50.01] * 4, 'thrusters.max_reverse': [40.21] * 4})
            tau = (30.0, -20.0, 3.0)
            setpoints, forces = peer.send(*tau)
            want_sp, want_f = expected(values, tau)
            assert setpoints == want_sp
            np.testing.assert_allclose(forces, want_f, rtol=1e-12, atol=1e-12)
        finally:
            peer.close()
        assert proc.stop() == 0
    log = (tmp_path / 'node.log').read_text()
    assert 'waiting for robot_description' in log
    assert 'thruster5_vertical1 left out' in log


def test_set_parameters_refuses_what_the_core_refuses(tmp_path, private_domain):
    """ros2 param set W_v / fault_bounds to a state the core refuses: refused with its reason.

    And a thruster_faults message with that state is rejected; the node keeps running on the
    state in force.
    """
    from hybrid_allocator_ros.allocation import HybridAllocator
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    six = ros_parameters.vehicle_file('six_thruster')
    values = ros_parameters.values_from_files(DEFAULTS, six)
    _, settings = ros_parameters.build(values)
    kwargs = ros_parameters.allocator_kwargs(values, settings.geometry, 6)
    bad_bounds = [2e-9, 1.0, 1.0, 1.0, 1.0, 1.0]
    bad_w_v = [1.0, 1.0, 1e-7]
    reasons = {}
    for name, value in (('fault_bounds', bad_bounds), ('W_v', bad_w_v)):
        with pytest.raises(ValueError) as info:
            HybridAllocator(**dict(kwargs, **{name: value}))
        reasons[name] = str(info.value).split(': got ')[0].split('; got ')[0]
    proc, domain = started(tmp_path, ['--params-file', DEFAULTS, '--params-file', six],
                           private_domain)
    with proc:
        peer = Peer(proc, domain)
        try:
            peer.connected()
            client = peer.node.create_client(SetParameters, '/hybrid_allocator/set_parameters')
            assert client.wait_for_service(timeout_sec=10.0)
            before = peer.send(100.0, 50.0, 20.0)
            for name, value in (('fault_bounds', bad_bounds), ('W_v', bad_w_v)):
                req = SetParameters.Request(parameters=[ParameterMsg(
                    name=name, value=Parameter(name, value=value).get_parameter_value())])
                future = client.call_async(req)
                assert peer.spin_until(future.done, timeout=10.0)
                result = future.result().results[0]
                assert not result.successful and reasons[name] in result.reason, result.reason
            faults = peer.node.create_publisher(Float64MultiArray, 'thruster_faults', LATCHED)
            echoes = len(peer.in_force)
            faults.publish(Float64MultiArray(data=bad_bounds))
            assert peer.spin_until(lambda: len(peer.in_force) > echoes)
            assert list(peer.in_force[-1].data) == [1.0] * 6
            # Still allocating, as before.
            assert peer.send(100.0, 50.0, 20.0) == before
        finally:
            peer.close()
        assert proc.stop() == 0, (tmp_path / 'node.log').read_text()[-2000:]
        log = (tmp_path / 'node.log').read_text()
        assert 'rejected thruster_faults' in log and 'condition number' in log


@pytest.mark.parametrize('first, second', [('hybrid_allocator', '/**'),
                                           ('/**', 'hybrid_allocator'),
                                           ('/hybrid_allocator', '/**'),
                                           ('/**', '/**/hybrid_allocator')])
def test_load_file_applies_sections_as_rclpy_does(tmp_path, first, second, private_domain):
    """The later section wins, wildcard or not: rclpy's own resolution is the reference."""
    path = tmp_path / 'p.yaml'
    path.write_text(f'{first}:\n  ros__parameters:\n    epsilon: 0.01\n    tol: 1.0e-6\n'
                    f'{second}:\n  ros__parameters:\n    epsilon: 0.02\n'
                    'other_node:\n  ros__parameters:\n    epsilon: 0.03\n')
    context = Context()
    rclpy.init(context=context, domain_id=private_domain,
               args=['--ros-args', '--params-file', str(path)],
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('hybrid_allocator', context=context,
                                 automatically_declare_parameters_from_overrides=True)
        want = {name: node.get_parameter(name).value for name in ('epsilon', 'tol')}
        node.destroy_node()
    finally:
        context.try_shutdown()
    assert want == {'epsilon': 0.02, 'tol': 1e-6}
    assert ros_parameters.load_file(path) == want
    values = ros_parameters.values_from_files(path)
    assert (values['epsilon'], values['tol']) == (0.02, 1e-6)
