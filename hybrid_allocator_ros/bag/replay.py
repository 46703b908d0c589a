"""
``replay_bag``: replay a rosbag2 bag through the hybrid_allocator node and check its setpoints.

    replay_bag INPUT_BAG --output OUTPUT_BAG [--compare GOLDEN_BAG] [--params-file FILE]
               [--rate R] [--remap FROM:=TO ...] [--topic-prefix NS] [--plot PNG]
               [--json FILE] [--offline] [--no-pipeline]

The input bag's ``wrench_cmd`` and ``thruster_faults`` messages are published to the node in
recorded order, in lock-step (each input waits for its effect, see lockstep.py), so the output is
the same at any ``--rate``. Without ``--rate`` the wrenches between two barriers (fault messages,
rejected wrenches) are pipelined, matched to their answers by count: the same bytes, faster.
``--offline`` runs the node's mapping in process instead (bag/offline.py: the core and the
node's own conversion functions, no DDS), labelled as such: a fast first check that does not
exercise the node. OUTPUT_BAG receives copies of the inputs and every
``thruster_setpoints``, ``thruster_demands``, ``wrench_achieved`` and ``thruster_faults_in_force``
message the node published, each stamped with the log time of the input that caused it.

Exit status: 0 success (and agreement with GOLDEN_BAG; every stored message replayed once),
1 regression (setpoints differ, or the node died, was stopped or stopped answering mid-run, or
a tuning message did not come: the partial output is removed), 2 bad usage or bad input
(missing/corrupt bag, no wrench topic, wrong message types, a count that disagrees with the
storage, existing output path, a domain id outside 0..101, a node that does not start),
130 interrupted (SIGINT, SIGTERM, SIGHUP: the node is stopped, partial output and log removed).
``--json FILE`` writes the result (schema in docs/bag_replay.md) for every exit status but 130.
"""

import argparse
from collections import deque
import contextlib
import json
import math
import os
import signal
import sys
import tempfile
import time
from typing import NamedTuple

import yaml

from . import bagio
from .bagio import BagError, FLOAT64_ARRAY, INT16_ARRAY, WRENCH
from .compare import accepts_wrench, Comparison, GoldenStream, Group
from .lockstep import Answer, LockstepClient, Outcome, PIPELINE_WINDOW, ReplayFailure
from .reader import open_input_bag
from .topics import TopicMap
from ..node.messages import (ACHIEVED_TOPIC, DEMANDS_TOPIC, FAULTS_IN_FORCE_TOPIC,
                             FAULTS_TOPIC, SETPOINTS_TOPIC, WRENCH_QOS, WRENCH_TOPIC)
from ..process import (check_domain_id, interrupted, NodeProcess, NoPrivateDomain,
                       PrivateDomain, ros_environment, signals_as_exceptions)

EXIT_OK, EXIT_REGRESSION, EXIT_USAGE = 0, 1, 2

#: Tuning topics the node publishes with every setpoints message (when publish_tuning is on).
TUNING_TOPICS = {DEMANDS_TOPIC: FLOAT64_ARRAY, ACHIEVED_TOPIC: WRENCH}

PROG = 'replay_bag'

#: rmw_fastrtps reads its publication mode (SYNCHRONOUS, ASYNCHRONOUS) from this variable.
PUBLICATION_MODE_ENV = 'RMW_FASTRTPS_PUBLICATION_MODE'

NODE_RUNNING_HELP = """\
with --node-running:
  The running node's state carries over. The last thruster_faults message it received
  (from an earlier replay too) stays in force until the bag's first one, and its own
  parameters apply (fault_bounds, input_timeout, QoS). replay_bag warns about each
  difference from a freshly started node. Start the node as replay_bag starts its own:

    ros2 run hybrid_allocator_ros hybrid_allocator --ros-args \\
      -p input_timeout:=0.0 -p batch_outputs:=true \\
      -p qos_overrides./wrench_cmd.subscription.reliability:=reliable

  input_timeout:=0.0 turns the watchdog off, so a pause of the replay (a loaded machine)
  adds no zero setpoints (keep the watchdog when replaying with --rate 1); a reliable
  wrench_cmd subscription loses no command (the node's default is best effort).
  Without --rate the replay keeps up to 10 wrenches in flight (the node's default
  wrench_cmd queue depth; DDS does not tell a running node's depth): give
  --no-pipeline if the node was started with a shallower queue.
"""


class UsageError(Exception):
    """Bad command line or bad input: exit status 2."""


