"""Queued wrenches are allocated in one executor wake-up, fault messages where they were received.

An in-process node that is not spun while a sequence of wrench and fault messages reaches its
subscriptions; then its executor is woken and must answer every wrench, one setpoints message
each, each with the fault state in force at its reception. The expected setpoints are worked
by hand (the paper's X thrusters) and from numpy's pseudoinverse, not from the core.
"""

import math
import time
import types

from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import DEFAULT_B
from hybrid_allocator_ros.node import allocator_node as node_module
from hybrid_allocator_ros.node import messages as ros_messages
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
    assert node.allocations == 2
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


class Queues:
    """Two queues in reception order that stand in for the subscriptions' takes (no DDS)."""

    def __init__(self, kinds):
        """Queue ``kinds`` (0 wrench, 1 fault message) received in this order, 1 ms apart."""
        self.queues = ([], [])
        rng = np.random.default_rng(7)
        for t, kind in enumerate(kinds, 1):
            raw = (ros_messages.wrench_cdr(*rng.uniform(-0.2, 0.2, 2), 0.0, 0.0, 0.0,
                                           rng.uniform(-0.2, 0.2)) if kind == 0 else
                   ros_messages.thruster_array_cdr(rng.uniform(0.3, 1.0, 4).tolist()))
            self.queues[kind].append((raw, {'received_timestamp': t * 1_000_000}))
        self.takers = tuple(self._taker(q) for q in self.queues)

    @staticmethod
    def _taker(queue):
        return lambda: queue.pop(0) if queue else None

    def left(self):
        """Return how many messages are still queued."""
        return len(self.queues[0]) + len(self.queues[1])


@pytest.mark.parametrize('kinds, first', [([1] * 200, 1), ([0, 1] * 100, 0), ([1, 0] * 100, 1),
                                          ([0] * 150 + [1], 0)])
