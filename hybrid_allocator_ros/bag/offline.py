"""
What the node should answer to a bag, computed with the allocation core alone (no DDS).

This is the independent check on the goldens: a golden setpoints bag is not just "whatever the
node said" if the same wrench and fault sequence, run through ``HybridAllocator.allocate()`` in
process, gives the same setpoints. The node's rules are not re-implemented here: the same
functions the node calls are called on the same inputs (rosbags messages have the rclpy
messages' field names, which is all those functions read):

- parameters: the node's defaults overridden by the parameter file, read by
  ``node.parameters.values_from_files`` as the node reads its ``--params-file`` (``/**`` keys,
  nested maps, coercion), then ``node.parameters.build`` (allocator and settings);
- a fault message: ``node.messages.parse_fault_bounds`` (rejected: state unchanged), then
  ``node.parameters.fault_bounds_in_force``;
- a wrench: ``node.messages.wrench_to_tau`` with the node's force_scale / torque_scale /
  body_frame (rejected: no output), then ``allocate``; the setpoints go out in the driver's
  order, ``Settings.to_output`` (output.order), as the node sends them;
- the watchdog is off (as in a lock-step replay without ``--rate``).

``OfflineClient`` puts that mapping behind the lock-step client's interface, for
``replay_bag --offline``: its answers are the CDR bytes the node publishes, built by the
node's own encoders (``node.messages.OutputMessages``, ``thruster_array_cdr``), so an
offline output bag is the lock-step one byte for byte on one machine (a test compares
them). It exercises neither the node process nor DDS, and replay_bag says so in its output.
"""

import time

from . import bagio
from .bagio import FLOAT64_ARRAY, WRENCH
from .lockstep import Answer, Outcome, ReplayFailure


def load_parameters(params_file=None):
    """Return the node's full parameter set: defaults, overridden by ``params_file``.

    Read exactly as the node reads its ``--params-file``: ``node.parameters.values_from_files``
    (``/**`` and node-name sections, nested maps flattened to dotted names, values coerced).
    """
    from ..node.parameters import values_from_files
    return values_from_files(*([params_file] if params_file else []))


class OfflineNode:
    """The node's input-to-output mapping, in process."""

    def __init__(self, params_file=None):
        from ..node.parameters import build
        self.values = load_parameters(params_file)
        self.allocator, self.settings = build(self.values)
        self.n = self.allocator.n

    def faults(self, msg):
        """Apply a Float64MultiArray fault message; return the fault state in force afterwards."""
        self.apply_faults(msg)
        return self.allocator.fault_bounds

    def apply_faults(self, msg):
        """Apply a fault message as the node's _on_faults does; return True if accepted.

        Rejected (state unchanged): a malformed message, or a state the core refuses.
        """
        from ..node.messages import parse_fault_bounds
        from ..node.parameters import fault_bounds_in_force
        try:
            bounds = parse_fault_bounds(msg, self.n)
            self.allocator.set_fault_bounds(fault_bounds_in_force(self.values, bounds))
        except ValueError:
            return False
        return True

    def setpoints(self, result):
        """Return the setpoints of ``result`` as the node publishes them (output.order)."""
        return self.settings.to_output(list(result.setpoints_list))

    def wrench(self, msg):
        """Allocate a Wrench message; return the AllocationResult, None if the node rejects it.

        The result is in allocation order (thrusters.names): :meth:`setpoints` puts it in the
        driver's order.
        """
        from ..node.messages import wrench_to_tau
        try:
            tau = wrench_to_tau(msg, self.settings.force_scale, self.settings.torque_scale,
                                self.settings.body_frame)
            return self.allocator.allocate(tau)
        except ValueError:
            return None


def expected(input_bag, params_file=None, wrench_topic='/wrench_cmd',
             faults_topic='/thruster_faults'):
    """
    Yield (index, time_ns, tau, result or None) for every wrench of ``input_bag``.

    Streams the bag; the topic names are the bag's own. ``result`` is in allocation order;
    the node publishes its setpoints in output.order (:meth:`OfflineNode.setpoints`).
    """
    from .reader import open_input_bag
    node = OfflineNode(params_file)
    with open_input_bag(input_bag) as bag:
        names = [t for t in (wrench_topic, faults_topic) if t in bag.topics]
        index = -1
        for topic, timestamp, raw in bag.messages(names):
            if topic == wrench_topic:
                index += 1
                msg = bagio.deserialize(raw, WRENCH)
                yield index, timestamp, bagio.wrench_tau(msg), node.wrench(msg)
            else:
                node.faults(bagio.deserialize(raw, FLOAT64_ARRAY))


