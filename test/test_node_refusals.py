"""The node outlives inputs the core refuses: fault states, early wrenches and fault messages.

In-process nodes (no DDS peer needed): each callback is called as the executor would call it.
"""

import contextlib

from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.node import allocator_node as node_module
from hybrid_allocator_ros.node import parameters as ros_parameters
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import String

#: A fault state of six_thruster.yaml that the core refuses: thrusters 0, 1 and 4 nearly dead
#: leave a free set whose condition number (after the eq. 23 weights) is above solver.COND_MAX.
REFUSED = [2.83e-9, 1.0, 1.54e-5, 4.52e-9, 6.4e-4, 0.0488]


def faults_cdr(values):
    """Return a thruster_faults message as the node's subscription delivers it (CDR bytes)."""
    return serialize_message(Float64MultiArray(data=values))


@contextlib.contextmanager
def node_with(overrides, namespace):
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = node_module.HybridAllocatorNode(
            context=context, namespace=namespace, parameter_overrides=overrides)
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def vehicle_overrides(name):
    values = ros_parameters.load_file(ros_parameters.vehicle_file(name))
    return [Parameter(k, value=v) for k, v in values.items()]


def core_of(name):
    """Return an independent HybridAllocator of a shipped vehicle (the node's own rules)."""
    values = ros_parameters.values_from_files(ros_parameters.vehicle_file(name))
    return ros_parameters.build(values)[0]


def test_the_core_refuses_this_fault_state():
    # The premise of the tests below, checked on its own.
    alloc = core_of('six_thruster')
    with pytest.raises(ValueError, match='condition'):
        alloc.set_fault_bounds(REFUSED)
    assert alloc.fault_bounds.tolist() == [1.0] * 6


def test_a_refused_fault_message_is_counted_and_the_state_kept():
    with node_with(vehicle_overrides('six_thruster'), 'refusals_msg') as node:
        node._on_faults(faults_cdr([1.0, 0.5, 1.0, 1.0, 1.0, 1.0]))
        assert node._allocator.fault_bounds.tolist() == [1.0, 0.5, 1.0, 1.0, 1.0, 1.0]
        before = node._stats.rejected_faults
        node._on_faults(faults_cdr(REFUSED))       # must not raise
        assert node._stats.rejected_faults == before + 1
        assert node._allocator.fault_bounds.tolist() == [1.0, 0.5, 1.0, 1.0, 1.0, 1.0]
        # And the node still allocates, as the core does in the state kept.
        ref = core_of('six_thruster')
        ref.set_fault_bounds([1.0, 0.5, 1.0, 1.0, 1.0, 1.0])
        tau = (100.0, 20.0, 5.0)
        got = node._allocator.allocate(tau).setpoints.tolist()
        assert got == ref.allocate(tau).setpoints.tolist()


def test_a_refused_fault_bounds_parameter_is_refused_with_the_cores_reason():
    with node_with(vehicle_overrides('six_thruster'), 'refusals_param') as node:
        result = node.set_parameters([Parameter('fault_bounds', value=REFUSED)])[0]
        assert not result.successful and 'condition' in result.reason
        assert list(node.get_parameter('fault_bounds').value) == [1.0] * 6
        ok = node.set_parameters([Parameter('fault_bounds', value=[1.0] * 5 + [0.5])])[0]
        assert ok.successful
        assert node._allocator.fault_bounds.tolist() == [1.0] * 5 + [0.5]


def test_parameter_bounds_cache_follows_a_parameter_set():
    # Fault messages use the fault_bounds parameter cached per settings object: a new set
    # must be seen by the next message.
    with node_with([], 'refusals_cache') as node:
        node._on_faults(faults_cdr([1.0, 1.0, 0.5, 1.0]))
        assert node._allocator.fault_bounds.tolist() == [1.0, 1.0, 0.5, 1.0]
        assert node.set_parameters([Parameter('fault_bounds', value=[0.25, 1.0, 1.0, 1.0])])[
            0].successful
        node._on_faults(faults_cdr([1.0, 1.0, 0.5, 1.0]))
        assert node._allocator.fault_bounds.tolist() == [0.25, 1.0, 0.5, 1.0]