def test_one_callback_handles_at_most_drain_max_more_messages(rig_of, kinds, first):
    """A backlog of fault messages, or of both kinds: DRAIN_MAX more per callback, in order.

    What is left (in the queues, or taken before its place was settled) waits for the next
    wake-up, which the node's guard condition brings with nothing else queued; timers and
    parameter requests go between. Every message is handled once, in reception order. Fails if
    only wrenches count against DRAIN_MAX (a fault backlog drained whole in one wake-up), or
    if a message taken to settle another's place is handled at once (an interleaved backlog,
    or a fault message behind 150 wrenches, drained whole).
    """
    rig = rig_of()
    node = rig.node
    queues = Queues(kinds)
    order = []
    stamp = {raw: info['received_timestamp'] for q in queues.queues for raw, info in q}
    on_faults, on_wrench = node._on_faults, node._on_wrench_raw

    def logged(handle):
        def handled(raw):
            order.append(stamp[raw])
            return handle(raw)
        return handled
    saved, node._takers = node._takers, queues.takers
    node._on_faults, node._on_wrench_raw = logged(on_faults), logged(on_wrench)
    try:
        raw, info = queues.queues[first].pop(0)
        (node._on_faults_alone if first else node._on_wrench_queued)(raw, info)
        assert len(order) == node_module.DRAIN_MAX + 1
        assert queues.left() + len(node._left[0]) + len(node._left[1]) == len(kinds) - len(order)
        # The next wake-ups take the rest, DRAIN_MAX + 1 at a time: the guard condition's,
        # with nothing else queued, where a message was left taken; else the executor's take
        # (a wrench first, as rclpy's wait set lists the subscriptions).
        wakeups, resumed = 1, 0
        deadline = time.monotonic() + 15.0
        while len(order) < len(kinds) and time.monotonic() < deadline:
            before = len(order)
            if node._left[0] or node._left[1]:
                rig.node_exec.spin_once(timeout_sec=0.5)
                resumed += len(order) > before
            else:
                k = 0 if queues.queues[0] else 1
                raw, info = queues.queues[k].pop(0)
                (node._on_faults_alone if k else node._on_wrench_queued)(raw, info)
            assert 0 < len(order) - before <= node_module.DRAIN_MAX + 1
            wakeups += 1
        assert order == sorted(stamp.values())
        assert wakeups == -(-len(kinds) // (node_module.DRAIN_MAX + 1))
        assert not (node._left[0] or node._left[1])
        # Where both kinds are queued a stop leaves a message taken (its place unsettled):
        # the guard condition's wake-ups; fault messages alone leave none.
        assert (resumed > 0) == (len(set(kinds)) == 2)
    finally:
        node._takers = saved
        node._on_faults, node._on_wrench_raw = on_faults, on_wrench


def test_fault_messages_that_came_alone_are_counted_each(rig_of):
    """Three fault messages queued, no wrench: one wake-up applies them, diagnostics count 3."""
    node = rig_of().node
    queues = Queues([1, 1, 1])
    saved, node._takers = node._takers, queues.takers
    try:
        raw, info = queues.queues[1].pop(0)
        node._on_faults_alone(raw, info)
        assert queues.left() == 0
        assert node._stats.fault_messages == 3
        assert node._stats.fault_message_seconds_max <= node._stats.fault_message_seconds_total
    finally:
        node._takers = saved


class ModelNode(node_module.HybridAllocatorNode):
    """The node's drain with the middleware simulated (no rclpy): queues on a clock.

    Every take and every message handled moves the clock on by a random step; the messages
    scheduled up to the clock arrive then (reception time = scheduled time). Outputs are held
    as with batch_outputs. Not initialised as a Node: only what _drain touches is set.
    """

    def __init__(self, schedule, rng):  # noqa: D107 - see the class
        self.schedule, self.rng = list(schedule), rng
        self.queues, self.clock = ([], []), 0
        self.handled, self.events, self.per_callback = [], [], []
        self.resume_pending = False
        self._listener_cache = self._held_outputs = None
        self._takers = (lambda: self._sim_take(0), lambda: self._sim_take(1))
        self._allocator, self._batch_outputs = object(), True
        self._left = ([], [])
        self._resume = types.SimpleNamespace(
            trigger=lambda: setattr(self, 'resume_pending', True))
        self._stats = types.SimpleNamespace(record_fault_message=lambda seconds, count: None)

    def tick(self, dt):
        self.clock += dt
        while self.schedule and self.schedule[0][0] <= self.clock:
            t, kind = self.schedule.pop(0)
            self.queues[kind].append(((kind, t), {'received_timestamp': t}))

    def _sim_take(self, which):
        self.tick(self.rng.choice([0, 1, 2]))
        queue = self.queues[which]
        return queue.pop(0) if queue else None

    def _on_wrench_raw(self, raw):
        self.handled.append(raw)
        self._held_outputs.setdefault('setpoints', []).append(raw)
        self.tick(self.rng.choice([0, 1, 3]))

    def _on_faults(self, raw):
        self.handled.append(raw)
        self.events.append(raw)
        self.tick(self.rng.choice([0, 1, 3]))

    def _release_outputs(self):
        for raw in self._held_outputs.pop('setpoints', []):
            self.events.append(raw)

    def _prepare_ahead(self):
        pass

    def run(self):
        """Wake up as an executor would until everything is handled (see the test)."""
        while self.schedule or self.queues[0] or self.queues[1] or self.resume_pending:
            ready = [k for k in (0, 1) if self.queues[k]] + [2] * self.resume_pending
            if not ready:
                self.tick(1)
                continue
            k = self.rng.choice(ready)
            before = len(self.handled)
            if k == 2:
                self.resume_pending = False
                self._on_resume()
            else:
                raw, info = self.queues[k].pop(0)
                (self._on_faults_alone if k else self._on_wrench_queued)(raw, info)
            self.per_callback.append(len(self.handled) - before)


def test_the_drain_handles_every_message_once_in_reception_order_whatever_the_timing():
    """Random schedules of both kinds, arrivals between takes, the executor picking any ready.

    Reference: the reception times. Every message handled once and in that order, each
    wrench's setpoints out before the echo of any later fault message, no callback beyond
    DRAIN_MAX + 1 messages, nothing left at the end. (The model is the review's of session 11.)
    """
    import random
    worst = 0
    for seed in range(300):
        rng = random.Random(seed)
        n = rng.randint(0, 300)
        times = sorted(rng.sample(range(1, rng.choice([n + 2, 4 * n + 2, 4000])), n))
        node = ModelNode([(t, rng.randint(0, 1)) for t in times], rng)
        node.run()
        assert [m[1] for m in node.handled] == times, seed
        assert [m[1] for m in node.events] == times, seed
        assert not (node._left[0] or node._left[1])
        worst = max([worst] + node.per_callback)
        assert worst <= node_module.DRAIN_MAX + 1, seed
    # Some schedules queue more than one callback may take.
    assert worst == node_module.DRAIN_MAX + 1


def test_received_first_without_timestamps_applies_the_fault_at_once():
    """A middleware without reception times gives no order: the fault goes first."""
    first = node_module._received_first
    assert first({'received_timestamp': 5}, {'received_timestamp': 7})
    assert not first({'received_timestamp': 9}, {'received_timestamp': 7})
    assert first({'received_timestamp': 0}, {'received_timestamp': 7})
    assert first({}, {'received_timestamp': 7})
    assert first({'received_timestamp': 5}, {'received_timestamp': 0})
