"""Queued wrenches are allocated in one executor wake-up, fault messages where they were received.

An in-process node that is not spun while a sequence of wrench and fault messages reaches its
subscriptions; then its executor is woken and must answer every wrench, one setpoints message
each, each with the fault state in force at its reception. The expected setpoints are worked
by hand (the paper's X thrusters) and from numpy's pseudoinverse, not from the core.
"""

import math
import time

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import DEFAULT_B
from hybrid_allocator_ros.node import allocator_node as node_module
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy
from rclpy.qos import HistoryPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray

NS = 'drain_test'
KEEP_ALL = QoSProfile(depth=100, history=HistoryPolicy.KEEP_ALL,
                      reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def round_half_away(x):
    """Round to the nearest integer, halves away from zero (the paper's -100..100 steps)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def healthy(tau):
    """Setpoints of a tau inside the attainable set: 100 pinv(B) tau, rounded."""
    u = np.linalg.pinv(DEFAULT_B) @ np.asarray(tau)
    assert max(abs(u)) <= 1.0
    return [round_half_away(100.0 * x) for x in u]


class CountingNode(node_module.HybridAllocatorNode):
    """The node, counting its wrench wake-ups and the wrenches it allocates."""

    def __init__(self, **kwargs):
        """Start counting at zero."""
        self.wakeups = self.allocations = 0
        self.events = []    # 'allocate', and the topic of every publish call, in order
        super().__init__(**kwargs)
        for name in ('_setpoints_pub', '_in_force_pub', '_demands_pub', '_achieved_pub'):
            publisher = getattr(self, name)
            publisher.publish = self._logged(publisher.publish, name[1:-4])

    def _logged(self, publish, label):
        def logged(msg):
            self.events.append(label)
            return publish(msg)
        return logged

    def _on_wrench_queued(self, msg, info):
        self.wakeups += 1
        super()._on_wrench_queued(msg, info)

    def _prepare_ahead(self):
        self.events.append('prepare')
        super()._prepare_ahead()

    def _on_wrench(self, msg):
        self.allocations += 1
        self.events.append('allocate')
        super()._on_wrench(msg)


def wrench(tau):
    """Return the Wrench message of (X, Y, N)."""
    msg = Wrench()
    msg.force.x, msg.force.y, msg.torque.z = (float(v) for v in tau)
    return msg


class Rig:
    """An in-process node, not spun, and a client that publishes to it and records its outputs."""

    def __init__(self, context, batch_outputs):
        """Start both nodes and wait until each has discovered the other."""
        self.node = CountingNode(context=context, namespace=NS, parameter_overrides=[
            Parameter('input_timeout', Parameter.Type.DOUBLE, 0.0),
            Parameter('batch_outputs', Parameter.Type.BOOL, batch_outputs),
            Parameter(f'qos_overrides./{NS}/wrench_cmd.subscription.reliability',
                      Parameter.Type.STRING, 'reliable'),
            Parameter(f'qos_overrides./{NS}/wrench_cmd.subscription.history',
                      Parameter.Type.STRING, 'keep_all')])
        self.node_exec = SingleThreadedExecutor(context=context)
        self.node_exec.add_node(self.node)
        self.client = client = rclpy.create_node('drain_test_client', namespace=NS,
                                                 context=context)
        self.client_exec = SingleThreadedExecutor(context=context)
        self.client_exec.add_node(client)
        self.wrench_pub = client.create_publisher(Wrench, 'wrench_cmd', KEEP_ALL)
        self.faults_pub = client.create_publisher(Float64MultiArray, 'thruster_faults', LATCHED)
        self.setpoints, self.in_force, self.demands = [], [], []
        client.create_subscription(Int16MultiArray, 'thruster_setpoints',
                                   lambda m: self.setpoints.append(list(m.data)), KEEP_ALL)
        client.create_subscription(Float64MultiArray, 'thruster_faults_in_force',
                                   lambda m: self.in_force.append(list(m.data)), LATCHED)
        # A tuning subscriber: the node publishes thruster_demands and wrench_achieved too.
        client.create_subscription(Float64MultiArray, 'thruster_demands',
                                   lambda m: self.demands.append(list(m.data)), KEEP_ALL)
        node = self.node

        def matched():
            # Both directions: the node's volatile setpoints publisher drops what it
            # publishes before it has matched the client's subscription.
            return (self.wrench_pub.get_subscription_count() >= 1
                    and self.faults_pub.get_subscription_count() >= 1
                    and node._setpoints_pub.get_subscription_count() >= 1
                    and node._demands_pub.get_subscription_count() >= 1
                    and node._in_force_pub.get_subscription_count() >= 1)
        # Discovery needs neither node spun (the participant's threads do it).
        assert self.spin_client_until(matched), 'the node was not discovered'
        assert self.spin_client_until(lambda: self.in_force), 'no latched fault state'
        self.in_force.clear()
        node.events.clear()

    def spin_client_until(self, predicate, timeout=15.0):
        """Spin the client until ``predicate()`` or the time-out; return ``predicate()``."""
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            self.client_exec.spin_once(timeout_sec=0.01)
        return predicate()

    def send(self, sequence):
        """Publish ('faults', s) and ('wrench', tau) apart in time; return when all are queued."""
        for topic, value in sequence:
            if topic == 'faults':
                self.faults_pub.publish(Float64MultiArray(data=value))
            else:
                self.wrench_pub.publish(wrench(value))
            # Apart in reception time: the order the node must reproduce.
            time.sleep(0.02)
        time.sleep(0.5)   # delivered to the node's queues, which nobody takes yet

    def close(self):
        """Stop both executors and nodes."""
        self.node_exec.shutdown(timeout_sec=0.0)
        self.client_exec.shutdown(timeout_sec=0.0)
        self.client.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def rig_of(monkeypatch):
    """Return a function that starts a Rig (batch_outputs given) in a context of its own."""
    # The node's default publication mode: its latched echo publisher keeps one sample, which
    # Fast DDS's asynchronous mode may replace before sending (replay_bag awaits each echo).
    monkeypatch.setenv('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')
    contexts, rigs = [], []

    def start(batch_outputs=False):
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        contexts.append(context)
        rigs.append(Rig(context, batch_outputs))
        return rigs[-1]
    try:
        yield start
    finally:
        for rig in rigs:
            rig.close()
        for context in contexts:
            context.try_shutdown()


@pytest.mark.parametrize('batch_outputs', [False, True])
def test_queued_wrenches_and_faults_in_reception_order(rig_of, batch_outputs):
    """Fault, two wrenches, fault, two wrenches, all queued: four answers, each in its state.

    With batch_outputs the same messages, but the setpoints of the wrenches before a fault
    message are published just before its echo, the others at the end of the batch.
    """
    # By hand (test_node's HT1 case): with HT1 out, columns b2..b4 of B give u exactly.
    a, b, c = (0.23, 0.04, -0.11), (-0.1, 0.2, 0.15), (0.2, 0.0, 0.0)
    sequence = [('faults', [0.0, 1.0, 1.0, 1.0]), ('wrench', a), ('wrench', b),
                ('faults', [1.0, 1.0, 1.0, 1.0]), ('wrench', c), ('wrench', a)]
    expected = [[0, 14, 54, 24], [0, -70, 20, 10], [20, 20, 20, 20], healthy(a)]
    assert expected[3][0] != 0

    rig = rig_of(batch_outputs)
    node, setpoints, in_force = rig.node, rig.setpoints, rig.in_force
    rig.send(sequence)
    deadline = time.monotonic() + 15.0
    while node.allocations < len(expected) and time.monotonic() < deadline:
        rig.node_exec.spin_once(timeout_sec=0.1)
    assert rig.spin_client_until(lambda: len(setpoints) >= len(expected)
                                 and len(in_force) >= 2)
    rig.client_exec.spin_once(timeout_sec=0.2)
    assert setpoints == expected
    assert in_force == [[0.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    # All four wrenches were queued: one wake-up served them (the executor's take, then
    # the node's own), where rclpy alone wakes once per message.
    assert node.allocations == 4
    assert node.wakeups == 1
    # One by one: each wrench's outputs after its allocation. Batched: after the wrenches
    # before a fault message (just before its echo) and at the end, topic by topic.
    one_by_one = ['allocate', 'setpoints', 'demands', 'achieved']
    together = ['allocate', 'allocate', 'setpoints', 'setpoints', 'demands', 'demands',
                'achieved', 'achieved']
    answers = together if batch_outputs else one_by_one * 2
    # The patterns the next wrenches may meet are built after everything went out.
    assert node.events == ['in_force'] + answers + ['in_force'] + answers + ['prepare']
    # The last wrench's pattern is all free (inside Phi_p): four of its eight neighbours
    # (one thruster saturated) built ahead, beside its own rows.
    state = node._allocator._state
    assert node._allocator._warm[1] == (0, 0, 0, 0)
    saturated = sorted(sum(abs(k) for k in key) for key in state._patterns_in)
    assert saturated == [0, 1, 1, 1, 1]
    assert rig.spin_client_until(lambda: len(rig.demands) >= len(expected))
    assert len(rig.demands) == len(expected)
    # A fault message in a wake-up of its own: in force and echoed, then the idle work,
    # which allocates the last wrench again in the new state: the next one starts warm.
    node.events.clear()
    rig.faults_pub.publish(Float64MultiArray(data=[1.0, 0.5, 1.0, 1.0]))
    deadline = time.monotonic() + 15.0
    while 'prepare' not in node.events and time.monotonic() < deadline:
        rig.node_exec.spin_once(timeout_sec=0.1)
    assert node.events == ['in_force', 'prepare']
    assert node._allocator.fault_bounds.tolist() == [1.0, 0.5, 1.0, 1.0]
    assert node._allocator._warm is not None


@pytest.mark.parametrize('batch_outputs', [False, True])
def test_a_fault_message_delivered_first_takes_the_wrenches_queued_around_it(rig_of,
                                                                             batch_outputs):
    """The executor delivers a fault message: the wrenches queued with it go in that wake-up.

    Wrench, fault, wrench, all queued; the fault message is handed to the node first, as the
    executor does when its subscription alone was ready at the wait (a fault detector that
    publishes in the controller's cycle, just before the wrench). The wrench received before
    it is allocated in the old state, the other in the new; one wake-up, no wrench callback;
    not counted as a fault message alone. Fails if the node leaves the wrenches to wake-ups
    of their own, or applies the fault message before the wrench received first.
    """
    a, b = (0.23, 0.04, -0.11), (-0.1, 0.2, 0.15)
    rig = rig_of(batch_outputs)
    node = rig.node
    rig.send([('wrench', a), ('faults', [0.0, 1.0, 1.0, 1.0]), ('wrench', b)])
    raw, info = node._takers[1]()
    node._on_faults_alone(raw, info)
    assert node.allocations == 2 and node.wakeups == 0
    assert node._stats.fault_messages == 0
    assert rig.spin_client_until(lambda: len(rig.setpoints) >= 2 and rig.in_force)
    rig.client_exec.spin_once(timeout_sec=0.2)
    assert rig.setpoints == [healthy(a), [0, -70, 20, 10]]
    assert rig.in_force == [[0.0, 1.0, 1.0, 1.0]]
    answer = ['allocate', 'setpoints', 'demands', 'achieved']
    assert node.events == answer + ['in_force'] + answer + ['prepare']
    # Alone (nothing queued behind it): timed and counted as such.
    rig.send([('faults', [1.0, 1.0, 1.0, 1.0])])
    raw, info = node._takers[1]()
    node._on_faults_alone(raw, info)
    assert node.allocations == 2 and node._stats.fault_messages == 1
    assert node._takers[0]() is None and node._takers[1]() is None


def test_received_first_without_timestamps_applies_the_fault_at_once():
    """A middleware without reception times gives no order: the fault goes first."""
    first = node_module._received_first
    assert first({'received_timestamp': 5}, {'received_timestamp': 7})
    assert not first({'received_timestamp': 9}, {'received_timestamp': 7})
    assert first({'received_timestamp': 0}, {'received_timestamp': 7})
    assert first({}, {'received_timestamp': 7})
    assert first({'received_timestamp': 5}, {'received_timestamp': 0})
