"""The hybrid_allocator node as ros2 run starts it, spoken to over DDS on localhost.

One node process (the installed console script with ``--ros-args --params-file
config/hybrid_allocator.yaml``) serves the whole module; every test leaves its parameters and
fault state as it found them.
"""

import contextlib
import math
import os
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import DEFAULT_B
from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.node import allocator_node as node_module
from hybrid_allocator_ros.node import parameters as ros_parameters
from hybrid_allocator_ros.process import NodeProcess
from hybrid_allocator_ros.process import ros_environment
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.msg import ParameterValue
from rcl_interfaces.srv import DescribeParameters
from rcl_interfaces.srv import GetParameters
from rcl_interfaces.srv import SetParameters
from rcl_interfaces.srv import SetParametersAtomically
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config', 'hybrid_allocator.yaml')
NODE = '/hybrid_allocator'
HEALTHY = [1.0, 1.0, 1.0, 1.0]
LATCHED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def config_parameters():
    """Return the ros__parameters of the default configuration file."""
    return ros_parameters.load_file(CONFIG)


def reference_allocator(**changes):
    """Return a HybridAllocator built directly from the configuration file's values."""
    p = dict(config_parameters(), **changes)
    return HybridAllocator(
        fault_bounds=p['fault_bounds'], epsilon=p['epsilon'], tol=p['tol'],
        max_iterations=p['max_iterations'], W_v=p['W_v'], mode=p['mode'],
        warm_start=p['warm_start'], directions=p['directions'],
        reverse_ratio=p['reverse_ratio'], thrust_exponent=p['thrust_exponent'],
        full_scale=p['full_scale'])


