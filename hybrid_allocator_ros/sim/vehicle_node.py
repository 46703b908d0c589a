"""``sim_vehicle``: the simulated ROV, stepping in lock-step with the controller and allocator.

Each control step k it publishes /clock (t_k) and ``sim/state`` (step k), waits for the one
``thruster_setpoints`` message the allocator publishes for the wrench computed from that state,
applies it and integrates `control_period` seconds in fixed `model_step` RK4 steps. Nothing
depends on how long the other nodes take, so a run gives the same trajectory on a slow or busy
machine; simulated time runs as fast as the loop allows.

Which answer belongs to which state: thruster_setpoints (the allocator's std_msgs/Int16MultiArray)
carries no step index, so the vehicle relies on counting, made exact by two facts. Every hop is
reliable with a deep history and keeps order (one writer, one reader, a single-threaded node in
between), so once a message has gone round the loop, every later state is answered exactly once
and answers arrive in the order of the states. Before that (DDS discovery) a state can be lost,
so start-up goes:

1. warm-up: publish a probe state (phase 0) every ``probe_period`` until an answer comes back
   (and, with ``wait_for_go``, the recorder has sent go). The controller answers a probe with
   `PROBE_TAU`, whose setpoints are never all zero; how many probes get answered is unknown;
2. sync: publish one sync state (phase 3). The controller answers it with a zero wrench, so its
   answer is all zeros: discard answers until that one (late probe answers); after it nothing
   older can arrive;
3. running: publish state k, take exactly one answer, apply it, integrate, publish k + 1. A state
   is never re-published (on a matched reliable link an answer is late, not lost, and a second
   answer would be the ambiguity this avoids);
4. close: publish a sync state again (step = steps) and take answers until its all-zero one.
   Whatever comes before it is an answer to a running state beyond the one owed (a duplicate
   somewhere in the loop): counted exactly in ``unexpected``, because nothing answered before
   the close can arrive after it. Then the finished state (phase 2) carries the final count;
   sim_trial fails a run with any.

No step of this waits for a fixed time: a slow machine changes how long it takes, not which
answer is applied to which step.

Parameters (doubles also accept integers: ``duration:=40``, ``health:=[0,1,1,1]``):
``scenario`` (arc_ccw | arc_cw | square), ``duration`` (s, 0: the scenario's), ``vehicle``
('' the paper's X, else a four-thruster config/vehicles/ name: the model takes its geometry),
``side`` (the square's side in m, 0: the scenario's), ``health`` (physical thruster health,
default HT1 dead), ``probe_period`` (s wall between warm-up probes),
``connect_timeout`` (s wall for the loop to connect), ``answer_timeout`` (s wall a running step
may wait for its answer before the vehicle gives up: a node is stuck or dead), ``wait_for_go``
(stay in warm-up until a true std_msgs/Bool on ``sim/go``, latched: what ``sim_trial`` sends once
its recorder has received warm-up traffic on every topic), ``exit_when_done`` (exit 0 after the
last step; false: stay up until stopped, so that a recorder still gets every message). Exits 1
if the loop never connects, an answer never comes, or an answer is malformed.
"""

import collections
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool
from std_msgs.msg import Int16MultiArray

from . import scenarios
from . import vehicles
from .loop import vehicle_params
from .model import ROVModel
from .ros_common import declare_float, declare_float_array
from .ros_common import FINISHED, GO_TOPIC, RELIABLE_QOS, RUNNING, STATE_TOPIC, SYNC, WARMUP
from .ros_common import SETPOINT_FIELDS, state_message
from ..node.messages import LATCHED_QOS
from ..process import interrupted

#: Wall seconds between "still waiting" warnings of a running step.
WARN_EVERY = 10.0


