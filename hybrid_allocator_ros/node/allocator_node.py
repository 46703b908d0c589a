"""The ``hybrid_allocator`` node: wrench commands in, quantised thruster setpoints out.

A thin rclpy shell around :class:`hybrid_allocator_ros.allocation.HybridAllocator`: it converts
messages (node.messages), owns the parameters (node.parameters) and reports (node.diagnostics);
the allocation itself is the core's. Topics, QoS and parameters are documented in
msg_conventions.md. Everything runs on one single-threaded executor, so a parameter change or
a fault message takes effect exactly between two wrench messages.
"""

import gc
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation.geometry import DEAD_BOUND
from hybrid_allocator_ros.node import diagnostics as ros_diagnostics
from hybrid_allocator_ros.node import messages as ros_messages
from hybrid_allocator_ros.node import parameters as ros_parameters
from hybrid_allocator_ros.node import watchdog
from hybrid_allocator_ros.node.throttle import LogThrottle
from hybrid_allocator_ros.node.watchdog import Watchdog
from hybrid_allocator_ros.process import interrupted
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.clock import Clock
from rclpy.clock import ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos_overriding_options import QoSOverridingOptions
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray
from std_msgs.msg import String

NODE_NAME = 'hybrid_allocator'

#: Seconds between repeats of the same warning about bad input.
WARN_THROTTLE = 1.0

#: Queued messages (wrenches and fault messages) one callback handles at most beyond the one
#: it was given: a parameter request or a timer waits behind no more than about this many
#: (twice, when both subscriptions were ready at one wait; see _drain).
DRAIN_MAX = 64


class ConfigurationError(RuntimeError):
    """The start-up parameters (parameter file, command line) are not a valid configuration."""


