"""End-to-end latency wrench_cmd -> thruster_setpoints over localhost DDS, against a relay.

For each input rate (default 100, 500 and 1000 Hz, ``--duration`` seconds each) this starts,
one after the other, (a) a minimal rclpy relay node (subscribe Wrench, multiply by the
pseudoinverse of B, quantise, publish: the floor any Python node pays for DDS, serialisation
and the executor) and (b) the hybrid_allocator node exactly as ``ros2 run`` starts it, and
drives each with the same wrench stream from this process. It reports p50 / p99 latency,
dropped messages, the node process's CPU use and RSS growth, and the ratios node / relay.
Target: node p99 <= 1.5 x relay p99, no drops at 500 Hz.

Each wrench is one of K commands whose setpoint vectors are pairwise distinct (for both the
relay and the allocator), so every setpoints message is matched to the wrench that caused it
by walking the send sequence in order (ordered delivery); sends skipped are drops.

``--fault-rate HZ`` adds what a fault detector that estimates thruster efficiency does: a
second publisher in this process sends thruster_faults (Float64MultiArray, reliable +
transient local like every fault publisher: messages.LATCHED_QOS) at HZ during every slice,
each message fresh s_i in [0.3, 1] from a seeded RNG, on a timer started with the wrenches'
(at equal rates a fault message goes out beside every wrench, as from a detector in the
controller's cycle: the wrench may wait for it, and the node takes both in one wake-up).
``--fault-offset F`` starts that timer F of its period later: 0.5 puts each fault message
halfway between two wrenches, in an executor wake-up of its own, as from a detector on a
clock of its own. ``--fault-same`` sends the first state drawn in every message: the node
changes no state, so node − node0 is what the messages alone cost it (wake-ups, the take,
the parse, the echo; "faults behind" then means nothing: any message's state reproduces an
answer). ``--fault-drift D`` makes the stream an efficiency estimate: each message moves every
s_i of the one before by a normal step of deviation D (kept in [0.3, 1]), where fresh s_i
every message are the worst case (several states in a row then often give the same
setpoints: "faults behind" counts from the earliest that reproduces an answer, an upper
bound). ``--smooth`` sends the commands in order along a closed curve through all three
regions, as a controller's wrench moves, where the drawn ones jump (the allocator's
saturation pattern then mostly stays from one wrench to the next; with a drifting estimate
that is what a fault estimate costs on a vehicle). The relay has no fault input and ignores
them; a third row, node0, is the same node process in slices of their own with the
stream paused (the last state stays in force), the baseline of what the stream costs it,
printed in % of a core (issue 9's target: < 5 % at 100 Hz) and as a share of the relay's
CPU at the same rate (which scales with the machine as the stream's does). Per
rate the node's /diagnostics are read before and after: fault-state changes and their cost,
allocations (what reached the allocator) against wrenches sent and setpoints received.

Matching under changing s_i: the setpoints of a command depend on the state in force (eq.
22-23), so a setpoints vector no longer names its command by itself. The node applies fault
messages in the order sent (one reliable writer) and allocates wrenches in the order
received, so each answer is the allocation of send j under fault message k, with j and k
both non-decreasing from one answer to the next and k sent before the answer arrived; this
process recomputes those allocations with the core (fresh allocators per state: the results
do not depend on the history) and pairs each answer with the first (j, k) that reproduces it
exactly (``match``). Drops are counted exactly (sends minus answers); an answer that no
allocation reproduces is unmatched, and then no latency of that row is printed. When a slice
dropped wrenches, an answer that a later send reproduces too is counted as ambiguous (its
latency, from the earliest send, is an upper bound).

    python bench/bench_node_latency.py                  # 3 rates x 2 x 20 s: about 2.5 min
    python bench/bench_node_latency.py --duration 5 --rates 100 500
    python bench/bench_node_latency.py --rates 500 --fault-rate 1000   # issue 9's scenario
    python bench/bench_node_latency.py --rates 100 --fault-rate 100
    python bench/bench_node_latency.py --rates 100 --fault-rate 100 --fault-offset 0.5
    python bench/bench_node_latency.py --rates 100 --fault-rate 100 --fault-drift 0.01 --smooth
"""