def build_parser():
    """Return the argument parser (also used for the documentation)."""
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Replay a rosbag2 bag (wrench_cmd, thruster_faults) through the\n'
        'hybrid_allocator node in lock-step, record its setpoints and optionally compare\n'
        'them with a golden bag. Exit 0: ok/agree, 1: regression, 2: bad usage or input,\n'
        '130: interrupted (SIGINT/SIGTERM/SIGHUP; nothing left behind).',
        epilog=NODE_RUNNING_HELP)
    p.add_argument('input', metavar='INPUT_BAG', help='rosbag2 directory (sqlite3 or mcap)')
    p.add_argument('--output', '-o', required=True, metavar='OUTPUT_BAG',
                   help='bag directory to create (must not exist)')
    p.add_argument('--compare', metavar='GOLDEN_BAG',
                   help='bag holding the expected thruster_setpoints (may be INPUT_BAG itself)')
    p.add_argument('--tolerance', type=int, default=0, metavar='STEPS',
                   help='allowed |new - golden| per thruster in setpoint steps (default 0)')
    p.add_argument('--params-file', metavar='FILE',
                   help="ROS parameter file for the node (default: the node's defaults)")
    p.add_argument('--rate', type=float, metavar='R',
                   help='pace inputs by their recorded timestamps at R x real time (1: real '
                   'time, keeps the watchdog); default: as fast as lock-step allows, with the '
                   'watchdog (input_timeout) disabled')
    p.add_argument('--remap', action='append', default=[], metavar='FROM:=TO',
                   help='map a bag topic onto a node topic, e.g. /rov/wrench_cmd:=wrench_cmd '
                   '(repeatable; applied to INPUT_BAG and GOLDEN_BAG)')
    p.add_argument('--topic-prefix', metavar='NS',
                   help='strip this namespace from bag topics (/rov/wrench_cmd -> /wrench_cmd)')
    p.add_argument('--namespace', default='/', metavar='NS',
                   help="namespace of the node's topics (default /)")
    p.add_argument('--node-running', action='store_true',
                   help='use a hybrid_allocator node already running (in this ROS_DOMAIN_ID) '
                   'instead of starting one; see "with --node-running" below')
    p.add_argument('--domain-id', metavar='ID',
                   help='ROS_DOMAIN_ID for the started node and the replay (default: a '
                   'private domain, never $ROS_DOMAIN_ID; with --node-running: $ROS_DOMAIN_ID)')
    p.add_argument('--storage', choices=sorted(bagio.STORAGES), default='mcap',
                   help='storage format of OUTPUT_BAG (default mcap, as in Jazzy)')
    p.add_argument('--plot', metavar='PNG',
                   help='with --compare: plot golden and new setpoints per thruster')
    p.add_argument('--timeout', type=float, default=10.0, metavar='S',
                   help='seconds to wait for the node to start or answer (default 10)')
    p.add_argument('--reject-wait', type=float, default=0.3, metavar='S',
                   help='seconds to confirm that an invalid wrench (NaN/inf) gets no output')
    p.add_argument('--node-log', metavar='FILE',
                   help="write the started node's output here (default: shown on failure)")
    p.add_argument('--quiet', '-q', action='store_true', help='no progress on stderr')
    p.add_argument('--json', metavar='FILE',
                   help='write the result as JSON (also for exit 1 and 2)')
    p.add_argument('--offline', action='store_true',
                   help="no node, no DDS: the allocation core and the node's own conversion "
                   'functions in process (a fast first check; does NOT exercise the node)')
    p.add_argument('--no-pipeline', action='store_true',
                   help='plain lock-step (one wrench at a time) instead of pipelining the '
                   'wrenches between barriers (same output, slower)')
    p.add_argument('--setpoints-only', action='store_true',
                   help='record and await thruster_setpoints (and the fault-state echo) only, '
                   'not the tuning topics thruster_demands and wrench_achieved: the node then '
                   'publishes one message per wrench instead of three, so the replay is '
                   'faster. --compare checks setpoints either way; the output bag then has '
                   'no tuning topics (not a golden for a full replay)')
    return p


def _fail(message):
    print(f'{PROG}: error: {message}', file=sys.stderr)


class Progress:
    """Progress lines on stderr, at most one every ``period`` seconds."""

    def __init__(self, total, quiet=False, period=2.0):
        self.total = total
        self.quiet = quiet
        self.period = period
        self.start = time.monotonic()
        self.last = self.start

    def update(self, done, force=False):
        """Report ``done`` wrench messages replayed so far."""
        now = time.monotonic()
        if self.quiet or (not force and now - self.last < self.period):
            return
        self.last = now
        rate = done / max(now - self.start, 1e-9)
        pct = f' ({100.0 * done / self.total:.1f} %)' if self.total else ''
        print(f'{PROG}: {done}/{self.total} wrench messages{pct}, {rate:.0f} msg/s',
              file=sys.stderr, flush=True)


def _check_params_file(path):
    from ..node.parameters import file_sections, FILE_KEYS
    if not os.path.isfile(path):
        raise UsageError(f'{path}: parameter file not found')
    try:
        sections = file_sections(path)
    except (OSError, yaml.YAMLError, ValueError) as exc:
        raise UsageError(f'{path}: not a readable YAML parameter file ({exc})') from exc
    if not sections:
        # The node would start with its defaults: a replay of them is not what was asked.
        raise UsageError(f'{path}: no parameters for the node (expected a section keyed one '
                         f'of {", ".join(FILE_KEYS)} with ros__parameters)')


def _types(bag):
    return {name: info.msgtype for name, info in bag.topics.items()}