class HybridAllocatorNode(Node):
    """Subscribe wrench_cmd and thruster_faults, publish thruster_setpoints and diagnostics."""

    def __init__(self, **kwargs):
        """Declare the parameters, build the allocator and create the topics and timers.

        Raises ConfigurationError when the start-up parameters are invalid. ``kwargs`` go to
        rclpy's Node (e.g. ``parameter_overrides``, ``namespace``). With thrusters.source
        urdf and an empty robot_description parameter the node starts without an allocator
        and waits for the latched robot_description topic (wrenches meanwhile are refused).
        """
        super().__init__(NODE_NAME, **kwargs)
        self._message_bounds = None
        self._stats = ros_diagnostics.AllocationStats()
        self._log_gate = LogThrottle(WARN_THROTTLE)
        self._pending = None
        self._allocator = None
        self._settings = None
        self._awaiting = None
        self._listener_cache = None
        self._held_outputs = None
        try:
            self._declare_parameters()
        except InvalidParameterTypeException as exc:
            hint = ('' if self._overrides_coerced else
                    ' (this rclpy keeps no _parameter_overrides, so the start-up values were '
                    'not converted: write doubles as 1.0 and integers as 1)')
            raise ConfigurationError(f'invalid parameter type: {exc}{hint}') from exc
        except ParameterException as exc:
            raise ConfigurationError(f'invalid parameters: {exc}') from exc
        values = self._values()
        self._batch_outputs = bool(values['batch_outputs'])
        try:
            self._configure(values)
        except ros_parameters.AwaitingDescription as exc:
            self._awaiting = str(exc)
            # What can be checked without the URDF is checked now: a typo must not wait.
            try:
                ros_parameters.settings_from(values, None, ())
                ros_parameters.allocator_kwargs(
                    values, None, len(values['fault_bounds']))
            except ValueError as exc2:
                raise ConfigurationError(f'invalid parameters: {exc2}') from exc2
        except ValueError as exc:
            raise ConfigurationError(f'invalid parameters: {exc}') from exc
        # Registered after the declarations: those are validated as one set just above.
        self.add_pre_set_parameters_callback(self._coerce_parameters)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        qos_options = QoSOverridingOptions.with_default_policies()
        self._setpoints_pub = self.create_publisher(
            Int16MultiArray, ros_messages.SETPOINTS_TOPIC, ros_messages.OUTPUT_QOS,
            qos_overriding_options=qos_options)
        # Every QoS event handler is one more entity the executor scans on every wake-up (at
        # 1 kHz that scan costs more than the allocation). The inputs and the setpoints keep
        # rclpy's incompatible-QoS warnings; the secondary outputs do without.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        self._forces_pub = self.create_publisher(
            Float64MultiArray, ros_messages.FORCES_TOPIC, ros_messages.OUTPUT_QOS,
            event_callbacks=quiet)
        # The tuning topics take QoS overrides as the setpoints do: a burst of drained
        # wrenches publishes faster than Fast DDS's asynchronous thread sends, and a keep-last
        # history drops what it has not sent yet (replay_bag makes them keep-all).
        self._demands_pub = self.create_publisher(
            Float64MultiArray, ros_messages.DEMANDS_TOPIC, ros_messages.OUTPUT_QOS,
            event_callbacks=quiet, qos_overriding_options=qos_options)
        self._achieved_pub = self.create_publisher(
            Wrench, ros_messages.ACHIEVED_TOPIC, ros_messages.OUTPUT_QOS,
            event_callbacks=quiet, qos_overriding_options=qos_options)
        self._in_force_pub = self.create_publisher(
            Float64MultiArray, ros_messages.FAULTS_IN_FORCE_TOPIC, ros_messages.LATCHED_QOS,
            event_callbacks=quiet)
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, ros_messages.DIAGNOSTICS_TOPIC, ros_messages.OUTPUT_QOS,
            event_callbacks=quiet)
        # Taken as CDR bytes and unpacked by ros_messages.wrench_from_cdr: a typed take builds
        # five Python message objects per wrench, more than the allocation costs.
        wrench_sub = self.create_subscription(
            Wrench, ros_messages.WRENCH_TOPIC, self._on_wrench_queued, ros_messages.WRENCH_QOS,
            qos_overriding_options=qos_options, raw=True)
        # As CDR bytes too (ros_messages.fault_bounds_from_cdr): a typed take costs a 100 Hz
        # fault estimate more than its parsing and checks.
        faults_sub = self.create_subscription(
            Float64MultiArray, ros_messages.FAULTS_TOPIC, self._on_faults_alone,
            ros_messages.FAULTS_SUB_QOS, raw=True)
        self._takers = _takers(wrench_sub, faults_sub)
        # Messages a drain took but left for the next wake-up (DRAIN_MAX reached before their
        # place was settled), per kind in reception order, and the guard condition that
        # brings that wake-up (_drain).
        self._left = ([], [])
        self._resume = self.create_guard_condition(self._on_resume)
        if self._awaiting:
            self._description_sub = self.create_subscription(
                String, ros_messages.DESCRIPTION_TOPIC, self._on_description,
                ros_messages.DESCRIPTION_QOS)

        # Steady clock: the watchdog and the diagnostics rate must not stop with a paused
        # /clock when use_sim_time is set.
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._watchdog = Watchdog(values['input_timeout'])
        self._watchdog_timer = None
        self._restart_watchdog_timer()
        self.create_timer(values['diagnostic_period'], self._publish_diagnostics,
                          clock=self._steady)
        if self._awaiting:
            self.get_logger().warning(f'{self._awaiting}: no allocation until it arrives')
        else:
            self._ready()

    def _configure(self, values, description=None):
        """Build the allocator and settings in force (start-up and the first URDF)."""
        start = time.perf_counter()
        allocator, settings = ros_parameters.build(values, self._message_bounds, description)
        self._stats.record_build(time.perf_counter() - start)
        self._allocator, self._settings = allocator, settings
        n = self._n = allocator.n
        self._out = ros_messages.OutputMessages(n)

    def _ready(self):
        self._publish_in_force()
        s = self._settings
        vehicle = ('the normalised paper X' if s.geometry is None else
                   f'geometry from {self.get_parameter("thrusters.source").value}')
        self.get_logger().info(
            f'ready: {self._n} thrusters {list(s.thruster_names)} ({vehicle}), mode '
            f'{self.get_parameter("mode").value}, fault state in force '
            f'{self._allocator.fault_bounds.tolist()}, input_timeout {s.input_timeout:g} s')

    # Parameters -------------------------------------------------------------------------

    def _declare_parameters(self):
        self._overrides_coerced = coerce_overrides(self)
        if not self._overrides_coerced:
            self.get_logger().warning(
                'rclpy has no _parameter_overrides dict: start-up parameter values are not '
                'type-converted (1 for a double, 100.0 for an integer is an error)')
        for spec in ros_parameters.SPECS:
            if spec.type_ is not None:
                # An empty-list default has no type of its own (rclpy makes [] a byte
                # array): declared by type, it stays unset until given, and unset reads as
                # the default (_values).
                self.declare_parameter(spec.name, spec.type_, spec.descriptor())
            else:
                self.declare_parameter(spec.name, spec.default, spec.descriptor())

    def _values(self, changes=()):
        values = {}
        for name, spec in ros_parameters.SPEC_BY_NAME.items():
            p = self.get_parameter_or(name, None)
            values[name] = spec.default if p is None or p.value is None else p.value
        values.update({p.name: p.value for p in changes if p.name in values})
        return values

    def _coerce_parameters(self, parameters):
        return [ros_parameters.coerce(p) for p in parameters]

    def _validate_parameters(self, parameters):
        # Builds the candidate the set would put in force and keeps it for the post-set
        # callback, which applies it as it is (nothing is built twice). Names this node does
        # not own (use_sim_time, qos_overrides.*, ...) are left to their owners.
        self._pending = None
        own = [p for p in parameters if p.name in ros_parameters.SPEC_BY_NAME]
        if not own:
            return SetParametersResult(successful=True)
        for p in own:
            if p.type_ == Parameter.Type.NOT_SET:
                return SetParametersResult(
                    successful=False, reason=f'{p.name} cannot be undeclared')
        values = self._values(own)
        changed = {p.name for p in own}
        try:
            if self._allocator is None:
                # Still waiting for the URDF: check what can be checked, apply nothing else.
                ros_parameters.settings_from(values, None, ())
                ros_parameters.allocator_kwargs(values, None, len(values['fault_bounds']))
                return SetParametersResult(successful=True)
            candidate = ros_parameters.reconfigure(
                values, changed, self._allocator, self._message_bounds, self._description)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = (tuple(sorted((p.name, repr(p.value)) for p in own)), candidate)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters):
        own = [p for p in parameters if p.name in ros_parameters.SPEC_BY_NAME]
        pending, self._pending = self._pending, None
        if not own or self._allocator is None:
            if own and self._watchdog is not None:
                self._watchdog_retime(self._values()['input_timeout'])
            return
        key = tuple(sorted((p.name, repr(p.value)) for p in own))
        if pending is None or pending[0] != key:
            # Cannot happen with rclpy's order of callbacks; rebuild rather than guess.
            try:
                candidate = ros_parameters.reconfigure(
                    self._values(), {p.name for p in own}, self._allocator,
                    self._message_bounds, self._description)
            except ValueError as exc:
                self.get_logger().error(f'could not apply validated parameters: {exc}')
                return
        else:
            candidate = pending[1]
        old_timeout = self._settings.input_timeout
        if candidate.built:
            self._stats.record_build(candidate.build_seconds)
        if candidate.fault_state_seconds is not None:
            # Built (and checked) by the validation, on the candidate: counted here.
            self._stats.record_fault_state(candidate.fault_state_seconds)
        previous = self._allocator, self._settings
        self._allocator, self._settings = candidate.allocator, candidate.settings
        try:
            self._put_in_force(candidate.fault_bounds)
        except ValueError as exc:
            # Cannot happen for a validated set; keep running on the state before it.
            self._allocator, self._settings = previous
            self.get_logger().error(f'could not apply validated parameters: {exc}')
            return
        if self._settings.input_timeout != old_timeout:
            self._watchdog_retime(self._settings.input_timeout)
        if 'fault_bounds' in {p.name for p in own}:
            self._publish_in_force()
        self.get_logger().info(
            'parameters set: ' + ', '.join(f'{p.name}={p.value!r}' for p in own))
        self._prepare_ahead()

    def _settings_bounds(self):
        """Return the fault_bounds parameter in force, Python floats (cached: 100 Hz messages)."""
        cached = getattr(self, '_parameter_bounds', None)
        if cached is None or cached[0] is not self._settings:
            bounds = ros_parameters.fault_bounds_in_force(self._values(), None, self._n)
            cached = self._parameter_bounds = (self._settings, bounds.tolist())
        return cached[1]

    def _put_in_force(self, bounds):
        """Put fault bounds in force when they differ from those in force (timed, counted)."""
        # As Python floats: a fault estimate pays for every NumPy call in a cold cache.
        if tuple(float(x) for x in bounds) == self._allocator.fault_bounds_tuple:
            return
        start = time.perf_counter()
        self._allocator.set_fault_bounds(bounds)
        self._stats.record_fault_state(time.perf_counter() - start)

    # Inputs -----------------------------------------------------------------------------

    @property
    def _description(self):
        return getattr(self, '_description_xml', None)

    def _on_description(self, msg):
        if self._allocator is not None:
            if msg.data != self._description:
                if self._log_gate.due('description', 60.0):
                    self.get_logger().warning(
                        'robot_description changed: the thruster geometry stays the one in force '
                        '(restart the node to take a new vehicle)')
            return
        try:
            self._configure(self._values(), msg.data)
        except ValueError as exc:
            self.get_logger().error(f'robot_description refused, still waiting: {exc}')
            return
        self._description_xml = msg.data
        _, _, left_out = ros_parameters.geometry_of(self._values(), msg.data)
        for joint, reason in left_out:
            self.get_logger().info(f'robot_description: {joint} left out ({reason})')
        self._awaiting = None
        self._ready()
        early, self._early_faults = getattr(self, '_early_faults', None), None
        if early is not None:
            self._on_faults(early)

    def _on_wrench_queued(self, msg, info):
        """Allocate ``msg`` (CDR bytes) and what is queued behind it (``_drain``)."""
        self._drain((msg, info), None)

    def _drain(self, wrench, faults):
        """Take what is queued, in reception order, in this wake-up; return (wrenches, faults).

        ``wrench`` or ``faults`` is the message the executor delivered, (CDR bytes, info), the
        other None. One executor wake-up costs several times the allocation itself (rclpy
        rebuilds its wait set from every entity), so the wrenches and fault messages queued
        meanwhile (a replay's pipelined window, a burst, a fault detector publishing in the
        controller's cycle) are taken here directly from the subscriptions: one setpoints
        message per wrench, as before, and each fault message in force exactly where it was
        received among them (the subscriptions' reception times, ``_received_first``): a
        message is handled when the other kind's message taken is later, or the other queue,
        looked at after it was taken, was empty; each queue is in reception order, so what a
        queue still holds came later. Parameter requests and timers wait for the end, as they
        wait for a callback (a parameter change still falls between two wrenches): once
        DRAIN_MAX messages are handled, a message taken whose place is not settled yet is
        left, first of its kind (``_left``), for the next wake-up, which a guard condition
        brings (``_on_resume``) and which takes what was left before the subscriptions'
        queues. Then the idle work (``_prepare_ahead``).
        """
        # A new wake-up: the subscriber counts are asked again (see _listeners).
        self._listener_cache = None
        if self._allocator is None:
            # Before the URDF: nothing is taken, one message per wake-up.
            if wrench is not None:
                self._on_wrench_raw(wrench[0])
            elif faults is not None:
                self._on_faults(faults[0])
            self._prepare_ahead()
            return int(wrench is not None), int(faults is not None)
        left = self._left
        # Taken by the executor just now: after anything of its kind left from before.
        if wrench is not None:
            left[0].append(wrench)
        if faults is not None:
            left[1].append(faults)
        wrench = faults = None
        if self._batch_outputs:
            self._held_outputs = {}
        allocated = applied = 0
        try:
            while True:
                if wrench is not None and faults is not None:
                    if _received_first(faults[1], wrench[1]):
                        self._apply_taken(faults[0])
                        faults, applied = None, applied + 1
                    else:
                        self._on_wrench_raw(wrench[0])
                        wrench, allocated = None, allocated + 1
                elif allocated + applied > DRAIN_MAX:
                    # Its place would need the other queue looked at once more.
                    if wrench is not None:
                        left[0].insert(0, wrench)
                    elif faults is not None:
                        left[1].insert(0, faults)
                    break
                elif wrench is not None:
                    faults = self._next(1)
                    if faults is None:
                        self._on_wrench_raw(wrench[0])
                        wrench, allocated = None, allocated + 1
                elif faults is not None:
                    wrench = self._next(0)
                    if wrench is None:
                        self._apply_taken(faults[0])
                        faults, applied = None, applied + 1
                else:
                    wrench = self._next(0)
                    if wrench is None:
                        faults = self._next(1)
                        if faults is None:
                            break
        finally:
            self._release_outputs()
            self._held_outputs = None
            if left[0] or left[1]:
                self._resume.trigger()
        self._prepare_ahead()
        return allocated, applied

    def _next(self, which):
        """Return the next wrench (0) or fault message (1): one left from before, else a take."""
        left = self._left[which]
        return left.pop(0) if left else self._take(which)

    def _on_resume(self):
        """Go on with what the last drain left (DRAIN_MAX reached; its guard condition)."""
        if self._left[0] or self._left[1]:
            self._drain(None, None)

    def _apply_taken(self, raw):
        """Put a fault message of ``_drain`` in force, the outputs held before it released."""
        # The outputs of the wrenches before a fault message go out before its echo, as
        # without batch_outputs.
        self._release_outputs()
        self._on_faults(raw)

    def _prepare_ahead(self):
        """Idle work once everything of a wake-up is published (HybridAllocator.prepare).

        The rows of the saturation patterns the next wrenches may move to are built now, not
        inside the next allocation, and the next wrench's pattern is certified ahead (its
        hint): microseconds here (p99 below 0.1 ms: the calls that build rows), after the
        setpoints went out, instead of a first-use spike or a search on the command path. A
        failure loses no wrench: it is counted apart (``prepare_errors``) and logged.
        """
        if self._allocator is None:
            return
        try:
            self._allocator.prepare()
        except Exception as exc:  # noqa: B902 - the node must outlive any input
            self._stats.prepare_errors += 1
            if self._log_gate.due('prepare'):
                self.get_logger().error(f'building patterns ahead failed: {exc!r}')

    def _release_outputs(self):
        """Publish the outputs held back by batch_outputs: topic by topic, each in its order.

        Topic by topic (the setpoints first): Fast DDS's writer thread then sends a run of one
        writer's samples at a time, where alternating writers cost it a look-up and a lock per
        sample (about 10 % less CPU per wrench on a full replay). DDS orders each topic, never
        two topics, so no subscriber can tell the difference.
        """
        held = self._held_outputs
        if held:
            for publisher, messages in held.items():
                for raw in messages:
                    publisher.publish(raw)
            held.clear()

    def _publish_output(self, publisher, raw):
        """Publish one output of a wrench, or hold it for the end of the batch (batch_outputs)."""
        held = self._held_outputs
        if held is None:
            publisher.publish(raw)
        else:
            held.setdefault(publisher, []).append(raw)

    def _take(self, which):
        """Take a queued wrench (0) or fault message (1): (message, info dict), or None."""
        takers = self._takers
        if takers is None:
            return None
        try:
            return takers[which]()
        except (AttributeError, TypeError) as exc:
            # rclpy's handle API changed under us: the executor delivers every message from
            # now on (nothing was taken by the failed call, so nothing is lost).
            self._takers = None
            self.get_logger().warning(f'direct take unavailable ({exc!r}): one wrench per '
                                      'executor wake-up from now on')
            return None

    def _on_wrench_raw(self, raw):
        """Decode a wrench_cmd message's CDR bytes and allocate it (refused if undecodable)."""
        try:
            msg = ros_messages.wrench_from_cdr(raw)
        except Exception as exc:  # noqa: B902 - rclpy's decoder raises assorted errors
            self._stats.rejected_wrench += 1
            if self._log_gate.due('undecodable_wrench'):
                self.get_logger().warning(
                    f'rejected wrench_cmd ({self._stats.rejected_wrench} so far): '
                    f'{len(raw)} bytes that do not decode as a Wrench ({exc!r})')
            return
        self._on_wrench(msg)

    def _on_wrench(self, msg):
        # The hot path (up to 1 kHz): plain lists, reused messages, no numpy on tiny arrays.
        if self._allocator is None:
            # Still waiting for the URDF: no settings yet either.
            self._stats.rejected_wrench += 1
            if self._log_gate.due('wrench_before_vehicle'):
                self.get_logger().warning(f'wrench_cmd refused: {self._awaiting}')
            return
        settings = self._settings
        try:
            tau = ros_messages.wrench_to_tau(msg, settings.force_scale, settings.torque_scale,
                                             settings.body_frame)
            result = self._allocator.allocate(tau)
            # Plain lists: the core keeps them (NumPy arrays only on request).
            setpoints = list(result.setpoints_list)
            u = list(result.u_list)
        except ValueError as exc:
            self._stats.rejected_wrench += 1
            if self._log_gate.due('rejected_wrench'):
                self.get_logger().warning(
                    f'rejected wrench_cmd ({self._stats.rejected_wrench} so far): {exc}')
            return
        except Exception as exc:  # noqa: B902 - the node must outlive any input
            self._stats.internal_errors += 1
            if self._log_gate.due('allocation_failed'):
                self.get_logger().error(f'allocation failed for {msg!r}: {exc!r}')
            return
        # Tuning outputs and forces only while someone listens: encoding and publishing them
        # costs about as much as the allocation itself.
        listeners = self._listeners()
        tuning = settings.publish_tuning and listeners[0]
        achieved = result.tau_achieved.tolist() if tuning else None
        problem = ros_messages.output_problem(setpoints, u, self._n, settings.full_scale,
                                              achieved)
        if problem is not None:
            self._stats.internal_errors += 1
            if self._log_gate.due('bad_output'):
                self.get_logger().error(
                    f'allocator returned {problem} for tau={tau!r}: not published')
            return
        if settings.output_index is not None:
            setpoints = settings.to_output(setpoints)
        if tuning:
            sp_raw, u_raw, tau_raw = self._out.fill(
                setpoints, u, achieved, settings.force_scale, settings.torque_scale,
                settings.body_frame)
        else:
            sp_raw = self._out.fill(setpoints)[0]
        self._publish_output(self._setpoints_pub, sp_raw)
        if listeners[1]:
            self._publish_output(self._forces_pub, self._out.fill_forces(
                settings.to_output(settings.forces(u))))
        if self._watchdog.fed():
            self.get_logger().info('wrench_cmd resumed')
        self._stats.record(result, settings.max_iterations)
        if tuning:
            self._publish_output(self._demands_pub, u_raw)
            self._publish_output(self._achieved_pub, tau_raw)

    def _listeners(self):
        """Return (a tuning topic has a subscriber, thruster_forces has one), cached.

        Asked of DDS (about 1 us per publisher) at the first wrench of every executor
        wake-up and kept for the wrenches _on_wrench_queued drains behind it: a subscriber
        that has matched receives from the next wake-up on, at most DRAIN_MAX wrenches
        later, at once when wrenches come one per wake-up (any live rate). A lock-step
        replay's first wrench comes after its subscriptions matched (its parameter request is
        answered in between, in an earlier wake-up), so it gets the tuning messages from the
        first wrench on.
        """
        cached = self._listener_cache
        if cached is None:
            cached = self._listener_cache = (
                self._demands_pub.get_subscription_count() > 0
                or self._achieved_pub.get_subscription_count() > 0,
                self._forces_pub.get_subscription_count() > 0)
        return cached

    def _on_faults_alone(self, msg, info):
        """Take a fault message the executor delivered, and what is queued behind it (_drain).

        Timed when no wrench came with it: all the node's time on the fault messages of the
        wake-up, the idle work after them included (``record_fault_message``).
        """
        start = time.perf_counter()
        wrenches, faults = self._drain(None, (msg, info))
        if not wrenches:
            self._stats.record_fault_message(time.perf_counter() - start, faults)

    def _on_faults(self, raw):
        """Put a thruster_faults message (CDR bytes) in force, or reject it; echo the state."""
        if self._allocator is None:
            # Before the URDF, n is unknown: the last message (a latched one is never sent
            # again) is kept and applied as soon as the geometry is in force.
            self._early_faults = raw
            if self._log_gate.due('faults_before_vehicle'):
                self.get_logger().warning(
                    f'thruster_faults held until the vehicle is known: {self._awaiting}')
            return
        try:
            bounds = ros_messages.fault_bounds_from_cdr(raw, self._n)
            # The parameter side was validated when it was set: only the minimum is new
            # (ros_parameters.fault_bounds_in_force's, in Python floats; neither has a NaN).
            in_force = [m if m < p else p for m, p in zip(bounds, self._settings_bounds())]
            # The core may refuse a state it cannot allocate exactly (its conditioning):
            # then the state in force is kept, and the message counts as rejected.
            self._put_in_force(in_force)
        except ValueError as exc:
            self._stats.rejected_faults += 1
            if self._log_gate.due('rejected_faults'):
                self.get_logger().warning(
                    f'rejected thruster_faults ({self._stats.rejected_faults} so far): {exc}')
        else:
            last = self._message_bounds
            if last is None or bounds != last:
                # A thruster lost or back at once; a fault estimate's changing s_i (a new
                # state every message) at most once per WARN_THROTTLE: one line per message
                # would cost more than the state itself.
                if last is None or [x > DEAD_BOUND for x in bounds] != \
                        [x > DEAD_BOUND for x in last] or self._log_gate.due('fault_bounds'):
                    self.get_logger().info(f'thruster_faults: {bounds}, in force '
                                           f'{list(self._allocator.fault_bounds_tuple)}')
            self._message_bounds = bounds
        # Echoed for every fault message, accepted or not: the bag replay tool waits for this
        # before it sends the next wrench, which makes the cross-topic order deterministic.
        self._publish_in_force()

    # Outputs ----------------------------------------------------------------------------

    def _publish_in_force(self):
        self._in_force_pub.publish(
            ros_messages.thruster_array_cdr(self._allocator.fault_bounds_tuple))

    def _watchdog_retime(self, timeout):
        self._watchdog.set_timeout(timeout)
        self._restart_watchdog_timer()

    def _restart_watchdog_timer(self):
        if self._watchdog_timer is not None:
            self.destroy_timer(self._watchdog_timer)
            self._watchdog_timer = None
        if self._watchdog.state == watchdog.DISABLED:
            return
        self._watchdog_timer = self.create_timer(self._watchdog.period, self._check_watchdog,
                                                 clock=self._steady)

    def _check_watchdog(self):
        silent = self._watchdog.check()
        if silent is None:
            return
        # Once per time-out, not repeatedly: the output stays "exactly one message per input"
        # apart from this one stop command, which a reliable publisher delivers.
        zeros = [0] * self._n
        self._setpoints_pub.publish(ros_messages.setpoints_cdr(zeros))
        self._forces_pub.publish(ros_messages.thruster_array_cdr(zeros))
        if self._settings.publish_tuning:
            self._demands_pub.publish(ros_messages.thruster_array_cdr(zeros))
            self._achieved_pub.publish(ros_messages.wrench_cdr())
        self._allocator.reset()
        self.get_logger().warning(
            f'no wrench_cmd for {silent:.3g} s (input_timeout {self._watchdog.timeout:g} s): '
            'thruster setpoints zeroed')

    def _publish_diagnostics(self):
        values = self._values()
        if self._allocator is None:
            status = self._stats.awaiting_status(self._awaiting)
        else:
            status = self._stats.status(
                names=self._settings.thruster_names, in_force=self._allocator.fault_bounds,
                parameter_bounds=values['fault_bounds'], message_bounds=self._message_bounds,
                manoeuvrability=float(self._allocator.manoeuvrability),
                watchdog=self._watchdog.state, watchdog_trips=self._watchdog.trips,
                input_timeout=self._settings.input_timeout, mode=values['mode'],
                max_iterations=values['max_iterations'])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(msg)