import argparse
import bisect
from collections import OrderedDict
import itertools
import json
import math
import os
import sys
import time
from typing import NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import DEFAULT_B
from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.node import diagnostics as ros_diagnostics
from hybrid_allocator_ros.node import messages as ros_messages
from hybrid_allocator_ros.process import check_domain_id, NodeProcess, PrivateDomain
from hybrid_allocator_ros.process import ros_environment
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int16MultiArray
from std_msgs.msg import MultiArrayDimension
from std_msgs.msg import MultiArrayLayout

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config', 'hybrid_allocator.yaml')
PINV = np.linalg.pinv(DEFAULT_B)
N_THRUSTERS = DEFAULT_B.shape[1]
FULL_SCALE = 100
WARMUP = 1.0  # seconds of traffic before the measured window (discovery, caches)
DRAIN = 1.0   # seconds to wait for the last replies
FAULT_LOW = 0.3  # s_i of the fault stream in [FAULT_LOW, 1]: weak, never dead
FAULT_SEED = 9
#: Later sends an answer is compared with when a slice dropped wrenches (ambiguity check).
AMBIGUITY_SPAN = 64
#: Fault target of issue 9: a 100 Hz fault estimate costs the node < 5 % of a core.
FAULT_CPU_TARGET = 5.0
FAULT_CPU_TARGET_RATE = 100.0
#: The /diagnostics counters printed when they moved during a rate.
REJECT_KEYS = ('rejected_wrench', 'rejected_faults', 'internal_errors')


def relay_setpoints(tau):
    """Return the relay's setpoints: pseudoinverse, quantised like the allocator, clipped."""
    u = PINV @ np.asarray(tau, dtype=float)
    c = np.sign(u) * np.floor(np.abs(u) * FULL_SCALE + 0.5)
    return np.clip(c, -FULL_SCALE, FULL_SCALE).astype(int)


