"""
Publish recorded inputs to the allocator node in lock-step and collect what it answers.

DDS keeps the order of messages on one topic from one publisher, but not across topics: a fault
message published just before a wrench may reach the node after it. So every input waits for its
effect before the next one is sent:

- a fault message is sent, then we wait for the node's echo on ``thruster_faults_in_force``:
  the node republishes the fault state in force after every fault message it has processed,
  accepted or rejected, so no timeout decides anything here.
- a wrench is sent, then we wait for everything it causes: the setpoints message and, while the
  node's ``publish_tuning`` parameter is true, one ``thruster_demands`` and one
  ``wrench_achieved`` message (the node publishes them with every setpoints message while a
  subscriber is matched). All of them are awaited with the same ``timeout``; one that does not
  come is reported, never silently dropped from the wait (that would let it arrive later, as an
  unsolicited message, and make the output depend on timing).

Which wrenches and fault messages the node rejects is decided by the node's own functions
(``node.messages.wrench_to_tau`` with the node's force_scale / torque_scale, and
``node.messages.parse_fault_bounds``), so the replay knows in advance when no setpoints will come.
For a rejected wrench it waits a short grace period (``reject_wait``) to confirm that nothing
comes and records "no output"; a wrench the node accepts that gets no answer within ``timeout``
is reported (the node hung or died).

The node's parameters that matter here (publish_tuning, force_scale, torque_scale,
input_timeout, fault_bounds) are read from its parameter service before the first input, so
the same rules hold for a node replay_bag started and for one already running.

Pipelining (``pipeline_send`` / ``pipeline_collect``): between two barriers, wrenches the node
accepts are sent without waiting, up to ``window`` in flight, on reliable keep-all channels (the
node's wrench_cmd subscription is kept reliable and keep-all by replay_bag, or its keep-last
depth bounds the window). The node answers them in order, one setpoints message (plus one per
tuning topic) each, and DDS keeps each topic's order, so the k-th answer on every awaited
topic belongs to the k-th wrench in flight: matched by count, as the simulator's lock-step
does. Every fault message and every wrench the node rejects is a barrier: all answers are in
before it is sent, and it goes through the plain lock-step (one input, then its effect).
Pipelining needs the watchdog off (no unsolicited output can arrive); an output that matches no
wrench in flight is a ReplayFailure, never attributed by guess. The caller reads ``burst``
accepted wrenches ahead and publishes them back to back (replay.py): what is published, and
in which order, is the same; only the hand-overs to Fast DDS's writer thread are fewer.

Messages that arrive while nothing is awaited (the watchdog's zero setpoints when ``--rate``
paces a gap longer than the node's ``input_timeout``) are returned as *unsolicited*, with the
wall time they arrived.

Receiving: the fast path is a wait set on our own subscriptions whose messages are taken
directly, through rclpy's C extension (the calls rclpy's own ``wait_for_message`` makes; an
executor's ``spin_once`` rebuilds its wait set from every entity on every call and costs more
than the node's whole allocation). Those calls are not rclpy's public API: if they are missing or
their signature changed, the client falls back to the public ``SingleThreadedExecutor.spin_once``
(slower, same results).
"""

from collections import deque
import enum
import importlib
import os
import time
from typing import NamedTuple

from .bagio import FLOAT64_ARRAY, INT16_ARRAY, TYPESTORE, WRENCH
from .compare import accepts_wrench

#: Parameters read from the node before the first input.
NODE_PARAMETERS = ('publish_tuning', 'force_scale', 'torque_scale', 'input_timeout',
                   'fault_bounds')


#: Wrenches in flight at most while pipelining (further bounded by the node's queue depth).
#: Both processes then work in long stretches, each DDS wake-up serving many samples: with
#: bursts of 128, 1024 replayed about 20 % faster than 256 on two cores; 2048 and 4096 were
#: slower again (docs/bag_replay.md, round 4).
PIPELINE_WINDOW = 1024

#: Wrenches the replay reads and decodes before it publishes them back to back (at most half
#: the window). Publishes interleaved with Python work hand Fast DDS's asynchronous writer
#: thread one sample per wake-up, and it contends with the publishing thread for the writer's
#: lock each time; a burst is handed over and sent together. 128: measured (16-64 between
#: one and 128; docs/bag_replay.md, round 4).
PIPELINE_BURST = 128