def _resolve_input(bag, tmap, path):
    types = _types(bag)
    try:
        wrench = tmap.find(types, WRENCH_TOPIC)
        faults = tmap.find(types, FAULTS_TOPIC)
    except ValueError as exc:
        raise UsageError(f'{path}: {exc}') from exc
    if wrench is None:
        raise UsageError(f'{path}: no wrench topic (looked for a topic mapping to '
                         f'{tmap.node_topic(WRENCH_TOPIC)}; bag has {sorted(types)}; '
                         'see --remap / --topic-prefix)')
    if types[wrench] != WRENCH:
        raise UsageError(f'{path}: topic {wrench} is {types[wrench]}, expected {WRENCH}')
    if faults is not None and types[faults] != FLOAT64_ARRAY:
        raise UsageError(f'{path}: topic {faults} is {types[faults]}, expected {FLOAT64_ARRAY}')
    if bag.topics[wrench].count == 0:
        raise UsageError(f'{path}: topic {wrench} holds no messages')
    return wrench, faults


def _resolve_golden(bag, tmap, path):
    types = _types(bag)
    try:
        setpoints = tmap.find(types, SETPOINTS_TOPIC)
        wrench = tmap.find(types, WRENCH_TOPIC)
    except ValueError as exc:
        raise UsageError(f'{path}: {exc}') from exc
    if setpoints is None:
        raise UsageError(f'{path}: golden has no setpoints topic (looked for a topic mapping '
                         f'to {tmap.node_topic(SETPOINTS_TOPIC)}; bag has {sorted(types)})')
    if types[setpoints] != INT16_ARRAY:
        raise UsageError(f'{path}: topic {setpoints} is {types[setpoints]}, '
                         f'expected {INT16_ARRAY}')
    if wrench is not None and types[wrench] != WRENCH:
        raise UsageError(f'{path}: topic {wrench} is {types[wrench]}, expected {WRENCH}')
    return setpoints, wrench


def _node_ros_args(args, tmap):
    ros_args = []
    if args.namespace.strip('/'):
        ros_args += ['-r', f'__ns:=/{args.namespace.strip("/")}']
    if args.params_file:
        ros_args += ['--params-file', os.path.abspath(args.params_file)]
    if args.rate is None:
        # Lock-step at full speed has no meaningful wall-clock gaps: the watchdog would only
        # fire on a slow machine. 0 disables it (--rate keeps the parameter file's value).
        ros_args += ['-p', 'input_timeout:=0.0']
    # The node subscribes wrench_cmd best effort by default; lock-step must not lose one, and
    # a pipelined window must not overrun its keep-last queue.
    wrench = tmap.node_topic(WRENCH_TOPIC)
    ros_args += ['-p', f'qos_overrides.{wrench}.subscription.reliability:=reliable',
                 '-p', f'qos_overrides.{wrench}.subscription.history:=keep_all']
    # Every awaited output keep-all too: a drained burst of answers is published faster than
    # an asynchronous writer sends, and a keep-last history would drop the unsent ones.
    for topic in (SETPOINTS_TOPIC,) + tuple(TUNING_TOPICS):
        ros_args += ['-p', f'qos_overrides.{tmap.node_topic(topic)}.publisher.history:=keep_all']
    # A pipelined window queues wrenches at the node: their answers go to DDS together after
    # each drained batch, not one by one between allocations (the same messages in the same
    # order; each hand-over to Fast DDS's writer thread costs more than an allocation).
    ros_args += ['-p', 'batch_outputs:=true']
    return ros_args


class Pending(NamedTuple):
    """A wrench on its way through the node: what its answers are recorded and compared with.

    Its str() is the label that names it in a message (built only when one is printed).
    """

    index: int
    time_ns: int
    tau: tuple
    raw: bytes

    def __str__(self):
        """Return the wrench's label: index, log time and tau."""
        tau = ', '.join(f'{v:.6g}' for v in self.tau)
        return f'wrench #{self.index} at log time {self.time_ns} (tau {tau})'


