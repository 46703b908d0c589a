"""Counters the hybrid_allocator node keeps, and the DiagnosticStatus it reports them in."""

from diagnostic_msgs.msg import DiagnosticStatus
from diagnostic_msgs.msg import KeyValue

from .watchdog import ACTIVE, DISABLED, TIMED_OUT, WAITING  # noqa: F401 - re-exported

STATUS_NAME = 'hybrid_allocator: control allocation'
HARDWARE_ID = 'horizontal_thrusters'


class AllocationStats:
    """Counts allocations per region, fixed-point iterations and rejected messages.

    The iteration figures are over the window since the last report (``window_*``) and since
    start-up (``total_*``).
    """

    def __init__(self):
        """Start with every counter at zero."""
        self.allocations = 0
        self.regions = {}
        self.rejected_wrench = 0
        self.rejected_faults = 0
        self.internal_errors = 0
        # The idle work after a wake-up (HybridAllocator.prepare) failing: no wrench lost.
        self.prepare_errors = 0
        self.total_iterations_max = 0
        self.fault_state_changes = 0
        self.fault_state_seconds_total = 0.0
        self.fault_state_seconds_max = 0.0
        self.fault_state_seconds_last = 0.0
        self.fault_messages = 0
        self.fault_message_seconds_total = 0.0
        self.fault_message_seconds_max = 0.0
        self.allocator_builds = 0
        self.allocator_build_seconds_last = 0.0
        self._reported_rejects = 0
        self._reported_errors = 0
        self._reported_prepare_errors = 0
        self._reset_window()

    def _reset_window(self):
        self.window_count = 0
        self.window_iterations_sum = 0
        self.window_iterations_max = 0
        self.window_at_cap = 0

    def record_fault_state(self, seconds):
        """Count one change of the fault state in force and what putting it in force cost."""
        self.fault_state_changes += 1
        self.fault_state_seconds_total += seconds
        self.fault_state_seconds_last = seconds
        if seconds > self.fault_state_seconds_max:
            self.fault_state_seconds_max = seconds

    def record_fault_message(self, seconds, count=1):
        """Count ``count`` fault messages of a wake-up with no wrench, and the node's time on them.

        All of it: parsing, the state (``record_fault_state``), the log, the echo and the idle
        work after them (the executor's own wake-up is not the node's to time); the maximum
        is the largest per-message mean of one wake-up (``seconds / count``).
        """
        if count < 1:
            return
        self.fault_messages += count
        self.fault_message_seconds_total += seconds
        if seconds / count > self.fault_message_seconds_max:
            self.fault_message_seconds_max = seconds / count

    def record_build(self, seconds):
        """Count one allocator built from scratch (start-up, epsilon, W_v, geometry)."""
        self.allocator_builds += 1
        self.allocator_build_seconds_last = seconds

    def awaiting_status(self, reason):
        """Return the WARN status of a node still waiting for its thruster geometry."""
        return DiagnosticStatus(
            level=DiagnosticStatus.WARN, name=STATUS_NAME, hardware_id=HARDWARE_ID,
            message=f'{reason}: no allocation', values=[
                KeyValue(key='rejected_wrench', value=str(self.rejected_wrench)),
                KeyValue(key='rejected_faults', value=str(self.rejected_faults))])

    def record(self, result, max_iterations):
        """Count one allocation result (``.iterations``, ``.region``).

        ``max_iterations`` is the cap the allocation ran with: it is compared here, per
        allocation, because the cap can change between two reports. A cap of 0 is a choice
        (straight to the exact finite step), not something an allocation can hit.
        """
        it = int(result.iterations)
        if max_iterations > 0 and it >= max_iterations:
            self.window_at_cap += 1
        self.allocations += 1
        self.regions[result.region] = self.regions.get(result.region, 0) + 1
        self.window_count += 1
        self.window_iterations_sum += it
        if it > self.window_iterations_max:
            self.window_iterations_max = it
        if it > self.total_iterations_max:
            self.total_iterations_max = it

    def status(self, *, names, in_force, parameter_bounds, message_bounds, manoeuvrability,
               watchdog, watchdog_trips, input_timeout, mode, max_iterations):
        """Return a DiagnosticStatus for the state given and the counters, then reset the window.

        Level: OK when healthy; WARN for a fault in force (some s_i < 1), a timed-out input,
        rejected messages in this window or an allocation in this window whose fixed-point
        iteration ran up to a non-zero max_iterations (as recorded); ERROR when
        fewer than three thrusters are alive (the attainable set has no volume), an
        internal error dropped a wrench in this window, or the idle work ahead failed in it
        (``prepare_errors``: no wrench lost, but the node's own bug all the same: never
        silent).
        """
        mean_it = (self.window_iterations_sum / self.window_count) if self.window_count else 0.0
        at_cap = self.window_at_cap
        rejects = self.rejected_wrench + self.rejected_faults
        new_rejects = rejects - self._reported_rejects
        self._reported_rejects = rejects
        new_errors = self.internal_errors - self._reported_errors
        self._reported_errors = self.internal_errors
        new_prepare_errors = self.prepare_errors - self._reported_prepare_errors
        self._reported_prepare_errors = self.prepare_errors
        faulty = [f'{n}={s:.3g}' for n, s in zip(names, in_force) if s < 1.0]
        problems = []
        level = DiagnosticStatus.OK
        if manoeuvrability <= 0.0:
            level = DiagnosticStatus.ERROR
            problems.append('attainable set has no volume')
        if new_errors:
            level = DiagnosticStatus.ERROR
            problems.append(f'{new_errors} wrenches dropped by an internal error')
        if new_prepare_errors:
            level = DiagnosticStatus.ERROR
            problems.append(f'{new_prepare_errors} failures of the idle work ahead (prepare; '
                            'no wrench lost)')
        if faulty:
            problems.append('fault in force: ' + ', '.join(faulty))
        if watchdog == TIMED_OUT:
            problems.append('no wrench_cmd: setpoints zeroed')
        if new_rejects:
            problems.append(f'{new_rejects} messages rejected')
        if at_cap:
            problems.append(f'{at_cap} allocations ran up to max_iterations')
        if problems and level == DiagnosticStatus.OK:
            level = DiagnosticStatus.WARN
        values = [
            ('fault_bounds_in_force', _fmt(in_force)),
            ('fault_bounds_parameter', _fmt(parameter_bounds)),
            ('fault_bounds_message', 'none' if message_bounds is None else _fmt(message_bounds)),
            ('manoeuvrability', f'{manoeuvrability:.6g}'),
            ('allocations', str(self.allocations)),
            ('allocations_in_window', str(self.window_count)),
            ('iterations_mean_in_window', f'{mean_it:.3g}'),
            ('iterations_max_in_window', str(self.window_iterations_max)),
            ('iterations_max_total', str(self.total_iterations_max)),
            ('iterations_at_cap_in_window', str(at_cap)),
            ('max_iterations', str(max_iterations)),
            ('mode', mode),
        ]
        values += [(f'region_{k}', str(v)) for k, v in sorted(self.regions.items())]
        values += [
            ('rejected_wrench', str(self.rejected_wrench)),
            ('rejected_faults', str(self.rejected_faults)),
            ('internal_errors', str(self.internal_errors)),
            ('prepare_errors', str(self.prepare_errors)),
            ('watchdog', watchdog),
            ('watchdog_trips', str(watchdog_trips)),
            ('input_timeout', f'{input_timeout:g}'),
            ('fault_state_changes', str(self.fault_state_changes)),
            ('fault_state_ms_last', f'{1e3 * self.fault_state_seconds_last:.3g}'),
            ('fault_state_ms_max', f'{1e3 * self.fault_state_seconds_max:.3g}'),
            ('fault_state_ms_total', f'{1e3 * self.fault_state_seconds_total:.3g}'),
            ('fault_messages', str(self.fault_messages)),
            ('fault_message_ms_max', f'{1e3 * self.fault_message_seconds_max:.3g}'),
            ('fault_message_ms_total', f'{1e3 * self.fault_message_seconds_total:.3g}'),
            ('allocator_builds', str(self.allocator_builds)),
            ('allocator_build_ms_last', f'{1e3 * self.allocator_build_seconds_last:.3g}'),
        ]
        self._reset_window()
        return DiagnosticStatus(
            level=level, name=STATUS_NAME, hardware_id=HARDWARE_ID,
            message='; '.join(problems) if problems else 'OK',
            values=[KeyValue(key=k, value=v) for k, v in values])


def _fmt(values):
    return '[' + ', '.join(f'{float(v):.6g}' for v in values) + ']'