def test_before_the_urdf_wrenches_are_refused_and_faults_held():
    from geometry_msgs.msg import Wrench
    from test_urdf import xml   # the BlueROV2 Heavy URDF of the test data
    overrides = vehicle_overrides('bluerov2_heavy')
    overrides = [p for p in overrides if p.name == 'body_frame' or p.name in (
        'thrusters.max_forward', 'thrusters.max_reverse')]
    overrides.append(Parameter('thrusters.source', value='urdf'))
    with node_with(overrides, 'refusals_urdf') as node:
        assert node._allocator is None
        node._on_wrench(Wrench())                                   # must not raise
        assert node._stats.rejected_wrench == 1
        node._on_faults(faults_cdr([1.0, 0.0, 1.0, 1.0]))
        node._on_description(String(data=xml()))
        assert node._allocator is not None
        # The fault message held before the URDF is in force now.
        assert np.array_equal(node._allocator.fault_bounds, [1.0, 0.0, 1.0, 1.0])
        assert node._allocator.allocate((10.0, 0.0, 0.0)).setpoints.tolist()[1] == 0


def test_core_accepts_the_default_paper_x():
    # Guard: the cached parameter bounds equal the parameter itself on the default node.
    with node_with([], 'refusals_default') as node:
        assert node._settings_bounds() == [1.0] * 4
        assert node._allocator.allocate((0.5, 0.0, 0.0)).setpoints.tolist() == \
            HybridAllocator().allocate((0.5, 0.0, 0.0)).setpoints.tolist()


def test_wrench_bytes_that_do_not_decode_are_refused_and_the_node_goes_on():
    """The wrench subscription is raw: undecodable bytes count as rejected, never raise."""
    from geometry_msgs.msg import Wrench
    from hybrid_allocator_ros.node import messages as ros_messages
    from rclpy.serialization import serialize_message
    with node_with([], 'refusals_raw') as node:
        published = []
        node._setpoints_pub.publish = published.append
        node._on_wrench_queued(ros_messages.CDR_LE + bytes(20), {})   # truncated
        assert node._stats.rejected_wrench == 1 and published == []
        w = Wrench()
        w.force.x = 0.5
        node._on_wrench_queued(serialize_message(w), {})
        assert node._stats.rejected_wrench == 1 and len(published) == 1
        assert published[0] == ros_messages.setpoints_cdr(
            node._allocator.allocate((0.5, 0.0, 0.0)).setpoints_list)


class _Lines:
    """Record what the node logs, per severity (the node's logger replaced)."""

    def __init__(self):
        self.lines = []

    def __getattr__(self, severity):
        return lambda message, **kwargs: self.lines.append((severity, message))


def test_log_throttle_lets_one_line_per_key_and_period_through():
    from hybrid_allocator_ros.node.throttle import LogThrottle
    now = [100.0]
    gate = LogThrottle(1.0, clock=lambda: now[0])
    assert gate.due('a') and not gate.due('a') and gate.due('b')
    now[0] += 0.99
    assert not gate.due('a') and gate.due('a', period=0.5)
    now[0] += 1.0
    assert gate.due('a') and gate.due('b')


def test_a_fault_estimate_and_a_flood_of_bad_wrenches_log_a_line_per_period_not_per_message(
        monkeypatch):
    """100 fresh s_i and 100 bad wrenches within a second: a line or two each, not 100.

    rclpy's own throttle costs ~0.5 ms per call even when it suppresses the line, so the node
    must not call its logger per message; a thruster lost is still logged at once.
    """
    with node_with([Parameter('input_timeout', Parameter.Type.DOUBLE, 0.0)],
                   'refusals_flood') as node:
        lines = _Lines()
        monkeypatch.setattr(node, 'get_logger', lambda: lines)
        rng = np.random.default_rng(5)
        for s in rng.uniform(0.3, 1.0, (100, 4)):
            node._on_faults_alone(faults_cdr(s.tolist()), {})
        assert node._stats.fault_state_changes >= 100
        # Each message timed whole (parsing, state, log, echo, idle work): at least its state.
        assert node._stats.fault_messages == 100
        assert node._stats.fault_message_seconds_total >= node._stats.fault_state_seconds_total
        info = [m for sev, m in lines.lines if sev == 'info']
        assert 1 <= len(info) <= 2, info
        node._on_faults_alone(faults_cdr([0.0, 1.0, 1.0, 1.0]), {})
        info = [m for sev, m in lines.lines if sev == 'info']
        assert info[-1].startswith('thruster_faults: [0.0, 1.0, 1.0, 1.0]')
        before = len(lines.lines)
        for _ in range(100):
            node._on_wrench_raw(b'\x00\x01')
        assert node._stats.rejected_wrench == 100
        assert 1 <= len(lines.lines) - before <= 2