def round_half_away(x):
    """Round to the nearest integer, halves away from zero (the paper's -100..100 steps)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def value_msg(value):
    """Return the ParameterValue message ``ros2 param set`` would send for ``value``."""
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    if isinstance(value, str):
        return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    if all(isinstance(v, str) for v in value):
        return ParameterValue(type=ParameterType.PARAMETER_STRING_ARRAY,
                              string_array_value=list(value))
    if all(isinstance(v, int) for v in value):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER_ARRAY,
                              integer_array_value=list(value))
    return ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                          double_array_value=[float(v) for v in value])


def plain(value_message):
    """Return the Python value of a ParameterValue message."""
    t = value_message.type
    return {
        ParameterType.PARAMETER_BOOL: lambda m: m.bool_value,
        ParameterType.PARAMETER_INTEGER: lambda m: m.integer_value,
        ParameterType.PARAMETER_DOUBLE: lambda m: m.double_value,
        ParameterType.PARAMETER_STRING: lambda m: m.string_value,
        ParameterType.PARAMETER_DOUBLE_ARRAY: lambda m: list(m.double_array_value),
        ParameterType.PARAMETER_INTEGER_ARRAY: lambda m: list(m.integer_array_value),
        ParameterType.PARAMETER_STRING_ARRAY: lambda m: list(m.string_array_value),
    }[t](value_message)


class Client:
    """The test's side of the conversation: publishers, subscriptions and parameter services."""

    def __init__(self, process, domain_id=None):
        self.process = process
        self.context = Context()
        # No signal handlers: Ctrl-C belongs to pytest.
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('hybrid_allocator_test_client', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        n = self.node
        self.wrench_pub = n.create_publisher(Wrench, 'wrench_cmd', 10)
        self.best_effort_pub = n.create_publisher(
            Wrench, 'wrench_cmd', QoSProfile(depth=10,
                                             reliability=ReliabilityPolicy.BEST_EFFORT))
        self.faults_pub = n.create_publisher(Float64MultiArray, 'thruster_faults', LATCHED)
        self.setpoints, self.demands, self.achieved, self.in_force, self.diagnostics = (
            [], [], [], [], [])
        n.create_subscription(Int16MultiArray, 'thruster_setpoints', self.setpoints.append, 100)
        n.create_subscription(Float64MultiArray, 'thruster_demands', self.demands.append, 100)
        n.create_subscription(Wrench, 'wrench_achieved', self.achieved.append, 100)
        n.create_subscription(Float64MultiArray, 'thruster_faults_in_force',
                              self.in_force.append, LATCHED)
        n.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        self.set_srv = n.create_client(SetParameters, NODE + '/set_parameters')
        self.atomic_srv = n.create_client(SetParametersAtomically,
                                          NODE + '/set_parameters_atomically')
        self.get_srv = n.create_client(GetParameters, NODE + '/get_parameters')
        self.describe_srv = n.create_client(DescribeParameters, NODE + '/describe_parameters')

    def spin_until(self, predicate, timeout=5.0):
        """Spin until ``predicate()`` is true; return whether it became true in time."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            assert self.process.running(), 'the node process died'
            self.executor.spin_once(timeout_sec=0.01)
        return predicate()

    def spin_for(self, seconds):
        """Spin for ``seconds`` (to let messages that should not come have their chance)."""
        self.spin_until(lambda: False, timeout=seconds)

    def wait_ready(self):
        """Wait for discovery both ways and for the parameter services."""
        for srv in (self.set_srv, self.atomic_srv, self.get_srv, self.describe_srv):
            assert srv.wait_for_service(timeout_sec=15.0), f'{srv.srv_name} not available'
        assert self.spin_until(lambda: (
            self.wrench_pub.get_subscription_count() >= 1
            and self.faults_pub.get_subscription_count() >= 1
            and self.node.count_publishers('thruster_setpoints') >= 1
            and self.in_force), timeout=15.0), 'the node was not discovered'
        self.spin_for(0.2)

    def call(self, client, request):
        """Call a service and return its response."""
        future = client.call_async(request)
        assert self.spin_until(future.done, timeout=5.0), f'{client.srv_name} did not answer'
        return future.result()

    def set_each(self, **values):
        """Set parameters one by one (``ros2 param set``); return the SetParametersResults."""
        req = SetParameters.Request(parameters=[
            ParameterMsg(name=k, value=value_msg(v)) for k, v in values.items()])
        return self.call(self.set_srv, req).results

    def set_atomically(self, **values):
        """Set parameters as one transaction; return the SetParametersResult."""
        req = SetParametersAtomically.Request(parameters=[
            ParameterMsg(name=k, value=value_msg(v)) for k, v in values.items()])
        return self.call(self.atomic_srv, req).result

    def get(self, *names):
        """Return the ParameterValue messages of ``names``."""
        return self.call(self.get_srv, GetParameters.Request(names=list(names))).values

    def get_values(self, *names):
        """Return ``{name: python value}``."""
        return {k: plain(v) for k, v in zip(names, self.get(*names))}

    def drain(self):
        """Let in-flight messages arrive, then forget everything received."""
        self.spin_for(0.05)
        for queue in (self.setpoints, self.demands, self.achieved, self.in_force):
            queue.clear()

    def send(self, tau, publisher=None, wait=True):
        """Publish a wrench; with ``wait``, return the setpoints message it caused."""
        msg = Wrench()
        msg.force.x, msg.force.y, msg.torque.z = (float(v) for v in tau)
        before = len(self.setpoints)
        (publisher or self.wrench_pub).publish(msg)
        if not wait:
            return None
        assert self.spin_until(lambda: len(self.setpoints) > before), f'no setpoints for {tau}'
        assert len(self.setpoints) == before + 1, 'more than one setpoints message per wrench'
        return self.setpoints[-1]

    def send_faults(self, bounds):
        """Publish a thruster_faults message and return the fault state echoed in force."""
        before = len(self.in_force)
        self.faults_pub.publish(Float64MultiArray(data=[float(v) for v in bounds]))
        assert self.spin_until(lambda: len(self.in_force) > before), 'no thruster_faults echo'
        return list(self.in_force[-1].data)

    def latest_status(self, since):
        """Wait for a /diagnostics message newer than index ``since``; return its key values."""
        assert self.spin_until(lambda: len(self.diagnostics) > since, timeout=3.0), \
            'no /diagnostics'
        status = self.diagnostics[-1].status[0]
        return status, {kv.key: kv.value for kv in status.values}

    @contextlib.contextmanager
    def parameters(self, **values):
        """Set parameters for the duration of a ``with`` block, then restore them."""
        old = self.get_values(*values)
        results = self.set_each(**values)
        assert all(r.successful for r in results), [r.reason for r in results]
        try:
            yield
        finally:
            assert all(r.successful for r in self.set_each(**old))

    def close(self):
        """Shut the client's context down."""
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture(scope='module')
def client(tmp_path_factory):
    """Start the node as ros2 run does; yield a connected Client; stop both."""
    log = tmp_path_factory.mktemp('node') / 'hybrid_allocator.log'
    proc = NodeProcess('hybrid_allocator', ros_args=['--params-file', CONFIG], log_path=log)
    with proc:
        c = Client(proc)
        try:
            c.wait_ready()
            # The watchdog off, except in its own test: on a loaded machine the gap between
            # two test messages can exceed input_timeout, and its zero setpoints would
            # interleave with the replies.
            assert c.set_each(input_timeout=0.0)[0].successful
            yield c
            assert proc.running(), 'the node died during the tests'
        finally:
            c.close()
        code = proc.stop()
    assert code == 0, f'the node exited with {code}: {log.read_text()[-2000:]}'


def setpoints_of(msg):
    """Return the setpoint list of an Int16MultiArray and check its layout label."""
    assert [d.label for d in msg.layout.dim] == ['thruster']
    assert msg.layout.dim[0].size == len(msg.data)
    return list(msg.data)


TAUS = [
    (0.5, 0.0, 0.0), (0.1, -0.2, 0.05), (0.3, 0.3, 0.3),     # pseudoinverse region
    (0.6, 0.35, 0.1), (-0.4, 0.55, -0.2), (0.2, -0.1, 0.8),  # beyond: fixed point or outside
    (1.0, 1.0, 1.0), (-0.9, 0.8, -0.7), (0.0, 0.0, 0.0),
]


def test_wrench_to_setpoints_equals_the_core(client):
    """Each wrench gives one setpoints message, equal to allocate() for the same tau."""
    ref = reference_allocator()
    client.drain()
    regions = set()
    for tau in TAUS:
        expected = ref.allocate(tau)
        regions.add(expected.region)
        got = setpoints_of(client.send(tau))
        assert got == expected.setpoints.tolist(), tau
    assert {'pseudoinverse', 'fixed_point', 'outside'} <= regions, regions
    assert client.spin_until(lambda: len(client.achieved) == len(TAUS))
    # The tuning outputs: u and B u of the last command.
    last = ref.allocate(TAUS[-2])
    client.send(TAUS[-2])
    assert client.spin_until(lambda: len(client.achieved) == len(TAUS) + 1)
    np.testing.assert_allclose(client.demands[-1].data, last.u, atol=1e-9)
    a = client.achieved[-1]
    np.testing.assert_allclose([a.force.x, a.force.y, a.torque.z], DEFAULT_B @ last.u,
                               atol=1e-9)


def test_best_effort_publisher_is_heard(client):
    """wrench_cmd matches a best-effort publisher as well as a reliable one."""
    assert client.best_effort_pub.get_subscription_count() >= 1
    client.drain()
    got = setpoints_of(client.send((0.2, 0.0, 0.0), publisher=client.best_effort_pub))
    assert got == [20, 20, 20, 20]  # 4 * B^T tau = 0.2 each: pinv of the paper's B


def test_one_message_per_wrench(client):
    """A burst of 40 wrenches gives exactly 40 setpoints messages, in order."""
    ref = reference_allocator()
    rng = np.random.default_rng(3)
    taus = rng.uniform(-0.6, 0.6, size=(40, 3))
    with client.parameters(input_timeout=0.0):
        client.drain()
        # In bursts of five: the best-effort subscription keeps ten, so a loaded machine
        # cannot make it drop one.
        for k in range(0, len(taus), 5):
            for tau in taus[k:k + 5]:
                client.send(tau, wait=False)
            assert client.spin_until(lambda: len(client.setpoints) >= k + 5)
        client.spin_for(0.3)
        assert [setpoints_of(m) for m in client.setpoints] == [
            ref.allocate(t).setpoints.tolist() for t in taus]


def test_ht1_fault_reallocates_to_the_other_three(client):
    """HT1 dead: HT1 gets 0 and HT2..HT4 the exact three-thruster solution."""
    tau = (0.23, 0.04, -0.11)
    client.drain()
    healthy = setpoints_of(client.send(tau))
    assert healthy[0] != 0  # 4 * b1 . tau = 0.16: the healthy pseudoinverse uses HT1
    assert client.send_faults([0.0, 1.0, 1.0, 1.0]) == [0.0, 1.0, 1.0, 1.0]
    try:
        # By hand, with columns b2..b4 of B: X+Y gives u3, X+N gives u4, Y+N gives u2.
        tx, ty, tn = tau
        u = [-2.0 * (ty + tn), 2.0 * (tx + ty), 2.0 * (tx + tn)]
        np.testing.assert_allclose(u, np.linalg.inv(DEFAULT_B[:, 1:]) @ tau, atol=1e-12)
        assert max(abs(x) for x in u) <= 1.0  # inside the three-thruster attainable set
        expected = [0] + [round_half_away(100.0 * x) for x in u]
        assert expected == [0, 14, 54, 24]
        assert setpoints_of(client.send(tau)) == expected
        assert setpoints_of(client.send((-0.1, 0.2, 0.15))) == [0, -70, 20, 10]
        # The operator parameter and the detector's message combine by element-wise minimum.
        since = len(client.in_force)
        with client.parameters(fault_bounds=[1.0, 0.5, 1.0, 1.0]):
            assert client.spin_until(lambda: len(client.in_force) > since)
            assert list(client.in_force[-1].data) == [0.0, 0.5, 1.0, 1.0]
            since = len(client.diagnostics)
            status, values = client.latest_status(since)
            assert values['fault_bounds_in_force'] == '[0, 0.5, 1, 1]'
        # vol(Phi) with HT1 out: 8 |det B[:, 1:]| = 0.5, against 2.0 healthy.
        status, values = client.latest_status(len(client.diagnostics))
        assert float(values['manoeuvrability']) == pytest.approx(0.25)
        assert status.level == b'\x01'  # WARN: a fault in force
    finally:
        assert client.send_faults(HEALTHY) == HEALTHY
    assert setpoints_of(client.send(tau)) == healthy


def test_parameters_describe_get_set(client):
    """The services ros2 param describe / get / set call: ranges, reasons, integers."""
    names = ['epsilon', 'tol', 'fault_bounds', 'max_iterations', 'mode', 'W_v',
             'force_scale', 'torque_scale', 'directions', 'reverse_ratio', 'thrust_exponent',
             'full_scale', 'input_timeout']
    described = client.call(client.describe_srv,
                            DescribeParameters.Request(names=names)).descriptors
    for d in described:
        assert d.description, d.name
    by_name = {d.name: d for d in described}
    assert by_name['epsilon'].type == ParameterType.PARAMETER_DOUBLE
    r = by_name['epsilon'].floating_point_range[0]
    assert (r.from_value, r.to_value) == (0.0, 1.0)
    assert by_name['max_iterations'].integer_range[0].from_value == 0
    assert by_name['max_iterations'].integer_range[0].to_value == 1000
    assert by_name['full_scale'].integer_range[0].to_value == 32767

    original = client.get_values('epsilon', 'tol', 'fault_bounds', 'mode')
    assert original == {'epsilon': 1e-3, 'tol': 1e-9, 'fault_bounds': HEALTHY,
                        'mode': 'least_squares'}
    try:
        assert client.set_each(epsilon=0.01)[0].successful
        assert client.get_values('epsilon') == {'epsilon': 0.01}
        # Rejected values: a reason, and nothing changes.
        for name, bad in [('epsilon', 1.5), ('epsilon', 0.0), ('epsilon', math.nan),
                          ('tol', -1.0), ('tol', 0.0), ('fault_bounds', [1.0, 1.0]),
                          ('fault_bounds', [1.0, math.nan, 1.0, 1.0]),
                          ('fault_bounds', [1.0, 1.2, 1.0, 1.0]), ('mode', 'bogus'),
                          ('epsilon', 'small'), ('directions', [1, 0, 1, 1]),
                          ('max_iterations', 1001), ('max_iterations', 1000000)]:
            result = client.set_each(**{name: bad})[0]
            assert not result.successful, (name, bad)
            assert result.reason, (name, bad)
        assert client.get_values('epsilon', 'tol', 'fault_bounds', 'mode') == dict(
            original, epsilon=0.01)
        # `ros2 param set /hybrid_allocator tol 1` sends an INTEGER: accepted as 1.0.
        assert client.set_each(tol=1)[0].successful
        (tol,) = client.get('tol')
        assert tol.type == ParameterType.PARAMETER_DOUBLE and tol.double_value == 1.0
        assert client.set_each(fault_bounds=[1, 1, 1, 1])[0].successful
        # Atomic: one bad value rejects the whole set.
        result = client.set_atomically(epsilon=0.02, tol=-1.0)
        assert not result.successful and 'tol' in result.reason
        assert client.get_values('epsilon', 'tol') == {'epsilon': 0.01, 'tol': 1.0}
        assert client.set_atomically(epsilon=0.02, tol=1e-8).successful
        assert client.get_values('epsilon', 'tol') == {'epsilon': 0.02, 'tol': 1e-8}
        # Parameters the node does not own are not its business; read-only ones stay put.
        assert client.set_each(use_sim_time=False)[0].successful
        assert not client.set_each(**{'thrusters.names': ['a', 'b', 'c', 'd']})[0].successful
    finally:
        assert client.set_atomically(**original).successful


def test_integral_doubles_for_integer_parameters(client):
    """Through SetParameters, 100.0 for an integer parameter sets 100; 99.5 is refused."""
    original = client.get_values('max_iterations', 'full_scale', 'directions')
    try:
        results = client.set_each(max_iterations=100.0, full_scale=1000.0)
        assert all(r.successful for r in results), [r.reason for r in results]
        cap, scale = client.get('max_iterations', 'full_scale')
        assert (cap.type, cap.integer_value) == (ParameterType.PARAMETER_INTEGER, 100)
        assert (scale.type, scale.integer_value) == (ParameterType.PARAMETER_INTEGER, 1000)
        tau = (0.6, 0.35, 0.1)
        client.drain()
        assert setpoints_of(client.send(tau)) == \
            reference_allocator(full_scale=1000).allocate(tau).setpoints.tolist()
        for name, bad in [('full_scale', 99.5), ('max_iterations', 2.5),
                          ('max_iterations', math.inf), ('directions', [1.0, -1.5, 1.0, 1.0])]:
            result = client.set_each(**{name: bad})[0]
            assert not result.successful, (name, bad)
            assert 'type' in result.reason.lower(), result.reason
        assert client.get_values('max_iterations', 'full_scale') == {
            'max_iterations': 100, 'full_scale': 1000}
    finally:
        assert client.set_atomically(**original).successful


def test_body_frame_flu_reads_rep103_commands(client):
    """The same physical command in FRD (default) and in FLU (REP-103) gives the same output."""
    tau = (0.2, 0.15, 0.1)   # FRD: sway to starboard, yaw bow to starboard
    flu = (0.2, -0.15, -0.1)  # the same command in base_link axes
    ref = reference_allocator()
    client.drain()
    frd_sp = setpoints_of(client.send(tau))
    assert frd_sp == ref.allocate(tau).setpoints.tolist() == [45, -5, 25, 15]
    # Read as FRD, the FLU message is a different command (the bug the parameter prevents).
    assert setpoints_of(client.send(flu)) != frd_sp
    assert client.get_values('body_frame') == {'body_frame': 'frd'}
    with client.parameters(body_frame='flu'):
        client.drain()
        assert setpoints_of(client.send(flu)) == frd_sp
        # wrench_achieved comes back in the command's (FLU) axes: B u = tau inside Phi.
        assert client.spin_until(lambda: len(client.achieved) == 1)
        a = client.achieved[-1]
        np.testing.assert_allclose([a.force.x, a.force.y, a.torque.z], flu, atol=1e-12)
        # A value that is neither is refused with a reason, and the frame stays flu.
        for bad in ('ned', 'FLU', 'base_link'):
            result = client.set_each(body_frame=bad)[0]
            assert not result.successful and 'body_frame' in result.reason, bad
        assert client.get_values('body_frame') == {'body_frame': 'flu'}
        assert setpoints_of(client.send(flu)) == frd_sp
    assert setpoints_of(client.send(tau)) == frd_sp


def test_parameters_take_effect_from_the_next_message(client):
    """full_scale, the wrench normalisation and mode change what the next wrench gives."""
    tau = (0.6, 0.35, 0.1)
    client.drain()
    with client.parameters(full_scale=1000):
        assert setpoints_of(client.send(tau)) == \
            reference_allocator(full_scale=1000).allocate(tau).setpoints.tolist()
    with client.parameters(force_scale=200.0, torque_scale=50):
        got = setpoints_of(client.send((120.0, 70.0, 5.0)))
        assert got == reference_allocator().allocate(tau).setpoints.tolist()
    with client.parameters(mode='scaling'):
        outside = (1.0, 1.0, 1.0)
        assert setpoints_of(client.send(outside)) == \
            reference_allocator(mode='scaling').allocate(outside).setpoints.tolist()
    with client.parameters(directions=[1, -1, 1, 1]):
        plain_sp = reference_allocator().allocate(tau).setpoints.tolist()
        got = setpoints_of(client.send(tau))
        assert got == [plain_sp[0], -plain_sp[1], plain_sp[2], plain_sp[3]]


def test_bad_messages_are_rejected_counted_and_survived(client):
    """NaN/Inf wrenches and malformed fault messages: no output, no crash, counted."""
    with client.parameters(input_timeout=0.0):
        client.drain()
        for tau in [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf)]:
            client.send(tau, wait=False)
        for bounds in [[1.0, 1.0, 1.0], [1.5, 1.0, 1.0, 1.0], [math.nan, 1.0, 1.0, 1.0],
                       [1.0, 1.0, 1.0, -0.1], []]:
            # Every fault message is answered on thruster_faults_in_force, here unchanged.
            assert client.send_faults(bounds) == HEALTHY
        client.spin_for(0.3)
        assert client.setpoints == [] and client.demands == []
        assert client.process.running()
        assert setpoints_of(client.send((0.5, 0.0, 0.0))) == [50, 50, 50, 50]
        status, values = client.latest_status(len(client.diagnostics))
        assert int(values['rejected_wrench']) >= 3
        assert int(values['rejected_faults']) >= 5
        for m in client.demands + client.achieved:
            data = list(m.data) if hasattr(m, 'data') else [m.force.x, m.force.y, m.torque.z]
            assert all(math.isfinite(v) for v in data)