def run_relay():
    """Run the relay node (this script with ``--relay``) until SIGINT."""
    rclpy.init()
    node = rclpy.create_node('wrench_relay')
    layout = MultiArrayLayout(dim=[MultiArrayDimension(label='thruster', size=4, stride=4)])
    pub = node.create_publisher(Int16MultiArray, 'thruster_setpoints', 10)

    def on_wrench(msg):
        sp = relay_setpoints((msg.force.x, msg.force.y, msg.torque.z))
        pub.publish(Int16MultiArray(layout=layout, data=[int(v) for v in sp]))

    node.create_subscription(Wrench, 'wrench_cmd', on_wrench, QoSProfile(
        depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def command_table(k, seed=7, smooth=False):
    """Return k commands whose setpoints are distinct for relay and allocator alike.

    Drawn from the unit cube, so that the allocator meets all three regions (pseudoinverse,
    fixed point, outside) roughly as often as an aggressive controller makes it. ``smooth``
    (``--smooth``): k points in order along a closed curve (``smooth_curve``: one period, so
    cycling them is a periodic manoeuvre), less those whose setpoints repeat a point's before
    (so perhaps fewer than k); a wrench then keeps its saturation pattern from one command to
    the next most of the time, as a controller's does.
    """
    rng = np.random.default_rng(seed)
    alloc = HybridAllocator()
    taus, seen_node, seen_relay, regions = [], set(), set(), {}
    candidates = smooth_curve(k) if smooth else \
        (rng.uniform(-1.0, 1.0, 3) for _ in itertools.count())
    for tau in candidates:
        if len(taus) == k:
            break
        r = alloc.allocate(tau)
        a = tuple(r.setpoints.tolist())
        b = tuple(relay_setpoints(tau).tolist())
        if a in seen_node or b in seen_relay:
            continue
        seen_node.add(a)
        seen_relay.add(b)
        taus.append(tau)
        regions[r.region] = regions.get(r.region, 0) + 1
    return np.array(taus), regions


def smooth_curve(m):
    """Return m points, in order, of a closed curve through the unit cube (``command_table``).

    Surge, sway and yaw at 1, 2 and 3 cycles a period (a Lissajous curve), amplitude 0.6:
    on the paper's X about 40 % of it inside Phi_p, 25 % in the fixed-point region, 35 %
    outside Phi.
    """
    t = np.arange(m) * (2.0 * math.pi / m)
    return list(0.6 * np.stack([np.sin(t), np.sin(2.0 * t + 0.7), np.sin(3.0 * t + 1.9)],
                               axis=1))


class NodeModel:
    """What the node answers to command ``key`` with fault message ``k`` in force (k = -1: none).

    The core as the node runs it (config/hybrid_allocator.yaml: the constructor's defaults),
    one allocator per fault state, so no answer depends on the order they are asked in. The
    parameter fault_bounds of that file is all 1, so the state in force is the message's s
    (the node's element-wise minimum); a state the core refuses leaves the one before in force,
    as in the node. ``states`` is the fault stream's list, read as it grows.
    """

    def __init__(self, taus, states, cache=256):
        """Keep the commands and the fault states; allocators are built when first asked."""
        self.taus = taus
        self.states = states
        self.base = HybridAllocator()
        self.cache = cache
        self._entries = OrderedDict()

    def _entry(self, k):
        entry = self._entries.get(k)
        if entry is not None:
            self._entries.move_to_end(k)
            return entry
        if k < 0:
            alloc = self.base
        else:
            try:
                alloc = self.base.with_fault_bounds(self.states[k])
            except ValueError:
                alloc = None
        entry = (alloc, {}) if alloc is not None else self._entry(k - 1)
        self._entries[k] = entry
        if len(self._entries) > self.cache:
            self._entries.popitem(last=False)
        return entry

    def __call__(self, key, k):
        """Return the setpoints tuple of command ``key`` under fault message ``k``."""
        alloc, answers = self._entry(k)
        sp = answers.get(key)
        if sp is None:
            sp = answers[key] = tuple(alloc.allocate(self.taus[key]).setpoints_list)
        return sp


class Match(NamedTuple):
    """What :func:`match` found in one slice; the arrays have one entry per matched answer."""

    latencies: np.ndarray  # s, in answer order
    sends: np.ndarray      # the send each was paired with
    faults: np.ndarray     # the fault message in force (the first that reproduces it)
    ambiguous: np.ndarray  # True: a later send reproduces it too (only checked with drops)
    behind: np.ndarray     # fault messages sent before its wrench, not in force at it
    drops: int             # sends no answer was paired with
    unknown: int           # answers no send reproduces
    sent: int
    k_end: int             # fault message in force at the last matched answer (or k_start)


def match(sends, keys, received, expect, faults=None, k_start=-1, span=AMBIGUITY_SPAN):
    """Pair answers with sends in order: the first (send j, fault message k) that reproduces one.

    ``sends``: send times of the slice's wrenches, ``keys``: their commands; ``received``:
    (arrival time, setpoints tuple) in arrival order; ``expect(key, k)``: the setpoints of
    command ``key`` with fault message ``k`` in force (-1: none yet); ``faults``: send times of
    the fault messages so far (ascending; None for a target that ignores them: k stays
    ``k_start``). j and k never decrease from one answer to the next (the target handles each
    topic in order), j is sent and k too before the answer arrives; the smallest such k is
    taken, so k_end bounds the next slice's from below. Drops are exact whatever the pairing:
    every answer is one send's. With drops, an answer that a later send (up to ``span`` on,
    sent before it arrived) reproduces under the same window of k is counted ambiguous.
    """
    n = len(sends)
    pairs = []  # (answer, send, k, k_lo at the time)
    unknown = 0
    j, k_lo = 0, k_start
    for i, (t_recv, data) in enumerate(received):
        k_hi = k_lo if faults is None else max(k_lo, bisect.bisect_left(faults, t_recv) - 1)
        jj, k = j, None
        while jj < n and sends[jj] < t_recv:
            k = _state_reproducing(expect, keys[jj], data, k_lo, k_hi)
            if k is not None:
                break
            jj += 1
        if k is None:
            unknown += 1
            continue
        pairs.append((i, jj, k, k_lo))
        j, k_lo = jj + 1, k
    drops = n - len(pairs)
    ambiguous = np.zeros(len(pairs), dtype=bool)
    if drops:
        for p, (i, jj, _, lo) in enumerate(pairs):
            t_recv, data = received[i]
            hi = lo if faults is None else max(lo, bisect.bisect_left(faults, t_recv) - 1)
            for alt in range(jj + 1, min(n, jj + 1 + span)):
                if sends[alt] >= t_recv:
                    break
                if _state_reproducing(expect, keys[alt], data, lo, hi) is not None:
                    ambiguous[p] = True
                    break
    latencies = np.array([received[i][0] - sends[jj] for i, jj, _, _ in pairs], dtype=float)
    paired = np.array([jj for _, jj, _, _ in pairs], dtype=int)
    in_force = np.array([k for _, _, k, _ in pairs], dtype=int)
    if faults is None:
        behind = np.zeros(len(pairs), dtype=int)
    else:
        behind = np.array([bisect.bisect_left(faults, sends[jj]) - 1 - k
                           for _, jj, k, _ in pairs], dtype=int)
    return Match(latencies, paired, in_force, ambiguous, behind, drops, unknown, n, k_lo)


def _state_reproducing(expect, key, data, k_lo, k_hi):
    """Return the first k in k_lo..k_hi under which command ``key`` gives ``data``, else None."""
    for k in range(k_lo, k_hi + 1):
        if expect(key, k) == data:
            return k
    return None


def proc_cpu_seconds(pid):
    """Return user + system CPU seconds of a process (from /proc)."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def proc_rss_kib(pid):
    """Return the resident set size of a process in KiB."""
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    return 0


class FaultStream:
    """The fault detector's side: fresh s_i for every message, and when each was sent.

    ``states[k]`` and ``sent[k]`` (perf_counter) of message k, over all slices of one target:
    the node keeps the last state in force from one slice to the next. ``offset``: where in
    the wrenches' cycle the messages go out, in periods of the stream (``--fault-offset``);
    ``same``: every message carries the first state drawn (``--fault-same``); ``drift``: each
    message moves every s_i of the one before by a normal step of that deviation, kept in
    [low, 1] (``--fault-drift``: an efficiency estimate), the first drawn as without it.
    """

    def __init__(self, n=N_THRUSTERS, seed=FAULT_SEED, low=FAULT_LOW, offset=0.0, same=False,
                 drift=0.0):
        """Seed the RNG; nothing is drawn yet."""
        self.n = n
        self.low = low
        self.offset = offset
        self.same = same
        self.drift = drift
        self.rng = np.random.default_rng(seed)
        self.states = []
        self.sent = []

    def next_payload(self):
        """Draw the next state and return its message as CDR bytes (recorded when sent)."""
        if self.same and self.states:
            s = self.states[0]
        elif self.drift and self.states:
            s = np.clip(self.states[-1] + self.rng.normal(0.0, self.drift, self.n),
                        self.low, 1.0)
        else:
            s = self.rng.uniform(self.low, 1.0, self.n)
        self.states.append(s)
        return ros_messages.thruster_array_cdr(s.tolist())


class Driver:
    """This process's side: publish wrenches on a timer, time-stamp the setpoints.

    One thread and the C++ events executor: the harness must not be the bottleneck at 1 kHz
    (rclpy's default executor costs a few hundred microseconds a callback, and a second
    thread would fight the first for the GIL). Both targets run the default executor, as
    ros2 run does. With a FaultStream it publishes thruster_faults on a second timer, and it
    keeps the target's last /diagnostics message (the node's).
    """

    def __init__(self, domain_id, name='latency_driver', faults=None):
        """Create the publishers and subscriptions in a private context."""
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.pub = self.node.create_publisher(Wrench, 'wrench_cmd', 10)
        self.faults = faults
        self.fault_pub = None if faults is None else self.node.create_publisher(
            Float64MultiArray, ros_messages.FAULTS_TOPIC, ros_messages.LATCHED_QOS)
        self.received = []
        self.node.create_subscription(
            Int16MultiArray, 'thruster_setpoints',
            lambda m: self.received.append((time.perf_counter(), tuple(m.data))), 1000)
        self.diagnostics = None  # (stamp in s, {key: value}) of the last status
        if faults is not None:
            self.node.create_subscription(DiagnosticArray, ros_messages.DIAGNOSTICS_TOPIC,
                                          self._on_diagnostics, ros_messages.OUTPUT_QOS)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name == ros_diagnostics.STATUS_NAME:
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                self.diagnostics = (stamp, {kv.key: kv.value for kv in status.values})

    def spin_for(self, seconds):
        """Process callbacks for ``seconds``."""
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def wait_matched(self, timeout=20.0, faults=False):
        """Wait until the target's subscription(s) and publisher are discovered."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (self.pub.get_subscription_count() >= 1
                    and self.node.count_publishers('thruster_setpoints') >= 1
                    and (not faults or self.fault_pub.get_subscription_count() >= 1)):
                return True
            self.spin_for(0.05)
        return False

    def wait_diagnostics(self, after, timeout=5.0):
        """Return the values of the first status stamped after ``after`` (time.time()), or None."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.diagnostics is not None and self.diagnostics[0] > after:
                return self.diagnostics[1]
            self.spin_for(0.05)
        return None

    def drive(self, taus, rate, seconds, fault_rate=0.0):
        """Publish ``rate`` wrenches a second for ``seconds``; return (send times, keys).

        With ``fault_rate`` a second timer publishes the fault stream meanwhile, started
        the stream's offset (a share of its period) after the wrenches' timer.
        """
        n = int(round(rate * seconds))
        sends = np.empty(n)
        keys = np.arange(n) % len(taus)
        msgs = []
        for tau in taus:
            m = Wrench()
            m.force.x, m.force.y, m.torque.z = (float(v) for v in tau)
            msgs.append(m)
        done = Future()
        count = [0]
        timers = []

        def tick():
            i = count[0]
            if i >= n:
                for t in timers:
                    t.cancel()
                if not done.done():
                    done.set_result(True)
                return
            sends[i] = time.perf_counter()
            self.pub.publish(msgs[keys[i]])
            count[0] = i + 1

        stream = self.faults
        payload = [stream.next_payload()] if fault_rate > 0 else None

        def fault_tick():
            # Time-stamped before the publish, as the wrenches: a state is never credited
            # with being in force before it was sent.
            stream.sent.append(time.perf_counter())
            self.fault_pub.publish(payload[0])
            payload[0] = stream.next_payload()

        def start_faults():
            starter.cancel()
            if not done.done():
                timers.append(self.node.create_timer(1.0 / fault_rate, fault_tick))

        timers.append(self.node.create_timer(1.0 / rate, tick))
        if fault_rate > 0 and stream.offset > 0:
            starter = self.node.create_timer(stream.offset / fault_rate, start_faults)
            timers.append(starter)
        elif fault_rate > 0:
            timers.append(self.node.create_timer(1.0 / fault_rate, fault_tick))
        self.executor.spin_until_future_complete(done, timeout_sec=seconds * 3 + 5)
        for t in timers:
            self.node.destroy_timer(t)
        if stream is not None:
            # The state drawn for the next message was not sent.
            del stream.states[len(stream.sent):]
        if count[0] < n:
            raise RuntimeError(f'sent only {count[0]} of {n} wrenches')
        return sends, keys

    def close(self):
        """Shut the context down."""
        self.node.destroy_node()
        self.context.try_shutdown()


class Target:
    """One process under test (relay or node) in a DDS domain of its own, and its driver.

    ``expect``: the target's answer to a command under a fault message (see ``match``); the
    node follows the fault stream, the relay does not.
    """

    def __init__(self, name, domain_id, log_dir, expect, faults=None):
        """Start the process and connect a Driver to it."""
        self.name = name
        self.expect = expect
        self.follows_faults = name == 'node'
        self.k = -1  # fault message in force at the last matched answer
        env = ros_environment(domain_id=domain_id)
        log = os.path.join(log_dir, f'{name}.log')
        if name == 'node':
            self.proc = NodeProcess('hybrid_allocator', ros_args=[
                '--params-file', CONFIG, '-p', 'input_timeout:=0.0'], env=env, log_path=log)
        else:
            self.proc = NodeProcess(sys.executable, args=[os.path.abspath(__file__), '--relay'],
                                    env=env, log_path=log)
        self.proc.start()
        self.driver = Driver(domain_id, f'latency_driver_{name}', faults)
        if not self.driver.wait_matched(faults=faults is not None and self.follows_faults):
            self.close()
            raise RuntimeError(f'{name} was not discovered')
        self.driver.spin_for(0.5)
        self.pid = self.proc.proc.pid

    def segment(self, taus, rate, seconds, fault_rate=0.0):
        """Drive one segment; return (Match, cpu s, wall s, fault messages sent)."""
        self.driver.received.clear()
        stream = self.driver.faults
        faults0 = 0 if stream is None else len(stream.sent)
        cpu0, wall0 = proc_cpu_seconds(self.pid), time.perf_counter()
        sends, keys = self.driver.drive(taus, rate, seconds, fault_rate)
        cpu1, wall1 = proc_cpu_seconds(self.pid), time.perf_counter()
        # Collect this segment's last replies before the other target's turn, while this
        # driver still time-stamps them as they arrive.
        self.driver.spin_for(DRAIN)
        faults = stream.sent if stream is not None and self.follows_faults else None
        m = match(sends, keys, list(self.driver.received), self.expect, faults, self.k)
        self.k = m.k_end
        sent_faults = 0 if stream is None else len(stream.sent) - faults0
        return m, cpu1 - cpu0, wall1 - wall0, sent_faults

    def close(self):
        """Stop the driver and the process; return whether the process was still alive."""
        alive = self.proc.running()
        self.driver.close()
        self.proc.stop()
        return alive


def measure(rows, rate, seconds, segments, taus):
    """Alternate the rows in ``segments`` slices of ``seconds``; return one dict each.

    A row is (name, Target, fault rate): node0 shares the node's process with the fault
    stream paused. Interleaving spreads whatever else the machine does over all rows alike.
    Returns (the dicts, diagnostics): with a fault stream, the node's /diagnostics values
    before and after the rate and what this process counted meanwhile (warm-up included),
    else None.
    """
    acc = {name: {'lat': [], 'behind': [], 'drops': 0, 'unknown': 0, 'ambiguous': 0, 'sent': 0,
                  'faults': 0, 'cpu': 0.0, 'wall': 0.0} for name, _, _ in rows}
    node = next((t for _, t, _ in rows if t.follows_faults), None)
    counted = {'sent': 0, 'answers': 0, 'faults': 0}
    diag0 = None
    if node is not None and node.driver.faults is not None:
        diag0 = node.driver.wait_diagnostics(time.time())

    def run(target, fault_rate, seconds):
        m, cpu, wall, nf = target.segment(taus, rate, seconds, fault_rate)
        if target is node:
            counted['sent'] += m.sent
            counted['answers'] += m.sent - m.drops + m.unknown
            counted['faults'] += nf
        return m, cpu, wall, nf

    rss0 = {}
    for name, t, fault_rate in rows:
        run(t, fault_rate, WARMUP)
        rss0[name] = proc_rss_kib(t.pid)
    for k in range(segments):
        order = rows if k % 2 == 0 else rows[::-1]
        for name, t, fault_rate in order:
            m, cpu, wall, nf = run(t, fault_rate, seconds / segments)
            a = acc[name]
            a['lat'].append(m.latencies)
            a['behind'].append(m.behind)
            a['drops'] += m.drops
            a['unknown'] += m.unknown
            a['ambiguous'] += int(m.ambiguous.sum())
            a['sent'] += m.sent
            a['faults'] += nf
            a['cpu'] += cpu
            a['wall'] += wall
    results = []
    for name, t, fault_rate in rows:
        a = acc[name]
        ms = np.concatenate(a['lat']) * 1e3
        behind = np.concatenate(a['behind'])
        # An unmatched answer means the pairing is wrong somewhere: no latency is trusted.
        trusted = len(ms) and not a['unknown']
        results.append({
            'target': name, 'rate_hz': rate, 'fault_rate_hz': fault_rate, 'seconds': seconds,
            'segments': segments, 'sent': a['sent'], 'received': int(len(ms)),
            'drops': a['drops'], 'unknown': a['unknown'], 'ambiguous': a['ambiguous'],
            'faults_sent': a['faults'],
            'p50_ms': float(np.percentile(ms, 50)) if trusted else math.nan,
            'p99_ms': float(np.percentile(ms, 99)) if trusted else math.nan,
            'max_ms': float(np.max(ms)) if trusted else math.nan,
            'faults_behind_p99': float(np.percentile(behind, 99)) if trusted else math.nan,
            'faults_behind_max': int(np.max(behind)) if trusted else None,
            'cpu_percent': 100.0 * a['cpu'] / a['wall'],
            'rss_start_kib': rss0[name],
            'rss_growth_kib': proc_rss_kib(t.pid) - rss0[name],
            'survived': t.proc.running(),
        })
    diagnostics = None
    if diag0 is not None:
        diagnostics = {'before': diag0, 'after': node.driver.wait_diagnostics(time.time()),
                       'counted': counted}
    return results, diagnostics


def diagnostics_summary(diag):
    """Return the per-rate figures of the node's /diagnostics (deltas where they are counters).

    fault_state_ms_max is since start-up; the ms values carry the node's 3 significant digits.
    """
    before, after, counted = diag['before'], diag['after'], diag['counted']
    if before is None or after is None:
        return {'error': 'no /diagnostics from the node'}

    def delta(key, cast=int):
        return cast(after[key]) - cast(before[key])

    return {
        'wrenches_sent': counted['sent'], 'allocations': delta('allocations'),
        'answers_received': counted['answers'], 'faults_sent': counted['faults'],
        'fault_state_changes': delta('fault_state_changes'),
        'fault_state_ms_total': delta('fault_state_ms_total', float),
        'fault_state_ms_last': float(after['fault_state_ms_last']),
        'fault_state_ms_max_since_start': float(after['fault_state_ms_max']),
        'fault_messages': delta('fault_messages'),
        'fault_message_ms_total': delta('fault_message_ms_total', float),
        'rejected_wrench': delta('rejected_wrench'), 'rejected_faults': delta('rejected_faults'),
        'internal_errors': delta('internal_errors'),
    }


def row_line(r):
    """Return a row of the table (latencies only where every answer was matched)."""
    if r['unknown'] or not r['received']:
        lat = f'{"-":>7} {"-":>7} {"-":>7}'
    else:
        lat = f'{r["p50_ms"]:>7.3f} {r["p99_ms"]:>7.3f} {r["max_ms"]:>7.2f}'
    return (f'{r["target"]:<6} {r["rate_hz"]:>6g} {r["sent"]:>6} {r["drops"]:>5} {lat} '
            f'{r["cpu_percent"]:>6.1f} {r["rss_start_kib"] / 1024:>8.1f} '
            f'{r["rss_growth_kib"]:>8}' + ('' if r['survived'] else '  DIED')
            + (f'  UNMATCHED {r["unknown"]} answers: no latency' if r['unknown'] else '')
            + (f'  ambiguous={r["ambiguous"]}' if r['ambiguous'] else ''))


def main(argv=None):
    """Run the benchmark and print the table and the ratios."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--duration', type=float, default=20.0,
                        help='measured seconds per rate and target (default 20)')
    parser.add_argument('--segments', type=int, default=4,
                        help='slices per rate, alternating relay and node (default 4)')
    parser.add_argument('--rates', type=float, nargs='+', default=[100.0, 500.0, 1000.0])
    parser.add_argument('--fault-rate', type=float, default=0.0, metavar='HZ',
                        help='thruster_faults messages a second, fresh s_i in [0.3, 1] each '
                        '(default 0: none); adds the row node0, the node with them paused')
    parser.add_argument('--fault-offset', type=float, default=0.0, metavar='F',
                        help='the fault messages go out F of their period after the wrenches '
                        '(0 <= F < 1; default 0: beside them, as from a detector in the '
                        "controller's cycle; 0.5: halfway between, each in a wake-up of its own)")
    parser.add_argument('--fault-same', action='store_true',
                        help='every fault message the same s_i: the node changes no state, '
                        'so node - node0 is what the messages alone cost it')
    parser.add_argument('--fault-drift', type=float, default=0.0, metavar='D',
                        help='each fault message moves every s_i of the one before by a normal '
                        'step of deviation D, kept in [0.3, 1] (an efficiency estimate; '
                        'default 0: fresh s_i every message)')
    parser.add_argument('--commands', type=int, default=64,
                        help='distinct commands cycled through (default 64)')
    parser.add_argument('--smooth', action='store_true',
                        help='the commands in order along a closed curve through all three '
                        "regions, as a controller's (default: drawn from the cube)")
    parser.add_argument('--json', help='also write the figures to this file')
    parser.add_argument('--log-dir', default=os.path.join(ROOT, 'out', 'bench_node_latency'))
    parser.add_argument('--relay', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.relay:
        return run_relay()
    if args.fault_rate < 0:
        parser.error('--fault-rate must be >= 0')
    if not 0.0 <= args.fault_offset < 1.0:
        parser.error('--fault-offset must be in [0, 1)')
    if not 0.0 <= args.fault_drift <= 1.0:
        parser.error('--fault-drift must be in [0, 1]')
    if args.fault_drift and args.fault_same:
        parser.error('--fault-drift and --fault-same exclude each other')
    os.makedirs(args.log_dir, exist_ok=True)
    # The relay in the caller's domain (else a private one), the node in a private domain of its
    # own, held until this process exits (domain + 100 could exceed the 0..101 Fast DDS allows).
    if 'ROS_DOMAIN_ID' in os.environ:
        domain_id = check_domain_id(os.environ['ROS_DOMAIN_ID'])
    else:
        domain_id = PrivateDomain().acquire().domain_id
    node_domain = PrivateDomain(avoid=str(domain_id)).acquire().domain_id
    taus, regions = command_table(args.commands, smooth=args.smooth)
    relay_answers = [tuple(relay_setpoints(t).tolist()) for t in taus]
    fr = args.fault_rate
    print(f'{len(taus)} commands{" along a curve" if args.smooth else ""}, allocator regions '
          f'{regions}; domains {domain_id} (relay), '
          f'{node_domain} (node); {args.duration:g} s per rate and target in '
          f'{args.segments} alternating slices'
          + (f'; thruster_faults at {fr:g} Hz, s_i in [{FAULT_LOW:g}, 1] (seed {FAULT_SEED}), '
             f'{args.fault_offset:g} of a period after the wrenches'
             + (', all the same state' if args.fault_same else '')
             + (f', drifting by {args.fault_drift:g} a message' if args.fault_drift else '')
             + ', node0 = the node with them paused' if fr else ''), flush=True)
    header = (f'{"target":<6} {"rate":>6} {"sent":>6} {"drops":>5} {"p50 ms":>7} '
              f'{"p99 ms":>7} {"max ms":>7} {"CPU %":>6} {"RSS MiB":>8} {"dRSS KiB":>8}')
    print(header, flush=True)
    targets = []
    results = []
    diags = {}
    try:
        # Both drivers publish the same stream (the relay's to nobody): the same harness load.
        relay = Target('relay', domain_id, args.log_dir, lambda key, k: relay_answers[key],
                       FaultStream(offset=args.fault_offset, same=args.fault_same,
                                   drift=args.fault_drift) if fr else None)
        targets.append(relay)
        stream = FaultStream(offset=args.fault_offset, same=args.fault_same,
                             drift=args.fault_drift) if fr else None
        node = Target('node', node_domain, args.log_dir,
                      NodeModel(taus, stream.states if fr else []), stream)
        targets.append(node)
        rows = [('relay', relay, fr), ('node', node, fr)] + ([('node0', node, 0.0)] if fr else [])
        for rate in args.rates:
            rate_results, diag = measure(rows, rate, args.duration, args.segments, taus)
            for r in rate_results:
                results.append(r)
                print(row_line(r), flush=True)
            if diag is not None:
                diags[rate] = diagnostics_summary(diag)
    finally:
        for t in targets:
            t.close()
    print('\nnode / relay:')
    ok = True
    for rate in args.rates:
        relay = next(r for r in results if r['target'] == 'relay' and r['rate_hz'] == rate)
        node = next(r for r in results if r['target'] == 'node' and r['rate_hz'] == rate)
        if relay['unknown'] or node['unknown']:
            print(f'  {rate:>6g} Hz: answers that match no wrench: no ratios')
            ok = False
            continue
        ratio50 = node['p50_ms'] / relay['p50_ms']
        ratio99 = node['p99_ms'] / relay['p99_ms']
        verdict = ('meets' if ratio99 <= 1.5 else 'misses') + ' the 1.5x p99 target'
        if rate == 500 and node['drops']:
            verdict += '; DROPS at 500 Hz'
            ok = False
        ok = ok and ratio99 <= 1.5
        print(f'  {rate:>6g} Hz: p50 x{ratio50:.2f}, p99 x{ratio99:.2f} ({verdict}), '
              f'CPU x{node["cpu_percent"] / max(relay["cpu_percent"], 1e-9):.2f}, '
              f'drops {node["drops"]} vs {relay["drops"]}')
    if fr:
        ok = fault_report(args.rates, results, diags, fr, same=args.fault_same) and ok
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'results': results, 'diagnostics': {str(k): v for k, v in diags.items()}}
                      if fr else results, f, indent=2)
    return 0 if ok else 1