class ReplayFailure(Exception):
    """The node did not do what lock-step needs (did not start, died, or did not answer)."""


class Outcome(enum.Enum):
    """What one input did to the node."""

    ANSWERED = 'answered'            # a wrench: its setpoints (and tuning messages) came
    REJECTED = 'rejected'            # a wrench the node rejects: no output, as expected
    APPLIED = 'applied'              # a fault message: echoed, now in force
    FAULTS_REJECTED = 'faults_rejected'  # a fault message the node rejects: state unchanged


class Answer(NamedTuple):
    """The result of one input: its outcome, what came unasked before it, what it caused."""

    outcome: Outcome
    unsolicited: list   # [(topic, raw, wall time)] that arrived while nothing was awaited
    messages: list      # [(topic, raw, wall time)] the input caused


def _ros_type(name):
    """Import an rclpy message class from 'pkg/msg/Name'."""
    pkg, kind, cls = name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), cls)


def _decode_array(raw, msgtype):
    return tuple(TYPESTORE.deserialize_cdr(raw, msgtype).data.tolist())


def private_wait_set_api():
    """Return rclpy's C extension if it offers the wait-set calls of the fast path, else None."""
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    except ImportError:
        return None
    wait_set = getattr(impl, 'WaitSet', None)
    if wait_set is None or not all(
            hasattr(wait_set, name) for name in ('clear_entities', 'add_subscription', 'wait',
                                                 'get_ready_entities')):
        return None
    return impl


class _WaitSetPoller:
    """The fast path: one wait set on the client's subscriptions, messages taken directly."""

    def __init__(self, impl, context, subscriptions):
        self.subscriptions = list(subscriptions)
        for sub in self.subscriptions:
            if not hasattr(sub.handle, 'take_message'):
                raise AttributeError('Subscription handle has no take_message')
        self.wait_set = impl.WaitSet(len(self.subscriptions), 0, 0, 0, 0, 0, context.handle)

    def poll(self, timeout):
        """Wait up to ``timeout`` s; return [(subscription, raw)] of every message available."""
        ws = self.wait_set
        ws.clear_entities()
        for sub in self.subscriptions:
            ws.add_subscription(sub.handle)
        ws.wait(max(0, int(timeout * 1e9)))
        ready = ws.get_ready_entities('subscription')
        taken = []
        for sub in self.subscriptions:
            if sub.handle.pointer in ready:
                while True:
                    info = sub.handle.take_message(sub.msg_type, True)
                    if info is None:
                        break
                    taken.append((sub, info[0]))
        return taken