def test_watchdog_zeroes_once_and_resumes(client):
    """No wrench for input_timeout: one zero setpoints message; the next wrench resumes."""
    with client.parameters(input_timeout=0.2):
        client.drain()
        assert setpoints_of(client.send((0.5, 0.0, 0.0))) == [50, 50, 50, 50]
        assert client.spin_until(lambda: len(client.setpoints) == 2, timeout=3.0)
        assert setpoints_of(client.setpoints[1]) == [0, 0, 0, 0]
        assert client.spin_until(lambda: list(client.demands[-1].data) == [0.0] * 4)
        client.spin_for(0.6)
        assert len(client.setpoints) == 2, 'zero setpoints are sent once per time-out'
        status, values = client.latest_status(len(client.diagnostics))
        assert values['watchdog'] == 'timed_out'
        assert setpoints_of(client.send((0.0, 0.5, 0.0))) == [50, -50, 50, -50]
        status, values = client.latest_status(len(client.diagnostics))
        assert values['watchdog'] in ('active', 'timed_out')  # active unless it timed out again
        assert int(values['watchdog_trips']) >= 1


def test_diagnostics_report(client):
    """About once a second: fault state, manoeuvrability, iterations, rejects, watchdog."""
    since = len(client.diagnostics)
    status, values = client.latest_status(since)
    assert status.name == 'hybrid_allocator: control allocation'
    for key in ['fault_bounds_in_force', 'fault_bounds_parameter', 'fault_bounds_message',
                'manoeuvrability', 'iterations_mean_in_window', 'iterations_max_in_window',
                'iterations_max_total', 'rejected_wrench', 'rejected_faults', 'watchdog']:
        assert key in values, key
    assert values['fault_bounds_in_force'] == '[1, 1, 1, 1]'
    assert float(values['manoeuvrability']) == pytest.approx(1.0)