def fault_report(rates, results, diags, fault_rate, same=False):
    """Print what the fault stream costs the node (node against node0) and its diagnostics.

    ``same`` (--fault-same): every message's state reproduces every answer, so no count of
    faults behind is printed.
    """
    print(f'\nfault stream at {fault_rate:g} Hz: node (stream on) / node0 (paused), same process:')
    ok = True
    for rate in rates:
        node = next(r for r in results if r['target'] == 'node' and r['rate_hz'] == rate)
        node0 = next(r for r in results if r['target'] == 'node0' and r['rate_hz'] == rate)
        cost = node['cpu_percent'] - node0['cpu_percent']
        relay = next(r for r in results if r['target'] == 'relay' and r['rate_hz'] == rate)
        # The relay's own CPU at this rate scales with the machine as the stream's does.
        line = (f'  {rate:>6g} Hz: CPU {cost:+.1f} % of a core '
                f'({cost / max(relay["cpu_percent"], 1e-9):.2f} of the relay\'s)')
        if fault_rate <= FAULT_CPU_TARGET_RATE:
            # A node that dropped wrenches did less work than it was given: no verdict.
            answered = not (node['drops'] or node0['drops'])
            met = answered and cost < FAULT_CPU_TARGET
            ok = ok and met
            verdict = ('meets' if met else 'misses') if answered else 'not judged: drops'
            line += f" ({verdict} issue 9's < {FAULT_CPU_TARGET:g} % for " \
                f'{FAULT_CPU_TARGET_RATE:g} Hz)'
        if node['unknown'] or node0['unknown']:
            line += ', answers that match no wrench: no latency ratios'
            ok = False
        else:
            line += (f', p50 x{node["p50_ms"] / node0["p50_ms"]:.2f}, '
                     f'p99 x{node["p99_ms"] / node0["p99_ms"]:.2f}, faults behind at a wrench ')
            line += ('not counted (one state)' if same else
                     f'p99 {node["faults_behind_p99"]:g} max {node["faults_behind_max"]}')
        line += f', drops {node["drops"]} vs {node0["drops"]}'
        if node['drops'] or node0['drops']:
            line += ' (DROPS under the fault stream)'
            ok = False
        print(line)
        d = diags.get(rate)
        if d is None or 'error' in d:
            print('          /diagnostics: ' + ('not read' if d is None else d['error']))
            ok = False
            continue
        print(f'          /diagnostics over the rate: fault_state_changes '
              f'{d["fault_state_changes"]} of {d["faults_sent"]} messages sent, '
              f'fault_state_ms total {d["fault_state_ms_total"]:.3g} (mean '
              f'{d["fault_state_ms_total"] / max(d["fault_state_changes"], 1):.3g}), last '
              f'{d["fault_state_ms_last"]:.3g}, max {d["fault_state_ms_max_since_start"]:.3g} '
              f'(since start); the whole fault message (in its own wake-up) mean '
              f'{d["fault_message_ms_total"] / max(d["fault_messages"], 1):.3g} ms over '
              f'{d["fault_messages"]}; allocations {d["allocations"]} of {d["wrenches_sent"]} '
              f'wrenches sent, {d["answers_received"]} answers received'
              + ''.join(f', {k} {d[k]}' for k in REJECT_KEYS if d[k]))
    return ok


if __name__ == '__main__':
    sys.exit(main())