def _takers(wrench_sub, faults_sub):
    """Return (take wrench, take fault message) callables, or None without rclpy's take API.

    ``Subscription.handle.take_message`` is the call rclpy's own executor makes (not its public
    API); each callable returns (message, info dict) or None when nothing is queued, the
    message raw (CDR bytes) where the subscription is raw, as the executor would deliver it.
    """
    handles = (wrench_sub.handle, faults_sub.handle)
    if not all(callable(getattr(h, 'take_message', None)) for h in handles):
        return None
    (w, wt, wr), (f, ft, fr) = ((h, s.msg_type, s.raw)
                                for h, s in zip(handles, (wrench_sub, faults_sub)))
    return (lambda: w.take_message(wt, wr)), (lambda: f.take_message(ft, fr))


def _received_first(fault_info, wrench_info):
    """Return True if the fault message was received before the wrench (or it is not known).

    Both subscriptions belong to one participant, so their reception times share one clock;
    a middleware that does not fill them (0) gives no order, and the fault message, taken
    already, is applied at once.
    """
    f = fault_info.get('received_timestamp') or 0
    w = wrench_info.get('received_timestamp') or 0
    return f == 0 or w == 0 or f <= w


def coerce_overrides(node):
    """Coerce the start-up overrides of ``node`` in place (ros_parameters.coerce); say if done.

    ros2 param set and parameter files are YAML: ``1`` is an integer where a double is meant,
    ``100.0`` a double where an integer is. Set-parameter calls pass the pre-set callback,
    which converts them; start-up overrides (--params-file, -p, ``parameter_overrides``) go
    through no callback: declare_parameter reads them from rclpy's private
    ``Node._parameter_overrides`` and type-checks them as they are. rclpy 7.1 has no public
    way to reach them: ``dynamic_typing`` would leave the parameters untyped for good,
    ``automatically_declare_parameters_from_overrides`` declares them with the file's own type
    and without our descriptors, and declaring, undeclaring and redeclaring with
    ``ignore_override`` publishes three parameter events per parameter and re-does rclpy's
    type inference. So the private dict is edited, and only when it is a dict of Parameters as
    in rclpy 7.1; otherwise nothing is touched, the node still starts on well-typed values,
    and a mistyped one fails its declaration with rclpy's type error (returns False).
    """
    overrides = getattr(node, '_parameter_overrides', None)
    if not isinstance(overrides, dict):
        return False
    for name, spec in ros_parameters.SPEC_BY_NAME.items():
        override = overrides.get(name)
        if not isinstance(override, Parameter):
            continue
        if spec.type_ is not None and isinstance(override.value, (list, tuple)) and \
                len(override.value) == 0:
            # rclpy types every empty list as a byte array, which a typed declaration refuses:
            # an empty list given is the default, so the parameter stays unset (= default).
            del overrides[name]
        else:
            overrides[name] = ros_parameters.coerce(override)
    return True


def main(args=None):
    """Run the node until Ctrl-C or shutdown (``ros2 run hybrid_allocator_ros hybrid_allocator``).

    Returns 0 after a normal shutdown, 1 when the start-up parameters are invalid.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = HybridAllocatorNode()
        # What start-up built lives as long as the process: keep it out of the cyclic
        # collector's full passes (8 ms each on this kind of machine), which would otherwise
        # stall the wrench path every few seconds at high rates.
        gc.collect()
        gc.freeze()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigurationError as exc:
        print(f'[{NODE_NAME}] {exc}', file=sys.stderr)
        code = 1
    except Exception as exc:  # noqa: B902 - Ctrl-C re-raised by a C extension: see interrupted
        if not interrupted(exc):
            raise
    finally:
        try:
            if node is not None:
                node.destroy_node()
        except KeyboardInterrupt:
            # A second Ctrl-C while shutting down (ros2 launch forwards SIGINT, a terminal
            # sends it too): the node is going anyway; exit cleanly, not with a traceback.
            pass
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