class Recorder:
    """
    The output bag: copies of the inputs, and what the node published, stamped by cause.

    Answers to an input carry the input's log time and are written in a fixed topic order
    (DDS does not order two topics), so the bag is byte-for-byte reproducible on one machine.
    Messages that came unasked (the watchdog's stop when ``--rate`` paces a gap) are stamped
    where they happened in bag time: the last input's log time plus the wall time since it,
    scaled by the rate, before the next input's.
    """

    def __init__(self, writer, topics, tuning, has_faults, rate, decode=True):
        self.writer = writer
        self.decode = decode      # setpoints decoded only for a comparison or a plot
        self.topics = topics
        self.rate = rate or 0.0
        self.order = {t: k for k, t in enumerate(
            [topics['setpoints']] + list(tuning) + [topics['in_force']])}
        self.unsolicited_setpoints = 0
        self.unsolicited_other = {}   # topic -> count: never expected, reported
        self.last_ns = None
        self.last_wall = None
        writer.add_topic(topics['wrench'], WRENCH)
        writer.add_topic(topics['setpoints'], INT16_ARRAY)
        for topic, msgtype in tuning.items():
            writer.add_topic(topic, msgtype)
        writer.add_topic(topics['in_force'], FLOAT64_ARRAY, bagio.QOS_LATCHED)
        if has_faults:
            writer.add_topic(topics['faults'], FLOAT64_ARRAY, bagio.QOS_LATCHED)

    def start(self, first_ns, in_force_raw):
        """Write the initial fault state in force at the bag's start."""
        if in_force_raw is not None:
            self.writer.write(self.topics['in_force'], first_ns, in_force_raw)
        self.advance(first_ns)

    def advance(self, time_ns):
        """Mark the input at ``time_ns`` as done (the origin of unsolicited stamps)."""
        self.last_ns, self.last_wall = time_ns, time.monotonic()

    def copy(self, role, time_ns, raw):
        """Write the copy of an input ('wrench' or 'faults') under the node's topic name."""
        self.writer.write(self.topics[role], time_ns, raw)

    def caused(self, time_ns, messages, wrench_copy=None):
        """Write the messages an input caused at its log time; return its setpoints tuples.

        ``wrench_copy``: the raw wrench that caused them, written first (its copy), in the
        same batch.
        """
        order, last = self.order, len(self.order)
        messages = sorted(messages, key=lambda m: order.get(m[0], last))
        batch = [(self.topics['wrench'], wrench_copy)] if wrench_copy is not None else []
        batch += [(topic, data) for topic, data, _wall in messages]
        self.writer.write_many(time_ns, batch)
        if not self.decode:
            return []
        setpoints = self.topics['setpoints']
        return [_setpoints(data) for topic, data, _wall in messages if topic == setpoints]

    def unsolicited(self, messages, next_ns=None):
        """Write messages that came unasked; return their setpoints tuples."""
        setpoints = []
        for topic, data, wall in messages:
            stamp = self.last_ns + int((wall - self.last_wall) * 1e9 * self.rate)
            stamp = max(self.last_ns, stamp if next_ns is None else min(stamp, next_ns - 1))
            self.writer.write(topic, stamp, data)
            if topic == self.topics['setpoints']:
                self.unsolicited_setpoints += 1
                setpoints.append(_setpoints(data))
            elif topic == self.topics['in_force']:
                # Echoes come only for fault messages; one unasked means DDS redelivered the
                # latched state (a re-match): recorded, and reported.
                self.unsolicited_other[topic] = self.unsolicited_other.get(topic, 0) + 1
        return setpoints


def _node_problem(node):
    """Return why a started node cannot answer (exited, stopped), None while it can."""
    if not node.running():
        return f'the allocator node exited (status {node.proc.returncode})'
    try:
        with open(f'/proc/{node.proc.pid}/stat', 'rb') as f:
            state = f.read().rsplit(b')', 1)[1].split()[0]
    except (OSError, IndexError):
        return None
    if state in (b'T', b't'):
        return f'the allocator node (pid {node.proc.pid}) is stopped (SIGSTOP or a debugger)'
    return None