def test_diagnostics_no_cap_warning_with_max_iterations_zero(client):
    """max_iterations 0 (straight to the exact step): no 'hit max_iterations' WARN."""
    with client.parameters(max_iterations=0, input_timeout=0.0):
        client.latest_status(len(client.diagnostics))   # a window that starts with cap 0
        since = len(client.diagnostics)
        client.drain()
        for tau in TAUS[3:6]:   # beyond the pseudoinverse region
            client.send(tau)
        status, values = client.latest_status(since)
        assert values['max_iterations'] == '0'
        assert values['iterations_at_cap_in_window'] == '0'
        assert status.level == b'\x00', status.message   # OK: healthy, nothing rejected


def test_integers_in_parameter_file_are_doubles(tmp_path, private_domain):
    """A parameter file with ``tol: 1`` (a YAML integer) for a double parameter starts."""
    params = dict(config_parameters(), tol=1, force_scale=2, fault_bounds=[1, 1, 0, 1],
                  max_iterations=50.0, full_scale=100.0)
    path = tmp_path / 'integers.yaml'
    path.write_text(yaml.safe_dump({'hybrid_allocator': {'ros__parameters': params}}))
    # A second node named hybrid_allocator, apart from the session's (private_domain: held).
    domain = private_domain
    proc = NodeProcess('hybrid_allocator', ros_args=['--params-file', str(path)],
                       env=ros_environment(domain_id=domain), log_path=tmp_path / 'node.log')
    with proc:
        c = Client(proc, domain_id=domain)
        try:
            c.wait_ready()
            tol, scale, bounds = c.get('tol', 'force_scale', 'fault_bounds')
            assert (tol.type, tol.double_value) == (ParameterType.PARAMETER_DOUBLE, 1.0)
            assert scale.double_value == 2.0
            assert list(bounds.double_array_value) == [1.0, 1.0, 0.0, 1.0]
            cap, scale = c.get('max_iterations', 'full_scale')
            assert (cap.type, cap.integer_value) == (ParameterType.PARAMETER_INTEGER, 50)
            assert (scale.type, scale.integer_value) == (ParameterType.PARAMETER_INTEGER, 100)
            assert list(c.in_force[-1].data) == [1.0, 1.0, 0.0, 1.0]
            # force_scale 2: force.x = 1.0 is tau_X = 0.5; HT3 dead gets 0.
            expected = reference_allocator(fault_bounds=[1, 1, 0, 1]).allocate((0.5, 0, 0))
            assert setpoints_of(c.send((1.0, 0.0, 0.0))) == expected.setpoints.tolist()
        finally:
            c.close()
        assert proc.stop() == 0