class OfflineClient:
    """The lock-step client's interface (see lockstep.LockstepClient) over an OfflineNode."""

    receive_api = 'offline'
    can_pipeline = False
    node_wrench_reliable = True

    def __init__(self, topics, tuning_topics, params_file=None):
        from ..node.messages import OutputMessages, thruster_array_cdr
        self.topics = dict(topics)
        self.node = OfflineNode(params_file)
        self.n = self.node.n
        settings = self.node.settings
        self.parameters = {name: self.node.values[name] for name in
                           ('publish_tuning', 'force_scale', 'torque_scale', 'input_timeout',
                            'fault_bounds')}
        # replay_bag subscribes the tuning topics, so the node publishes them when asked to.
        self.tuning = dict(tuning_topics) if settings.publish_tuning else {}
        self._array = thruster_array_cdr
        self._out = OutputMessages(self.n)
        self.in_force = tuple(self.node.allocator.fault_bounds.tolist())
        self.initial_in_force = self.in_force
        self.in_force_raw = self._in_force_raw()

    def _in_force_raw(self):
        return self._array(self.node.allocator.fault_bounds.tolist())

    def wait_ready(self):
        """Nothing to wait for: the mapping is in process."""

    def accepts_wrench(self, msg):
        """Return True if the node allocates this Wrench (compare.accepts_wrench)."""
        from .compare import accepts_wrench
        s = self.node.settings
        return accepts_wrench(msg, s.force_scale, s.torque_scale)

    def accepts_faults(self, msg):
        """Return True if the node accepts this fault message (compare.accepts_faults)."""
        from .compare import accepts_faults
        return accepts_faults(msg, self.n)

    def idle(self, seconds):
        """Nothing comes unasked offline (no watchdog)."""
        return []

    def drain(self):
        """Nothing comes unasked offline."""
        return []

    def pipeline_collect(self, block=False):
        """Never pipelined: nothing in flight."""
        return []

    pipeline_flush = pipeline_collect

    def send_wrench(self, raw, msg, label='a wrench'):
        """Allocate as the node's _on_wrench does; return the Answer it would give."""
        from ..node.messages import output_problem
        result = self.node.wrench(msg)
        if result is None:
            return Answer(Outcome.REJECTED, [], [])
        s = self.node.settings
        setpoints, u = list(result.setpoints_list), list(result.u_list)
        achieved = result.tau_achieved.tolist() if self.tuning else None
        problem = output_problem(setpoints, u, self.n, s.full_scale, achieved)
        if problem is not None:
            # The node logs an internal error and publishes nothing: a lock-step replay
            # would wait for setpoints in vain.
            raise ReplayFailure(f'the allocator returned {problem} for {label}: the node '
                                'publishes nothing')
        setpoints = s.to_output(setpoints)
        now = time.monotonic()
        if self.tuning:
            sp, dm, ac = self._out.fill(setpoints, u, achieved, s.force_scale, s.torque_scale,
                                        s.body_frame)
            messages = [(self.topics['setpoints'], sp, now)]
            messages += [(topic, ac if msgtype == WRENCH else dm, now)
                         for topic, msgtype in self.tuning.items()]
        else:
            messages = [(self.topics['setpoints'], self._out.fill(setpoints)[0], now)]
        return Answer(Outcome.ANSWERED, [], messages)

    def send_fault(self, raw, msg, label='a fault message'):
        """Apply a fault message as the node's _on_faults does; the node echoes the state."""
        # Labelled as the lock-step client labels it (LockstepClient.accepts_faults: the
        # message's form only); a state the core refuses leaves the echoed state unchanged.
        valid = self.accepts_faults(msg)
        self.node.apply_faults(msg)
        self.in_force = tuple(self.node.allocator.fault_bounds.tolist())
        self.in_force_raw = self._in_force_raw()
        return Answer(Outcome.APPLIED if valid else Outcome.FAULTS_REJECTED, [],
                      [(self.topics['in_force'], self.in_force_raw, time.monotonic())])

    def check_private(self):
        """No DDS, no other participant."""

    def close(self):
        """Nothing to release."""