class Replay:
    """One replay run: owns the bags, the output, the node (or the offline core) and the client."""

    def __init__(self, args):
        self.args = args
        self.accepts = accepts_wrench
        self.comparison = None
        self.plot_data = None
        self.group = None          # compare.Group of the wrench whose outputs are open
        self.golden_stream = None
        self.pipelined = False
        self.counts = {}           # input bag topic -> {'stored', 'replayed'}
        self.error = None
        self.recorder = None
        self.stats = {'wrenches': 0, 'sent': 0, 'faults': 0, 'answered': 0, 'rejected': 0,
                      'rejected_faults': 0}

    def _map_topics(self):
        args = self.args
        self.tmap = TopicMap(args.remap, args.topic_prefix, args.namespace)
        self.node_topics = {
            'wrench': self.tmap.node_topic(WRENCH_TOPIC),
            'faults': self.tmap.node_topic(FAULTS_TOPIC),
            'setpoints': self.tmap.node_topic(SETPOINTS_TOPIC),
            'in_force': self.tmap.node_topic(FAULTS_IN_FORCE_TOPIC),
        }
        # --setpoints-only: the tuning topics neither subscribed (so the node, which publishes
        # them only to a subscriber, sends none) nor awaited nor recorded.
        self.tuning_topics = {} if args.setpoints_only else {
            self.tmap.node_topic(t): m for t, m in TUNING_TOPICS.items()}

    # Checks -----------------------------------------------------------------------------

    def _check_args(self):
        args = self.args
        if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
            raise UsageError(f'--rate must be a finite number > 0, got {args.rate!r}')
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            raise UsageError(f'--timeout must be a finite number of seconds > 0, '
                             f'got {args.timeout!r}')
        if not (math.isfinite(args.reject_wait) and args.reject_wait >= 0):
            raise UsageError(f'--reject-wait must be a finite number of seconds >= 0, '
                             f'got {args.reject_wait!r}')
        # Files written after the replay must not fail after the output bag is committed.
        for option, path in (('--plot', args.plot), ('--node-log', args.node_log),
                             ('--json', args.json)):
            if path:
                parent = os.path.dirname(os.path.abspath(path))
                if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
                    raise UsageError(f'{option} {path}: cannot write there ({parent} is not '
                                     'a writable directory)')
        if args.tolerance < 0:
            raise UsageError('--tolerance must be >= 0')
        if args.plot and not args.compare:
            raise UsageError('--plot needs --compare')
        if args.node_running and args.params_file:
            raise UsageError('--params-file configures a node replay_bag starts; '
                             "with --node-running set the running node's parameters instead")
        if args.offline and (args.node_running or args.rate is not None
                             or args.domain_id is not None):
            raise UsageError('--offline runs the core in process (no DDS): no --node-running, '
                             'no --rate, no --domain-id')
        if args.params_file:
            _check_params_file(args.params_file)
        if args.domain_id is not None:
            try:
                args.domain_id = check_domain_id(args.domain_id)
            except ValueError as exc:
                raise UsageError(f'--domain-id: {exc}') from exc

    def run(self):
        """Replay; return the exit status."""
        self._check_args()
        self._map_topics()
        args = self.args
        with open_input_bag(args.input) as bag:
            wrench_topic, faults_topic = _resolve_input(bag, self.tmap, args.input)
            self.counts = {t: {'stored': bag.topics[t].count, 'replayed': 0}
                           for t in (wrench_topic, faults_topic) if t is not None}
            if args.compare:
                with open_input_bag(args.compare) as golden:
                    return self._run(bag, wrench_topic, faults_topic, golden)
            return self._run(bag, wrench_topic, faults_topic, None)

    def _open_golden(self, golden, bag, wrench_topic):
        args = self.args
        g_setpoints, g_wrench = _resolve_golden(golden, self.tmap, args.compare)
        if g_wrench is not None and golden.topics[g_wrench].count != \
                bag.topics[wrench_topic].count:
            raise UsageError(
                f'{args.compare}: golden holds {golden.topics[g_wrench].count} wrench '
                f'messages, the input {bag.topics[wrench_topic].count}: it was not '
                'recorded from this input')
        self.golden_stream = GoldenStream(golden, g_wrench, g_setpoints, INT16_ARRAY,
                                          accepts=lambda msg: self.accepts(msg))
        self.comparison = Comparison(args.tolerance, start_ns=bag.start_time)

    def _domain(self, stack):
        """Return the DDS domain of the run (a private one is held until the run ends)."""
        args = self.args
        if args.domain_id is not None:
            return args.domain_id
        if args.node_running:
            # Where the running node is: the user's domain (rcl's default 0 without one).
            try:
                return check_domain_id(os.environ.get('ROS_DOMAIN_ID', '0') or '0')
            except ValueError as exc:
                raise UsageError(f'ROS_DOMAIN_ID: {exc}') from exc
        try:
            return stack.enter_context(PrivateDomain()).domain_id
        except NoPrivateDomain as exc:
            raise UsageError(str(exc)) from exc

    def _run(self, bag, wrench_topic, faults_topic, golden):
        args = self.args
        if golden is not None:
            self._open_golden(golden, bag, wrench_topic)
        writer = bagio.AtomicBagWriter(args.output, args.storage)
        with contextlib.ExitStack() as stack:
            node = client = log_path = None
            writer.begin()
            stack.callback(lambda: writer.abort())     # a no-op after commit
            if args.offline:
                from .offline import OfflineClient
                client = OfflineClient(self.node_topics, self.tuning_topics, args.params_file)
            else:
                domain = self._domain(stack)
                env = ros_environment(domain)
                # rmw reads the discovery range from the environment only; the domain goes
                # to rclpy.init.
                os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
                if args.rate is None and not args.no_pipeline:
                    # Fast DDS sends from its own thread instead of inside every publish
                    # call: about half the wall time of a pipelined replay, same messages in
                    # the same order per writer (reliable keep-all). The plain and paced
                    # lock-steps wait for every answer and would only pay the thread's
                    # hand-over. A mode the caller set is kept.
                    env.setdefault(PUBLICATION_MODE_ENV, 'ASYNCHRONOUS')
                    if PUBLICATION_MODE_ENV not in os.environ:
                        # For this run's own participant only: a caller in the same process
                        # (a test, a suite in process) keeps its own mode afterwards.
                        os.environ[PUBLICATION_MODE_ENV] = 'ASYNCHRONOUS'
                        stack.callback(os.environ.pop, PUBLICATION_MODE_ENV, None)
                if not args.node_running:
                    log_path = args.node_log
                    if log_path is None:
                        fd, log_path = tempfile.mkstemp(prefix='replay_bag_node_',
                                                        suffix='.log')
                        os.close(fd)
                        stack.callback(_unlink, log_path)
                    node = NodeProcess('hybrid_allocator', env=env, log_path=log_path,
                                       ros_args=_node_ros_args(args, self.tmap))
                    stack.callback(_stop_node, node)
                    node.start()
                client = LockstepClient(
                    self.node_topics, self.tuning_topics, timeout=args.timeout,
                    reject_wait=args.reject_wait, domain_id=domain,
                    node_problem=(lambda: _node_problem(node)) if node is not None else None,
                    node_name=self.tmap.node_topic('hybrid_allocator'),
                    # A running node's queue is its own (default depth 10) and cannot be seen
                    # over DDS; the node started here keeps every wrench (keep-all).
                    window=WRENCH_QOS.depth if args.node_running else PIPELINE_WINDOW)
            stack.callback(client.close)
            try:
                client.wait_ready()
            except ReplayFailure as exc:
                raise UsageError(f'the allocator node is not usable: {exc}'
                                 + _log_tail(node, log_path)) from exc
            self.accepts = client.accepts_wrench
            if args.node_running:
                for warning in running_node_warnings(
                        client, args.rate, _wrenches_before_faults(
                            bag, wrench_topic, faults_topic, client.accepts_faults)):
                    print(f'{PROG}: warning: {warning}', file=sys.stderr)
            self.pipelined = (args.rate is None and not args.no_pipeline
                              and client.can_pipeline)
            recorder = self.recorder = Recorder(
                writer, self.node_topics, client.tuning, faults_topic is not None, args.rate,
                decode=self.golden_stream is not None)
            try:
                self._replay(bag, wrench_topic, faults_topic, recorder, client)
            except ReplayFailure as exc:
                _fail(f'replay failed: {exc}' + _log_tail(node, log_path))
                self.error = f'replay failed: {exc}'
                return EXIT_REGRESSION     # the ExitStack drops the partial output
            self._check_counts(args.input, self.counts)
            if self.golden_stream is not None:
                self._check_counts(args.compare, self.golden_stream.counts(golden))
            writer.commit()
        return self._report()

    @staticmethod
    def _check_counts(path, counts):
        """Every stored message replayed (or compared) exactly once, else exit 2."""
        for topic, c in counts.items():
            if c['replayed'] != c['stored']:
                raise UsageError(f'{path}: topic {topic}: the storage holds {c["stored"]} '
                                 f'messages, {c["replayed"]} were read: not trusted')

    # The replay loop ------------------------------------------------------------------

    def _replay(self, bag, wrench_topic, faults_topic, recorder, client):
        args = self.args
        names = [wrench_topic] + ([faults_topic] if faults_topic is not None else [])
        progress = Progress(bag.topics[wrench_topic].count, args.quiet)
        first_ns = bag.start_time
        recorder.start(first_ns, client.in_force_raw)
        wall0 = time.monotonic()
        if args.plot:
            self.plot_data = {'times': [], 'golden': [], 'new': [], 'faults': [],
                              'start_ns': first_ns}
        in_flight = deque()
        burst = []
        index = -1
        for topic, timestamp, raw in bag.messages(names):
            self.counts[topic]['replayed'] += 1
            if args.rate is not None:
                target = wall0 + (timestamp - first_ns) * 1e-9 / args.rate
                self._attach(recorder.unsolicited(
                    client.idle(max(0.0, target - time.monotonic())), timestamp))
            if topic == wrench_topic:
                index += 1
                msg = bagio.decode_wrench(raw, lambda: f'{args.input} t={timestamp}')
                pending = Pending(index, timestamp, bagio.wrench_tau(msg), raw)
                accepted = client.accepts_wrench(msg)
                self.stats['sent'] += 1
                if self.pipelined and accepted:
                    burst.append(pending)
                    if len(burst) >= client.burst:
                        self._send_burst(recorder, client, in_flight, burst)
                else:
                    self._send_burst(recorder, client, in_flight, burst)
                    self._pipelined_done(recorder, in_flight, client.pipeline_flush())
                    recorder.copy('wrench', timestamp, raw)
                    answer = client.send_wrench(raw, msg, str(pending))
                    self._wrench_done(recorder, pending, answer, accepted)
                progress.update(index + 1 - len(in_flight) - len(burst))
            else:
                self._send_burst(recorder, client, in_flight, burst)
                self._pipelined_done(recorder, in_flight, client.pipeline_flush())
                fault_msg = bagio.deserialize(raw, FLOAT64_ARRAY,
                                              f'{args.input} t={timestamp}')
                recorder.copy('faults', timestamp, raw)
                answer = client.send_fault(raw, fault_msg,
                                           f'the fault message at log time {timestamp}')
                self._attach(recorder.unsolicited(answer.unsolicited, timestamp))
                self.stats['faults'] += 1
                if answer.outcome is Outcome.FAULTS_REJECTED:
                    self.stats['rejected_faults'] += 1
                recorder.caused(timestamp, answer.messages)
                if self.plot_data is not None:
                    self.plot_data['faults'].append((timestamp, tuple(client.in_force or ())))
                recorder.advance(timestamp)
        self._send_burst(recorder, client, in_flight, burst)
        self._pipelined_done(recorder, in_flight, client.pipeline_flush())
        client.check_private()
        # Whatever the node still sends (a watchdog stop at the end of a paced replay).
        # Paced: stay until the recording's end, so a watchdog stop after the last command
        # (logged before the recording ended) is reproduced too.
        linger = 0.0 if args.rate is None else min(
            60.0, max(0.0, (bag.end_time - 1 - recorder.last_ns) * 1e-9 / args.rate))
        self._attach(recorder.unsolicited(client.idle(linger)))
        self._close_group()
        if self.golden_stream is not None:
            self.comparison.add_leftover(self.golden_stream.leftover())
        progress.update(index + 1, force=True)

    def _send_burst(self, recorder, client, in_flight, burst):
        """Publish the accepted wrenches read since the last burst, back to back (pipelined)."""
        for pending in burst:
            done = client.pipeline_send(pending.raw, pending)
            self._pipelined_done(recorder, in_flight, done)
            in_flight.append(pending)
        burst.clear()

    def _pipelined_done(self, recorder, in_flight, done):
        for messages in done:
            self._wrench_done(recorder, in_flight.popleft(),
                              Answer(Outcome.ANSWERED, [], messages), True, copy=True)

    def _wrench_done(self, recorder, pending, answer, accepted, copy=False):
        """Record one wrench's answer (the input copy first, when pipelined) and compare."""
        if copy and answer.unsolicited:
            recorder.copy('wrench', pending.time_ns, pending.raw)
            copy = False
        self._attach(recorder.unsolicited(answer.unsolicited, pending.time_ns))
        self._close_group()
        self.stats['wrenches'] += 1
        if answer.outcome is Outcome.REJECTED:
            self.stats['rejected'] += 1
        else:
            self.stats['answered'] += 1
            if not accepted:
                print(f'{PROG}: warning: the node answered {str(pending)}, which it should '
                      'have rejected', file=sys.stderr)
        self.group = Group(pending.index, pending.time_ns, pending.tau,
                           recorder.caused(pending.time_ns, answer.messages,
                                           pending.raw if copy else None))
        recorder.advance(pending.time_ns)

    def _attach(self, setpoints):
        """Unsolicited setpoints belong to the wrench before them (as compare attributes them)."""
        if setpoints and self.group is not None:
            self.group.outputs.extend(setpoints)

    def _close_group(self):
        group, self.group = self.group, None
        if group is None or self.golden_stream is None:
            return
        expected = self.golden_stream.take(group.index, group.tau, len(group.outputs))
        self.comparison.add(group.index, group.time_ns, group.tau, expected, group.outputs)
        if self.plot_data is not None:
            for k in range(max(len(expected), len(group.outputs))):
                self.plot_data['times'].append(group.time_ns)
                self.plot_data['golden'].append(expected[k] if k < len(expected) else None)
                self.plot_data['new'].append(group.outputs[k] if k < len(group.outputs)
                                             else None)

    # Results --------------------------------------------------------------------------

    def verdict(self, code):
        """Return the verdict word of an exit status."""
        if code == EXIT_OK:
            return 'agree' if self.comparison is not None else 'ok'
        return 'regression' if code == EXIT_REGRESSION else 'unusable'

    def result(self, code, error, wall_time):
        """Return the ``--json`` document of this run (as far as it got)."""
        args, c, s = self.args, self.comparison, self.stats
        first = None
        if c is not None and c.first is not None:
            f = c.first
            first = {'index': f['index'], 'time_ns': f['time_ns'],
                     'tau': list(f['tau']) if f['tau'] is not None else None,
                     'golden': list(f['golden']) if f['golden'] is not None else None,
                     'new': list(f['new']) if f['new'] is not None else None}
        return {
            'input': str(args.input), 'golden': str(args.compare) if args.compare else None,
            'output': str(args.output),
            'params_file': str(args.params_file) if args.params_file else None,
            'mode': 'offline' if args.offline else 'lockstep',
            'pipelined': self.pipelined,
            'verdict': self.verdict(code), 'exit_code': code, 'error': error,
            'counts': self.counts,
            'wrenches': s['wrenches'], 'answered': s['answered'], 'rejected': s['rejected'],
            'unanswered': s['sent'] - s['answered'] - s['rejected'],
            'unsolicited': self.recorder.unsolicited_setpoints if self.recorder else 0,
            'unsolicited_other': dict(self.recorder.unsolicited_other) if self.recorder else {},
            'faults': s['faults'], 'rejected_faults': s['rejected_faults'],
            'compared': c.compared if c is not None else 0,
            'beyond_tolerance': (c.mismatches - c.missing - c.extra) if c is not None else 0,
            'missing': c.missing if c is not None else 0,
            'extra': c.extra if c is not None else 0,
            'tolerance': args.tolerance,
            'max_diff': ([int(d) for d in c.max_diff]
                         if c is not None and c.max_diff is not None else None),
            'first_mismatch': first,
            'wall_time_s': round(wall_time, 3),
        }

    def _report(self):
        s = self.stats
        offline = ' OFFLINE (the core in process: the node and DDS not exercised)' \
            if self.args.offline else ''
        print(f'{PROG}:{offline} replayed {s["wrenches"]} wrench and {s["faults"]} fault '
              f'messages: {s["answered"]} answered, {s["rejected"]} rejected (no output), '
              f'{self.recorder.unsolicited_setpoints} unsolicited setpoints (watchdog); '
              f'{s["rejected_faults"]} fault messages rejected -> {self.args.output}')
        for topic, count in sorted(self.recorder.unsolicited_other.items()):
            print(f'{PROG}: warning: {count} unasked message(s) on {topic} recorded (no fault '
                  'message caused them)', file=sys.stderr)
        if self.comparison is None:
            return EXIT_OK
        print(self.comparison.summary())
        if self.args.offline:
            print('RESULT is OFFLINE: computed by the allocation core in process, '
                  'not by the node')
        if self.args.plot:
            from .plot import plot_comparison
            plot_comparison(self.plot_data, self.args.plot, self.args.tolerance)
            print(f'{PROG}: plot written to {self.args.plot}')
        return EXIT_OK if self.comparison.ok else EXIT_REGRESSION