class LockstepClient:
    """One rclpy participant that talks to the allocator node (in its own rclpy context)."""

    def __init__(self, topics, tuning_topics=None, timeout=10.0, reject_wait=0.3,
                 node_alive=None, node_name='/hybrid_allocator', fast_path=True,
                 domain_id=None, node_problem=None, window=PIPELINE_WINDOW):
        """
        Create publishers and subscriptions.

        ``topics``: dict with absolute names for 'wrench', 'faults', 'setpoints', 'in_force'.
        ``tuning_topics``: {absolute name: message type} of the tuning topics, recorded and
        awaited with every setpoints message while the node's publish_tuning is true.
        ``node_alive``: callable returning False once the node process has exited;
        ``node_problem``: callable returning None, or why the node cannot answer (it exited,
        it is stopped), checked while waiting. ``domain_id``: the DDS domain of this client's
        participant (passed to rclpy.init; None: $ROS_DOMAIN_ID). ``window``: wrenches in
        flight at most while pipelining: no more than the node's wrench_cmd queue holds (DDS
        discovery does not carry history and depth, so the caller states it: keep-all for a
        node replay_bag started, the node's default depth for a running one). ``burst``
        (set here, PIPELINE_BURST at most, half the window at most): how many accepted
        wrenches the caller may read ahead and publish back to back.
        ``node_name``: the node's fully qualified name, for its parameter service (the name
        found on the graph is used when known). ``fast_path``: False forces the public-API
        receive path.
        """
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.topics = dict(topics)
        self.tuning_topics = dict(tuning_topics or {})
        self.timeout = float(timeout)
        self.reject_wait = float(reject_wait)
        alive = node_alive or (lambda: True)
        self.node_problem = node_problem or (
            lambda: None if alive() else 'the allocator node exited')
        self.window = max(1, int(window))
        self.burst = max(1, min(PIPELINE_BURST, self.window // 2))
        self.node_name = node_name
        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(f'replay_bag_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)
        # Keep-all: a pipelined window of answers must never be collapsed on our side.
        self.qos_stream = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_ALL,
                                     reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.VOLATILE)
        self.qos_latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                      reliability=ReliabilityPolicy.RELIABLE,
                                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
        # Deeper than the node's latch (depth 1) so that no echo is collapsed on our side.
        self.qos_in_force = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                                       reliability=ReliabilityPolicy.RELIABLE,
                                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.wrench_pub = self.node.create_publisher(
            _ros_type(WRENCH), self.topics['wrench'], self.qos_stream)
        self.faults_pub = self.node.create_publisher(
            _ros_type(FLOAT64_ARRAY), self.topics['faults'], self.qos_latched)
        self.inbox = []          # (topic, raw bytes, wall time) in arrival order
        self.in_force = None     # latest fault state in force (tuple) seen
        self.in_force_raw = None
        self.initial_in_force = None
        self.parameters = None   # NODE_PARAMETERS of the node, read in wait_ready()
        self.node_wrench_reliable = None
        self.tuning = {}         # topic -> msgtype awaited with every setpoints message
        self.n = None
        self._callbacks = {}
        self._topic_of = {}      # subscription -> topic
        self._flight = deque()   # labels of the pipelined wrenches awaiting their answers
        self._queues = {}        # awaited topic -> deque of (topic, raw, wall), pipelining
        # The volatile subscriptions first, the latched one last: Fast DDS announces a
        # participant's readers in creation order on one reliable discovery channel, so when
        # the latched fault state arrives (the node has matched that reader), the node has
        # matched the others too, and its tuning publishers count us as a subscriber.
        self._tuning_subs = [self._subscribe(t, m, self.qos_stream)
                             for t, m in self.tuning_topics.items()]
        self._setpoints_sub = self._subscribe(self.topics['setpoints'], INT16_ARRAY,
                                              self.qos_stream)
        self._in_force_sub = self._subscribe(self.topics['in_force'], FLOAT64_ARRAY,
                                             self.qos_in_force)
        self._subs = self._tuning_subs + [self._setpoints_sub, self._in_force_sub]
        # Parameter service calls always, and receiving when the fast path is unavailable.
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._fast = None
        self.receive_api = 'executor'
        impl = private_wait_set_api() if fast_path else None
        if impl is not None:
            try:
                self._fast = _WaitSetPoller(impl, self.context, self._subs)
                self.receive_api = 'wait_set'
            except (AttributeError, TypeError):
                self._fast = None

    def _subscribe(self, topic, msgtype, qos):
        def callback(raw, topic=topic):
            self.inbox.append((topic, raw, time.monotonic()))
            if topic == self.topics['in_force']:
                self._note_in_force(raw)
        sub = self.node.create_subscription(_ros_type(msgtype), topic, callback, qos, raw=True)
        self._callbacks[sub] = callback
        self._topic_of[sub] = topic
        return sub

    def _note_in_force(self, raw):
        self.in_force = _decode_array(raw, FLOAT64_ARRAY)
        self.in_force_raw = raw

    def _poll(self, timeout):
        """Wait up to ``timeout`` s for messages; take every message available."""
        if self._fast is not None:
            try:
                taken = self._fast.poll(timeout)
            except (AttributeError, TypeError):
                # rclpy's internals changed under us: the public API from now on (nothing
                # was taken, so nothing is lost).
                self._fast = None
                self.receive_api = 'executor'
            else:
                if taken:
                    # One arrival time per poll: everything taken had come by then.
                    now = time.monotonic()
                    topic_of = self._topic_of
                    self.inbox.extend([(topic_of[sub], raw, now) for sub, raw in taken])
                    in_force = [raw for sub, raw in taken if sub is self._in_force_sub]
                    if in_force:
                        self._note_in_force(in_force[-1])
                return
        self._executor.spin_once(timeout_sec=timeout)

    def _spin_until(self, condition, timeout):
        deadline = time.monotonic() + timeout
        while not condition():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._poll(min(remaining, 0.05))
        return True

    def wait_ready(self, expected_node='hybrid_allocator'):
        """Wait until the node's endpoints and ours have matched; raise ReplayFailure if not."""
        def matched():
            problem = self.node_problem()
            if problem:
                raise ReplayFailure(f'{problem} during start-up')
            return (self.wrench_pub.get_subscription_count() > 0
                    and self.faults_pub.get_subscription_count() > 0
                    and all(s.get_publisher_count() > 0 for s in self._subs))
        if not self._spin_until(matched, self.timeout):
            raise ReplayFailure(
                f'no allocator node answered on {self.topics["wrench"]} / '
                f'{self.topics["setpoints"]} within {self.timeout:g} s '
                '(is it running, in this ROS_DOMAIN_ID, with these topic names?)')
        # Node names reach the graph a little after the endpoints (ros_discovery_info).
        unknown = '_NODE_NAME_UNKNOWN_'

        def publishers_named():
            found = self.node.get_publishers_info_by_topic(self.topics['setpoints'])
            return found if all(p.node_name != unknown for p in found) else None
        self._spin_until(lambda: publishers_named() is not None, min(self.timeout, 3.0))
        publishers = self.node.get_publishers_info_by_topic(self.topics['setpoints'])
        if len(publishers) != 1:
            names = sorted(f'{p.node_namespace.rstrip("/")}/{p.node_name}' for p in publishers)
            raise ReplayFailure(f'{len(publishers)} publishers on {self.topics["setpoints"]} '
                                f'({names}); lock-step needs exactly one: use a private '
                                'ROS_DOMAIN_ID (--domain-id)')
        if expected_node and publishers[0].node_name not in (expected_node, unknown):
            raise ReplayFailure(f'{self.topics["setpoints"]} is published by node '
                                f'{publishers[0].node_name!r}, not {expected_node!r}')
        if publishers[0].node_name != unknown:
            self.node_name = (publishers[0].node_namespace.rstrip('/') + '/'
                              + publishers[0].node_name)
        # The latched fault state arrives on match; it also tells the thruster count.
        if not self._spin_until(lambda: self.in_force is not None, self.timeout):
            raise ReplayFailure(f'no latched fault state on {self.topics["in_force"]} within '
                                f'{self.timeout:g} s')
        self.n = len(self.in_force)
        self.initial_in_force = self.in_force
        self.parameters = self._get_parameters()
        self.tuning = dict(self.tuning_topics) if self.parameters['publish_tuning'] else {}
        from rclpy.qos import ReliabilityPolicy
        subscriptions = self.node.get_subscriptions_info_by_topic(self.topics['wrench'])
        if subscriptions:
            self.node_wrench_reliable = all(
                s.qos_profile.reliability == ReliabilityPolicy.RELIABLE for s in subscriptions)
        self.inbox.clear()

    def _get_parameters(self):
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        service = f'{self.node_name}/get_parameters'
        client = self.node.create_client(GetParameters, service)
        try:
            if not client.wait_for_service(timeout_sec=self.timeout):
                raise ReplayFailure(f'no parameter service {service} within {self.timeout:g} s')
            future = client.call_async(GetParameters.Request(names=list(NODE_PARAMETERS)))
            self._executor.spin_until_future_complete(future, timeout_sec=self.timeout)
            if not future.done() or future.result() is None:
                raise ReplayFailure(f'{service} did not answer within {self.timeout:g} s')
            values = [parameter_value_to_python(v) for v in future.result().values]
        finally:
            self.node.destroy_client(client)
        if len(values) != len(NODE_PARAMETERS) or any(v is None for v in values):
            raise ReplayFailure(f'{self.node_name} does not declare {list(NODE_PARAMETERS)}: '
                                'not a hybrid_allocator node?')
        params = dict(zip(NODE_PARAMETERS, values))
        params['fault_bounds'] = [float(v) for v in params['fault_bounds']]
        return params

    def accepts_wrench(self, msg):
        """Return True if the node allocates this Wrench (compare.accepts_wrench, its scales)."""
        p = self.parameters or {}
        return accepts_wrench(msg, p.get('force_scale', 1.0), p.get('torque_scale', 1.0))

    @property
    def can_pipeline(self):
        """Return True when pipelining is safe: watchdog off, reliable wrench subscription."""
        p = self.parameters or {}
        return p.get('input_timeout', 1.0) == 0.0 and self.node_wrench_reliable is True

    def _check_node(self):
        problem = self.node_problem()
        if problem:
            raise ReplayFailure(problem)

    def accepts_faults(self, msg):
        """Return True if the node accepts this fault message (compare.accepts_faults)."""
        from .compare import accepts_faults
        return accepts_faults(msg, self.n)

    def drain(self):
        """Take whatever has arrived without being awaited (non-blocking)."""
        self._poll(0.0)
        return self._take_inbox()

    def _unasked(self):
        """
        Drain before an input; with the watchdog off nothing may have come unasked.

        Only the watchdog publishes unasked (its zero setpoints, when input_timeout > 0); with
        it off, such a message comes from another participant in this domain (its wrenches
        reach the node too), and the run is not the bag's: ReplayFailure.
        """
        unsolicited = self.drain()
        if unsolicited and (self.parameters or {}).get('input_timeout', 1.0) == 0.0:
            topics = sorted({m[0] for m in unsolicited})
            raise ReplayFailure(f'{len(unsolicited)} message(s) on {topics} that no input '
                                'caused, with the watchdog off: another participant in this '
                                'DDS domain talks to the node')
        return unsolicited

    def check_private(self):
        """
        Raise ReplayFailure if another participant publishes on the node's topics.

        Checked from the DDS graph (no spinning) at each barrier and at the end: foreign
        wrenches or fault messages would change what the node answers, and a second
        setpoints publisher would be recorded as the node's.
        """
        for key, expected in (('wrench', 1), ('faults', 1), ('setpoints', 1)):
            topic = self.topics[key]
            found = self.node.count_publishers(topic)
            if found > expected:
                raise ReplayFailure(f'{found} publishers on {topic} (expected {expected}): '
                                    'another participant in this DDS domain; use a private '
                                    'domain (--domain-id)')

    def idle(self, seconds):
        """Receive for ``seconds`` (pacing); returns the unsolicited messages that arrived."""
        deadline = time.monotonic() + seconds
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self._poll(min(remaining, 0.05))
        return self._take_inbox()

    def send_fault(self, raw, msg, label='a fault message'):
        """
        Publish a fault message and wait for the node's echo on thruster_faults_in_force.

        The node republishes the fault state in force for every fault message it processes,
        accepted or rejected, so the echo marks the point where the message is in force.
        Returns an Answer: APPLIED or FAULTS_REJECTED (the node rejects the message, so the
        state is unchanged); its messages are the in-force echoes. No echo within ``timeout``:
        ReplayFailure naming ``label``.
        """
        self._barrier()
        self.check_private()
        unsolicited = self._unasked()
        in_force_topic = self.topics['in_force']
        valid = self.accepts_faults(msg)
        self.faults_pub.publish(raw)

        def echoed():
            self._check_node()
            return any(m[0] == in_force_topic for m in self.inbox)
        if not self._spin_until(echoed, self.timeout):
            raise ReplayFailure(
                f'waited {self.timeout:g} s for the echo on {in_force_topic} of {label} '
                f'{list(msg.data)}: none came (fault state in force: {self.in_force})')
        return Answer(Outcome.APPLIED if valid else Outcome.FAULTS_REJECTED, unsolicited,
                      self._take_inbox())

    def _take_inbox(self):
        out, self.inbox = self.inbox, []
        return out

    def send_wrench(self, raw, msg, label='a wrench'):
        """
        Publish a wrench and wait for everything it causes.

        Returns an Answer: ANSWERED, or REJECTED (no output within ``reject_wait``, as expected
        for a wrench the node rejects; a rejected wrench that is answered anyway is ANSWERED,
        and the caller warns). Its messages are [(topic, raw, wall)] of the setpoints and
        tuning messages. An accepted wrench whose setpoints or tuning messages do not all come
        within ``timeout``, or a node that exits or stops meanwhile: ReplayFailure naming
        ``label`` and what was awaited.
        """
        self._barrier()
        unsolicited = self._unasked()
        self.wrench_pub.publish(raw)
        setpoints = self.topics['setpoints']
        if not self.accepts_wrench(msg):
            answers = self.idle(self.reject_wait)
            return Answer(Outcome.ANSWERED if any(m[0] == setpoints for m in answers)
                          else Outcome.REJECTED, unsolicited, answers)
        waited = self._waited()

        def complete():
            self._check_node()
            got = {m[0] for m in self.inbox}
            return all(t in got for t in waited)
        if not self._spin_until(complete, self.timeout):
            got = {m[0] for m in self.inbox}
            raise ReplayFailure(
                f'waited {self.timeout:g} s for {", ".join(t for t in waited if t not in got)} '
                f'of {label}: none came (the node is alive but silent: stopped or hung?)')
        return Answer(Outcome.ANSWERED, unsolicited, self._take_inbox())

    def _waited(self):
        return [self.topics['setpoints']] + list(self.tuning)

    # Pipelining -------------------------------------------------------------------------

    def pipeline_send(self, raw, label):
        """
        Publish a wrench the node accepts without waiting for its answers.

        When ``window`` wrenches are in flight it first collects answers (returned like
        ``pipeline_collect``) until half the window is free: one wait then serves many
        answers, where a wait per wrench would cost as much as the node's whole allocation.
        ``label`` names the wrench in a failure (its str(), built only then).
        """
        done = []
        if not self._flight:
            stray = self.drain()
            if stray:
                raise ReplayFailure(f'{len(stray)} output(s) on {sorted({m[0] for m in stray})} '
                                    f'that no input caused, before {label}')
            self._queues = {t: deque() for t in self._waited()}
        if len(self._flight) >= self.window:
            while len(self._flight) > self.window // 2:
                done += self.pipeline_collect(block=True)
        self.wrench_pub.publish(raw)
        self._flight.append(label)
        return done

    def pipeline_collect(self, block=False):
        """
        Return the message lists of the wrenches in flight whose answers are complete, in order.

        ``block``: wait until at least one is (ReplayFailure after ``timeout`` without one,
        naming the wrench and the topics it waits for).
        """
        if not self._flight:
            return []
        self._poll(0.0)
        done = self._route()
        deadline = time.monotonic() + self.timeout
        while block and not done:
            self._check_node()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                missing = [t for t, q in self._queues.items() if not q]
                raise ReplayFailure(
                    f'waited {self.timeout:g} s for {", ".join(missing)} of {self._flight[0]} '
                    f'({len(self._flight)} wrenches in flight): none came (the node is alive '
                    'but silent: stopped or hung? Or it skipped a wrench in flight, which '
                    '--no-pipeline names exactly)')
            self._poll(min(remaining, 0.05))
            done = self._route()
        return done

    def pipeline_flush(self):
        """Wait for the answers of every wrench in flight; return their message lists."""
        done = []
        if self._flight:
            self.check_private()
        while self._flight:
            done += self.pipeline_collect(block=True)
        return done

    def _route(self):
        """Match what arrived to the wrenches in flight, by count per topic."""
        for message in self._take_inbox():
            queue = self._queues.get(message[0])
            if queue is None:
                raise ReplayFailure(f'a message on {message[0]} while {len(self._flight)} '
                                    'wrenches were in flight: no wrench causes one')
            queue.append(message)
        done = []
        queues = list(self._queues.values())
        while self._flight and all(queues):
            self._flight.popleft()
            done.append([q.popleft() for q in queues])
        if not self._flight and any(queues):
            extra = {t: len(q) for t, q in self._queues.items() if q}
            raise ReplayFailure(f'more outputs than wrenches sent: {extra} left over after '
                                'the last answer (another publisher on these topics?)')
        return done

    def _barrier(self):
        if self._flight:
            raise ReplayFailure('internal: a plain lock-step input sent while '
                                f'{len(self._flight)} pipelined wrenches are in flight')

    def close(self):
        """Destroy the participant."""
        try:
            self._executor.shutdown(timeout_sec=0.0)
            self.node.destroy_node()
        finally:
            if self.context.ok():
                self._rclpy.shutdown(context=self.context)