def test_invalid_parameter_file_stops_start_up(tmp_path, private_domain):
    """An invalid value in the parameter file: exit code 1 and a message naming it."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump({'hybrid_allocator': {'ros__parameters': dict(
        config_parameters(), fault_bounds=[1.0, 1.0, 2.0, 1.0])}}))
    log = tmp_path / 'bad.log'
    proc = NodeProcess('hybrid_allocator', ros_args=['--params-file', str(bad)],
                       env=ros_environment(domain_id=private_domain), log_path=log)
    with proc:
        deadline = time.monotonic() + 15.0
        while proc.running() and time.monotonic() < deadline:
            time.sleep(0.05)
        code = proc.stop()
    assert code == 1
    assert 'fault_bounds' in log.read_text()


#: In-process test nodes live here, apart from the module's /hybrid_allocator process.
SCRATCH_NS = 'start_up_test'


@contextlib.contextmanager
def rclpy_context():
    """Yield an initialised rclpy Context of this process (loopback, the test domain)."""
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        context.try_shutdown()


def test_start_up_overrides_are_coerced_in_process():
    """Overrides (as a parameter file gives them) of the other type are converted."""
    overrides = [Parameter('tol', Parameter.Type.INTEGER, 1),
                 Parameter('max_iterations', Parameter.Type.DOUBLE, 50.0),
                 Parameter('body_frame', Parameter.Type.STRING, 'flu')]
    with rclpy_context() as context:
        n = node_module.HybridAllocatorNode(
            context=context, namespace=SCRATCH_NS, parameter_overrides=overrides)
        try:
            assert n.get_parameter('tol').type_ == Parameter.Type.DOUBLE
            assert n.get_parameter('tol').value == 1.0
            assert n.get_parameter('max_iterations').type_ == Parameter.Type.INTEGER
            assert n.get_parameter('max_iterations').value == 50
            assert n.get_parameter('body_frame').value == 'flu'
        finally:
            n.destroy_node()


def test_coerce_overrides_without_rclpy_private_dict():
    """No (or an unexpected) _parameter_overrides: nothing touched, False, no exception."""
    class Bare:
        pass

    assert node_module.coerce_overrides(Bare()) is False
    odd = Bare()
    odd._parameter_overrides = (('tol', 1),)
    assert node_module.coerce_overrides(odd) is False
    assert odd._parameter_overrides == (('tol', 1),)


def test_start_up_without_coercion(monkeypatch):
    """Without coercion the node starts on well-typed overrides; a mistyped one is named."""
    monkeypatch.setattr(node_module, 'coerce_overrides', lambda node: False)
    with rclpy_context() as context:
        n = node_module.HybridAllocatorNode(
            context=context, namespace=SCRATCH_NS,
            parameter_overrides=[Parameter('tol', Parameter.Type.DOUBLE, 1e-6)])
        try:
            assert n.get_parameter('tol').value == 1e-6
        finally:
            n.destroy_node()
        with pytest.raises(node_module.ConfigurationError) as err:
            node_module.HybridAllocatorNode(
                context=context, namespace=SCRATCH_NS,
                parameter_overrides=[Parameter('tol', Parameter.Type.INTEGER, 1)])
        assert "'tol'" in str(err.value) and 'write doubles as 1.0' in str(err.value)


def test_diagnostics_say_disabled_and_count_fault_state_changes(client):
    """input_timeout 0: 'disabled' even after wrenches; a fault state change is counted once."""
    client.send((0.3, 0.0, 0.0))
    _, values = client.latest_status(len(client.diagnostics))
    assert values['watchdog'] == 'disabled'
    before = int(values['fault_state_changes'])
    assert client.send_faults([1.0, 0.5, 1.0, 1.0]) == [1.0, 0.5, 1.0, 1.0]
    assert client.send_faults([1.0, 0.5, 1.0, 1.0]) == [1.0, 0.5, 1.0, 1.0]   # unchanged
    # A parameter set that leaves the fault state as it is changes nothing either.
    assert client.set_each(full_scale=100)[0].successful
    _, values = client.latest_status(len(client.diagnostics))
    assert int(values['fault_state_changes']) == before + 1
    assert float(values['fault_state_ms_last']) > 0.0
    assert client.send_faults(HEALTHY) == HEALTHY
    _, values = client.latest_status(len(client.diagnostics))
    assert int(values['fault_state_changes']) == before + 2