def _stop_node(node):
    """Stop a started node, a SIGSTOP'd one too (its SIGINT would wait for a SIGCONT)."""
    if node.running():
        try:
            os.killpg(node.proc.pid, signal.SIGCONT)
        except OSError:
            pass
    node.stop()


def _unlink(path):
    try:
        os.unlink(path)
    except OSError:
        pass


def _log_tail(node, path):
    if node is None or not path or not os.path.exists(path):
        return ''
    with open(path, 'rb') as f:
        tail = f.read()[-2000:].decode('utf-8', 'replace').strip()
    state = 'exited' if not node.running() else 'running'
    return f'\n--- node ({state}) output, last lines ---\n{tail}' if tail else ''


def _wrenches_before_faults(bag, wrench_topic, faults_topic, accepts_faults):
    """Return the log time of the first wrench before the bag's first accepted fault message."""
    names = [wrench_topic] + ([faults_topic] if faults_topic is not None else [])
    for topic, timestamp, raw in bag.messages(names):
        if topic == wrench_topic:
            return timestamp
        if accepts_faults(bagio.deserialize(raw, FLOAT64_ARRAY, f'{bag.path} t={timestamp}')):
            return None
    return None


def running_node_warnings(client, rate, first_unset_wrench_ns):
    """
    Return warnings about a running node's state that a freshly started node would not have.

    ``first_unset_wrench_ns``: log time of the first wrench the bag sends before its first
    accepted fault message (None if the bag sets the fault state before any wrench).
    """
    p = client.parameters
    ones = [1.0] * client.n
    bounds = list(p['fault_bounds'])
    initial = [float(v) for v in client.initial_in_force]
    warnings = []
    if bounds != ones:
        warnings.append(
            f"the running node's fault_bounds parameter is {bounds}: every fault state in "
            'force is the minimum of it and the last thruster_faults message (a node started '
            'with default parameters has all ones)')
    if initial != ones and first_unset_wrench_ns is not None:
        source = ('an earlier thruster_faults message, e.g. from a previous replay'
                  if initial != bounds else 'its fault_bounds parameter')
        warnings.append(
            f'fault state {initial} is in force in the running node at the start (left by '
            f'{source}); the wrench commands from log time {first_unset_wrench_ns} up to the '
            "bag's first thruster_faults message are allocated with it, where a freshly "
            f'started node uses all ones. Restart the node or publish {ones} on '
            f'{client.topics["faults"]} first')
    if rate is None and p['input_timeout'] > 0.0:
        warnings.append(
            f"the running node's watchdog is on (input_timeout {p['input_timeout']:g} s): a "
            'pause that long in this replay (a loaded machine) publishes zero setpoints that '
            'a golden does not hold; start it with -p input_timeout:=0.0 (or replay with '
            "--rate 1 to reproduce a live recording's watchdog)")
    if client.node_wrench_reliable is False:
        warnings.append(
            f'the running node subscribes {client.topics["wrench"]} best effort (its '
            'default): a command lost on the way shows up as a missing output after '
            f'--timeout; start it with -p qos_overrides.{client.topics["wrench"]}.'
            'subscription.reliability:=reliable')
    return warnings