class VehicleNode(Node):
    """The vehicle model behind two topics: sim/state out, thruster_setpoints in."""

    def __init__(self, **kwargs):
        """Declare the parameters and build the scenario; ``kwargs`` go to rclpy's Node."""
        super().__init__('sim_vehicle', **kwargs)
        name = self.declare_parameter('scenario', 'arc_ccw').value
        duration = declare_float(self, 'duration', 0.0, 'simulated seconds, 0: the scenario')
        health = declare_float_array(self, 'health', (0.0, 1.0, 1.0, 1.0),
                                     'physical thruster health h_i (0 dead, 1 healthy)')
        self.probe_period = declare_float(self, 'probe_period', 0.2)
        self.connect_timeout = declare_float(self, 'connect_timeout', 60.0)
        self.answer_timeout = declare_float(self, 'answer_timeout', 120.0)
        self.wait_for_go = bool(self.declare_parameter('wait_for_go', False).value)
        self.exit_when_done = bool(self.declare_parameter('exit_when_done', True).value)
        vehicle = self.declare_parameter('vehicle', '').value
        n = 4 if not vehicle else vehicles.geometry(vehicle).n
        if n != len(SETPOINT_FIELDS):
            raise ValueError(f'vehicle {vehicle!r} has {n} thrusters: the DDS loop flies '
                             f'{len(SETPOINT_FIELDS)}-thruster vehicles (use --in-process)')
        if len(health) != n:
            raise ValueError(f'parameter health needs {n} values (one per thruster), got '
                             f'{health!r}')
        side = declare_float(self, 'side', 0.0, 'square side (m), 0: the scenario')
        self.scenario = scenarios.get(name, duration if duration > 0.0 else None,
                                      health=tuple(health), vehicle=vehicle,
                                      **({'side': side} if side > 0 else {}))
        self.model = ROVModel(vehicle_params(self.scenario), eta0=self.scenario.initial_state(),
                              dt=self.scenario.model_step)
        self.state_pub = self.create_publisher(
            type(state_message([0.0] * 14)), STATE_TOPIC, RELIABLE_QOS)
        self.clock_pub = self.create_publisher(
            Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(Int16MultiArray, 'thruster_setpoints', self._on_setpoints,
                                 RELIABLE_QOS)
        self.go = not self.wait_for_go
        if self.wait_for_go:
            self.create_subscription(Bool, GO_TOPIC, self._on_go, LATCHED_QOS)
        self.inbox = collections.deque()
        self.unexpected = 0
        self.applied = [0, 0, 0, 0]

    def _on_go(self, msg):
        self.go = self.go or bool(msg.data)

    def _on_setpoints(self, msg):
        self.inbox.append([int(v) for v in msg.data])

    def publish(self, step, phase):
        """Publish /clock and the state of `step` with the given phase."""
        t = step * self.scenario.control_period
        clock = Clock()
        clock.clock.sec = int(t)
        clock.clock.nanosec = int(round((t - int(t)) * 1e9)) % 1000000000
        self.clock_pub.publish(clock)
        _, *s = self.model.state()
        self.state_pub.publish(state_message(
            [step, t, *s, phase, *self.applied, self.unexpected]))


def _spin_until(executor, predicate, timeout):
    deadline = time.monotonic() + timeout
    while not predicate():
        left = deadline - time.monotonic()
        if left <= 0.0:
            return False
        executor.spin_once(timeout_sec=min(0.05, left))
    return True


class LoopError(RuntimeError):
    """The lock-step loop cannot go on (no connection, no answer, a malformed answer)."""


def connect(node, executor):
    """Warm up and pass the sync barrier (see the module docstring); return probes answered."""
    deadline = time.monotonic() + node.connect_timeout
    answered = 0
    while not (answered and node.go):
        if time.monotonic() > deadline:
            raise LoopError('no thruster_setpoints came back: is the allocator node running?'
                            if node.go else f'no go on {GO_TOPIC} from the recorder')
        node.publish(0, WARMUP)
        _spin_until(executor, lambda: bool(node.inbox) and node.go, node.probe_period)
        while node.inbox:
            sp = node.inbox.popleft()
            if not any(sp):
                # The sync answer is told apart by being all zero: a probe answer must not be.
                raise LoopError(f'the answer to the warm-up probe is {sp}, all zero: the sync '
                                'barrier cannot be told from it (are all thrusters believed '
                                'dead?)')
            answered += 1
    node.publish(0, SYNC)
    late = 0
    while True:
        if not _spin_until(executor, lambda: bool(node.inbox), node.answer_timeout):
            raise LoopError(f'no answer to the sync state within {node.answer_timeout:g} s')
        sp = node.inbox.popleft()
        if not any(sp):
            return answered + late
        late += 1


def run_steps(node, executor):
    """Run the scenario's steps in lock-step, one answer per state, then publish FINISHED."""
    log = node.get_logger()
    sc = node.scenario
    for k in range(sc.steps):
        if node.inbox:
            # Answers nobody asked for: the one-answer-per-state count no longer holds.
            node.unexpected += len(node.inbox)
            log.error(f'{len(node.inbox)} thruster_setpoints message(s) arrived before state '
                      f'{k} was published: another publisher on the loop? (run invalid)')
            node.inbox.clear()
        node.publish(k, RUNNING)
        waited = 0.0
        while not _spin_until(executor, lambda: bool(node.inbox), WARN_EVERY):
            waited += WARN_EVERY
            if waited >= node.answer_timeout:
                raise LoopError(f'no setpoints for step {k} within {waited:g} s: a node is '
                                'stuck or dead')
            log.warning(f'step {k}: no setpoints yet after {waited:g} s (wall); still waiting '
                        '(a slow machine delays the run but does not change it)')
        sp = node.inbox.popleft()
        if len(sp) != 4:
            raise LoopError(f'setpoints with {len(sp)} values; need 4')
        node.applied = sp
        node.model.apply_setpoints(sp)
        node.model.step(sc.substeps)
    # Close: every answer to a running state arrives before the answer to this one.
    node.publish(sc.steps, SYNC)
    while True:
        if not _spin_until(executor, lambda: bool(node.inbox), node.answer_timeout):
            raise LoopError(f'no answer to the closing sync state within '
                            f'{node.answer_timeout:g} s')
        sp = node.inbox.popleft()
        if not any(sp):
            break
        node.unexpected += 1
    if node.unexpected:
        log.error(f'{node.unexpected} thruster_setpoints message(s) more than the '
                  f'{sc.steps} owed: the run is not one answer per step (invalid)')
    node.publish(sc.steps, FINISHED)


def run(node, executor):
    """Connect the loop, then run the scenario in lock-step; return the process exit code."""
    log = node.get_logger()
    sc = node.scenario
    try:
        probes = connect(node, executor)
        log.info(f'loop connected ({probes} probe answers before the sync barrier); running '
                 f'{sc.name} for {sc.duration:g} s ({sc.steps} steps)')
        run_steps(node, executor)
    except LoopError as exc:
        log.error(str(exc))
        return 1
    log.info(f'{sc.name} finished at t = {sc.steps * sc.control_period:g} s '
             f'({node.unexpected} unexpected answers)')
    # Stay up while subscribers (a recorder) take the last messages; with exit_when_done
    # false, until stopped. Nothing of this loop can be answered now: something else is
    # publishing on its topics, and the finished state says so again.
    end = time.monotonic() + 0.5
    while node.exit_when_done is False or time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
        if node.inbox:
            node.unexpected += len(node.inbox)
            node.inbox.clear()
            log.error(f'thruster_setpoints after the closing sync ({node.unexpected} '
                      'unexpected in all)')
            node.publish(sc.steps, FINISHED)
    return 0


def main(args=None):
    """Run the vehicle until the scenario is complete (or Ctrl-C)."""
    rclpy.init(args=args)
    code = 0
    node = None
    try:
        node = VehicleNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        code = run(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    except Exception as exc:  # noqa: B902 - Ctrl-C re-raised by a C extension: see interrupted
        if interrupted(exc):
            code = 130
        elif isinstance(exc, ValueError):
            print(f'sim_vehicle: {exc}', file=sys.stderr)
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