def _setpoints(raw):
    return tuple(int(v) for v in bagio.TYPESTORE.deserialize_cdr(raw, INT16_ARRAY).data)


def write_json(path, document):
    """Write ``document`` to ``path`` atomically (a temporary file beside it, then rename)."""
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f'.{os.path.basename(path)}.', dir=directory)
    try:
        with os.fdopen(fd, 'w') as f:
            json.dump(document, f, indent=1, allow_nan=False)
            f.write('\n')
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise


def main(argv=None):
    """Entry point of the ``replay_bag`` console script; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return EXIT_USAGE if exc.code else EXIT_OK
    start = time.monotonic()
    replay = Replay(args)
    error = None
    try:
        with signals_as_exceptions():
            code = replay.run()
        error = replay.error
    except (UsageError, BagError, ValueError) as exc:
        error = str(exc)
        _fail(error)
        code = EXIT_USAGE
    except OSError as exc:
        # A file of the user's (plot, node log) that cannot be written: name it, exit 2.
        error = f'{exc.filename or ""}: {exc.strerror or exc}'
        _fail(error)
        code = EXIT_USAGE
    except KeyboardInterrupt as exc:
        # Ctrl-C, SIGTERM or SIGHUP (process.Terminated): everything the run created is gone.
        _fail(f'interrupted ({exc or "SIGINT"}); no output written')
        return 130
    except Exception as exc:  # noqa: B902 - Ctrl-C re-raised by a C extension: see interrupted
        if not interrupted(exc):
            raise
        _fail('interrupted (SIGINT); no output written')
        return 130
    sys.stdout.flush()
    if args.json:
        try:
            write_json(args.json, replay.result(code, error, time.monotonic() - start))
        except (OSError, ValueError) as exc:
            _fail(f'{args.json}: cannot write the JSON result ({exc})')
            return EXIT_USAGE
    return code


if __name__ == '__main__':
    sys.exit(main())
