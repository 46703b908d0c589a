"""replay_bag end to end: the real hybrid_allocator node over DDS (loopback, private domain)."""

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

from hybrid_allocator_ros.bag import bagio, compare, lockstep, replay, scenarios
from hybrid_allocator_ros.bag.bagio import FLOAT64_ARRAY, INT16_ARRAY, WRENCH
from hybrid_allocator_ros.bag.reader import open_input_bag
from hybrid_allocator_ros.process import find_executable, NodeProcess, ros_environment
from process_util import default_signals, STOP_SIGNALS
import pytest
import yaml

DATA = Path(__file__).parent / 'data'
T0 = scenarios.T0


def run(args, capsys=None):
    """Run replay_bag in process; return (exit status, stdout + stderr)."""
    code = replay.main([str(a) for a in args] + ['--quiet'])
    text = ''
    if capsys is not None:
        out = capsys.readouterr()
        text = out.out + out.err
    return code, text


def golden_args(scenario, golden='golden', params=None):
    return scenarios.replay_args(DATA, scenario, golden, params)


def bag_bytes(path):
    """Return {relative file name: bytes} of a bag directory."""
    return {p.name: p.read_bytes() for p in sorted(Path(path).iterdir())}


def params_file(path, **values):
    """Write a node parameter file with ``values`` and return its path."""
    path.write_text('hybrid_allocator:\n  ros__parameters:\n'
                    + ''.join(f'    {k}: {v}\n' for k, v in values.items()))
    return path


def wrench_bag(path, times, faults=None):
    """Write a bag of wrenches (0.3, 0.1 k, 0) at ``times`` s; optional fault message first."""
    with bagio.AtomicBagWriter(path) as w:
        w.add_topic('/wrench_cmd', WRENCH)
        if faults is not None:
            w.add_topic('/thruster_faults', FLOAT64_ARRAY, bagio.QOS_LATCHED)
            w.write('/thruster_faults', T0 - 1, bagio.serialize(
                bagio.make_array(FLOAT64_ARRAY, faults), FLOAT64_ARRAY))
        for k, t in enumerate(times):
            w.write('/wrench_cmd', T0 + int(t * 1e9),
                    bagio.serialize(bagio.make_wrench(0.3, 0.1 * k, 0.0), WRENCH))
    return path


def setpoints_of(path):
    """Return [(log time, setpoints tuple)] of a bag's /thruster_setpoints."""
    reader = bagio.open_reader(path)
    try:
        conns = bagio.connections_for(reader, '/thruster_setpoints')
        return [(t, tuple(bagio.deserialize(raw, INT16_ARRAY).data.tolist()))
                for _, t, raw in bagio.stream(reader, conns)]
    finally:
        reader.close()


def perturbed_copy(src, dst, index, delta):
    """Copy bag ``src`` to ``dst`` with setpoints message ``index`` changed by ``delta`` (HT1)."""
    reader = bagio.open_reader(src)
    try:
        with bagio.AtomicBagWriter(dst) as w:
            for c in reader.connections:
                w.add_topic(c.topic, c.msgtype, c.ext.offered_qos_profiles[0])
            k = -1
            for c, t, raw in bagio.stream(reader, []):
                if c.topic == '/thruster_setpoints':
                    k += 1
                    if k == index:
                        values = bagio.deserialize(raw, INT16_ARRAY).data.tolist()
                        values[0] += delta
                        raw = bagio.serialize(bagio.make_array(INT16_ARRAY, values), INT16_ARRAY)
                w.write(c.topic, t, raw)
    finally:
        reader.close()


@pytest.mark.parametrize('scenario,golden,params', scenarios.GOLDENS)
def test_replay_reproduces_every_golden(tmp_path, capsys, scenario, golden, params):
    # Named like the golden: the storage file and metadata.yaml carry the bag's name.
    out = tmp_path / golden
    code, text = run(golden_args(scenario, golden, params) + [
        '--output', out, '--compare', DATA / scenario / golden], capsys)
    assert code == 0, text
    assert 'RESULT: agree' in text and 'beyond tolerance: 0' in text
    # Not only the comparison: the recorded setpoints are the golden's, stamp for stamp ...
    assert setpoints_of(out) == setpoints_of(DATA / scenario / golden)
    # ... and the whole bag keeps the golden's promise (compare.bag_differences): every topic,
    # count and stamp, setpoints and fault echoes byte for byte, the float tuning topics within
    # compare.FLOAT_TOLERANCE (their last bit depends on the CPU's OpenBLAS kernel; `make test`
    # runs this again under other kernels).
    assert compare.bag_differences(out, DATA / scenario / golden) == []


def test_sqlite3_and_mcap_inputs_give_identical_output(tmp_path, capsys):
    src = DATA / 'fault_steps_s2' / 'input'
    scenarios.convert(src, tmp_path / 'input_sqlite3', 'sqlite3')
    outputs = []
    for name, bag in (('from_sqlite3', tmp_path / 'input_sqlite3'), ('from_mcap', src)):
        out = tmp_path / name / 'out'
        out.parent.mkdir()
        code, text = run([bag, '--output', out, '--storage', 'sqlite3',
                          '--compare', DATA / 'fault_steps_s2' / 'golden'], capsys)
        assert code == 0, text
        assert (out / 'out.db3').exists()
        outputs.append(out)
    # Every message (all topics, stamps, values) as in the mcap golden ...
    for out in outputs:
        assert compare.bag_differences(out, DATA / 'fault_steps_s2' / 'golden') == []
    # ... and on one machine the sqlite3 storage reproduces byte for byte (no time in it).
    assert bag_bytes(outputs[0]) == bag_bytes(outputs[1])


def test_changed_parameter_is_a_regression(tmp_path, capsys):
    # mode: scaling changes every command outside Phi (region_sweep has 48 of them).
    code, text = run(golden_args('region_sweep', params='scaling') + [
        '--output', tmp_path / 'out', '--compare', DATA / 'region_sweep' / 'golden'], capsys)
    assert code == 1, text
    assert 'REGRESSION' in text and 'first mismatch: wrench #' in text
    assert (tmp_path / 'out' / 'metadata.yaml').exists()   # the output is still complete


def test_epsilon_change_leaves_setpoints_unchanged(tmp_path, capsys):
    # The core's fixed-point step ends in an exact, KKT-certified solution: epsilon changes
    # the iteration count, not the allocation. The two goldens agree, and a cross replay too.
    assert setpoints_of(DATA / 'region_sweep' / 'golden') == setpoints_of(
        DATA / 'region_sweep' / 'golden_eps_0.1')
    code, text = run(golden_args('region_sweep', params='eps_0.1') + [
        '--output', tmp_path / 'out', '--compare', DATA / 'region_sweep' / 'golden'], capsys)
    assert code == 0, text


def test_perturbed_golden_is_a_regression_within_tolerance_not(tmp_path, capsys):
    golden = DATA / 'square_heading300' / 'golden'
    perturbed = tmp_path / 'perturbed'
    perturbed_copy(golden, perturbed, index=123, delta=1)
    t_123 = setpoints_of(golden)[123][0]
    args = golden_args('square_heading300') + ['--compare', perturbed]
    code, text = run(args + ['--output', tmp_path / 'a'], capsys)
    assert code == 1, text
    assert f'first mismatch: wrench #123 at {(t_123 - T0) * 1e-9:.6f} s' in text
    assert 'beyond tolerance: 1;' in text and 'HT1: 1' in text
    code, text = run(args + ['--output', tmp_path / 'b', '--tolerance', '1'], capsys)
    assert code == 0, text


def test_rate_paced_replay_gives_the_same_output(tmp_path, capsys):
    # 30 s of bag at 20 x real time, the watchdog on: the output is the full-speed golden (as
    # the golden promises: compare.bag_differences). The bag's gaps are 5 ms of wall time;
    # input_timeout 5 s keeps a stall of the shared machine from adding a watchdog stop (that
    # case has its own test below).
    params = params_file(tmp_path / 'timeout.yaml', input_timeout=5.0)
    out = tmp_path / 'golden'
    code, text = run(golden_args('fault_steps_s2') + [
        '--output', out, '--rate', '20', '--params-file', params,
        '--compare', DATA / 'fault_steps_s2' / 'golden'], capsys)
    assert code == 0, text
    assert compare.bag_differences(out, DATA / 'fault_steps_s2' / 'golden') == []


def test_rate_1_reproduces_the_watchdog(tmp_path, capsys):
    # A 4 s gap in commands 0.1 s apart: at --rate 1 the node's watchdog (input_timeout 2 s)
    # zeroes the setpoints once inside the gap (2 to 2.5 s after the last command); full-speed
    # lock-step disables it. The margins (1.9 s between commands and the time-out, 1.5 s
    # between the latest trip and the gap's end) are wide enough for a loaded machine.
    bag = wrench_bag(tmp_path / 'gap', [0.0, 0.1, 0.2, 4.2, 4.3])
    params = params_file(tmp_path / 'timeout.yaml', input_timeout=2.0)
    code, text = run([bag, '--output', tmp_path / 'paced', '--rate', '1',
                      '--params-file', params], capsys)
    assert code == 0, text
    assert '1 unsolicited setpoints' in text
    paced = setpoints_of(tmp_path / 'paced')
    assert len(paced) == 6
    stop_t, stop = paced[3]
    assert stop == (0, 0, 0, 0) and all(any(s) for _, s in paced[:3] + paced[4:])
    # Stamped inside the gap, at its estimated bag time (from the wall clock, so only the
    # gap's ends are asserted).
    assert T0 + int(0.2e9) < stop_t < T0 + int(4.2e9)
    code, text = run([bag, '--output', tmp_path / 'fast'], capsys)
    assert code == 0, text
    assert [s for _, s in setpoints_of(tmp_path / 'fast')] == [
        s for k, (_, s) in enumerate(paced) if k != 3]
    # The paced output, used as a golden, needs --rate 1 to agree.
    code, text = run([bag, '--output', tmp_path / 'again', '--compare', tmp_path / 'paced'],
                     capsys)
    assert code == 1 and 'missing in new: 1' in text, text


def test_remap_and_plot(tmp_path, capsys):
    png = tmp_path / 'plot.png'
    code, text = run([DATA / 'square_heading300' / 'input',
                      '--remap', '/rov/wrench_cmd:=wrench_cmd',
                      '--remap', '/rov/thruster_faults:=thruster_faults',
                      '--output', tmp_path / 'out', '--plot', png,
                      '--compare', DATA / 'square_heading300' / 'golden'], capsys)
    assert code == 0, text
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    # Without the mapping the namespaced bag has no wrench topic.
    code, text = run([DATA / 'square_heading300' / 'input', '--output', tmp_path / 'x'],
                     capsys)
    assert code == 2 and 'no wrench topic' in text


def test_node_running(tmp_path, capsys):
    # Started as the --help says: watchdog off, reliable wrench_cmd.
    env = ros_environment()
    node = NodeProcess('hybrid_allocator', env=env, log_path=str(tmp_path / 'node.log'),
                       ros_args=['-p', 'input_timeout:=0.0', '-p',
                                 'qos_overrides./wrench_cmd.subscription.reliability:=reliable'])
    no_faults = wrench_bag(tmp_path / 'no_faults', [0.0, 0.1, 0.2])
    with node:
        code, text = run(golden_args('arc_ht1_off') + [
            '--node-running', '--output', tmp_path / 'out',
            '--compare', DATA / 'arc_ht1_off' / 'golden'], capsys)
        assert code == 0, text
        assert 'warning' not in text, text
        assert node.running()   # replay_bag leaves a node it did not start alone
        # The arc left HT1 off in force; a bag without fault messages inherits it.
        code, text = run([no_faults, '--node-running', '--output', tmp_path / 'second'],
                         capsys)
        assert code == 0, text
        assert 'warning: fault state [0.0, 1.0, 1.0, 1.0] is in force' in text, text
        assert 'earlier thruster_faults message' in text
        assert [s[0] for _, s in setpoints_of(tmp_path / 'second')] == [0, 0, 0]
        # A bag that sets the fault state before its first wrench is not affected.
        with_faults = wrench_bag(tmp_path / 'with_faults', [0.0, 0.1, 0.2], [1.0] * 4)
        code, text = run([with_faults, '--node-running', '--output', tmp_path / 'third'],
                         capsys)
        assert code == 0 and 'warning' not in text, text
        assert all(s[0] != 0 for _, s in setpoints_of(tmp_path / 'third'))


def test_node_running_with_defaults_is_warned_about(tmp_path, capsys):
    # A node started without the overrides: best-effort wrench_cmd and a 0.5 s watchdog.
    node = NodeProcess('hybrid_allocator', env=ros_environment(),
                       log_path=str(tmp_path / 'node.log'))
    with node:
        code, text = run([wrench_bag(tmp_path / 'bag', [0.0, 0.1]), '--node-running',
                          '--output', tmp_path / 'out'], capsys)
    assert code == 0, text
    assert "warning: the running node's watchdog is on (input_timeout 0.5 s)" in text, text
    assert '-p input_timeout:=0.0' in text
    assert 'best effort' in text
    assert 'qos_overrides./wrench_cmd.subscription.reliability:=reliable' in text
    assert 'fault state' not in text
    # The overrides the warnings name are documented in --help too.
    help_text = ' '.join(replay.build_parser().format_help().split())
    assert '-p input_timeout:=0.0' in help_text
    assert '-p qos_overrides./wrench_cmd.subscription.reliability:=reliable' in help_text


@pytest.mark.parametrize('how', ['missing', 'changed'])
def test_public_api_fallback_gives_the_same_output(tmp_path, capsys, monkeypatch, how):
    # 'missing': rclpy's private wait-set API is not there; 'changed': it is there but fails
    # on first use (a changed signature). Either way the public executor path takes over and
    # the output keeps the golden's promise.
    def broken_poll(self, timeout):
        if how == 'changed':
            raise TypeError('take_message() takes 2 positional arguments but 3 were given')
        raise AssertionError('the private wait-set path was used')
    monkeypatch.setattr(lockstep._WaitSetPoller, 'poll', broken_poll)
    if how == 'missing':
        monkeypatch.setattr(lockstep, 'private_wait_set_api', lambda: None)
    apis = []
    close = lockstep.LockstepClient.close
    monkeypatch.setattr(lockstep.LockstepClient, 'close',
                        lambda self: (apis.append(self.receive_api), close(self)))
    out = tmp_path / 'golden'
    code, text = run(golden_args('fault_steps_s2') + [
        '--output', out, '--compare', DATA / 'fault_steps_s2' / 'golden'], capsys)
    assert code == 0, text
    assert apis == ['executor']
    assert compare.bag_differences(out, DATA / 'fault_steps_s2' / 'golden') == []


def test_publish_tuning_off(tmp_path, capsys):
    # publish_tuning false: no tuning message to wait for, none recorded. (Were they awaited,
    # the first wrench would fail after --timeout, and the exit status be 1.)
    params = params_file(tmp_path / 'no_tuning.yaml', publish_tuning='false')
    out = tmp_path / 'out'
    code, text = run([wrench_bag(tmp_path / 'bag', [0.0, 0.1, 0.2]), '--output', out,
                      '--params-file', params, '--timeout', '2'], capsys)
    assert code == 0, text
    assert '3 answered' in text
    assert len(setpoints_of(out)) == 3
    reader = bagio.open_reader(out)
    try:
        assert sorted(reader.topics) == ['/thruster_faults_in_force', '/thruster_setpoints',
                                         '/wrench_cmd']
    finally:
        reader.close()


def _bad_inputs(tmp_path):
    """Yield (name, argv) of bad invocations; each must exit 2 and write no output."""
    good = DATA / 'arc_ht1_off' / 'input'
    golden = DATA / 'arc_ht1_off' / 'golden'
    out = tmp_path / 'out'
    yield 'missing bag', [tmp_path / 'nope', '--output', out]
    corrupt = tmp_path / 'corrupt'
    shutil.copytree(good, corrupt)
    (corrupt / 'metadata.yaml').write_text('rosbag2_bagfile_information: [garbage\n')
    yield 'corrupt metadata', [corrupt, '--output', out]
    truncated = tmp_path / 'truncated'
    shutil.copytree(good, truncated)
    data_file = truncated / 'input.mcap'
    data_file.write_bytes(data_file.read_bytes()[:3000])
    yield 'truncated storage', [truncated, '--output', out]
    no_wrench = tmp_path / 'no_wrench'
    with bagio.AtomicBagWriter(no_wrench) as w:
        w.add_topic('/thruster_faults', FLOAT64_ARRAY)
        w.write('/thruster_faults', T0, bagio.serialize(
            bagio.make_array(FLOAT64_ARRAY, [1, 1, 1, 1]), FLOAT64_ARRAY))
    yield 'no wrench topic', [no_wrench, '--output', out]
    wrong_type = tmp_path / 'wrong_type'
    with bagio.AtomicBagWriter(wrong_type) as w:
        w.add_topic('/wrench_cmd', FLOAT64_ARRAY)
        w.write('/wrench_cmd', T0, bagio.serialize(
            bagio.make_array(FLOAT64_ARRAY, [0.1, 0, 0]), FLOAT64_ARRAY))
    yield 'wrong message type', [wrong_type, '--output', out]
    (tmp_path / 'exists').mkdir()
    yield 'existing output', [good, '--output', tmp_path / 'exists']
    yield 'golden without setpoints', [good, '--output', out, '--compare', good]
    yield 'golden of another input', [good, '--output', out, '--compare',
                                      DATA / 'fault_steps_s2' / 'golden']
    yield 'missing params file', [good, '--output', out, '--params-file', tmp_path / 'p.yaml']
    bad_params = tmp_path / 'bad.yaml'
    bad_params.write_text('hybrid_allocator:\n  ros__parameters:\n    epsilon: 2.0\n')
    yield 'invalid parameter', [good, '--output', out, '--params-file', bad_params]
    # A file for another node: the node would run with its defaults.
    other_node = tmp_path / 'other.yaml'
    other_node.write_text('sim_vehicle:\n  ros__parameters:\n    epsilon: 0.01\n')
    yield 'params file for another node', [good, '--output', out, '--params-file', other_node]
    # A nested map with a bad value is read as the node reads it (thrusters.max_forward).
    nested = tmp_path / 'nested.yaml'
    nested.write_text('/**:\n  ros__parameters:\n    thrusters:\n      source: parameters\n'
                      '      max_forward: [1.0, -1.0, 1.0]\n')
    yield 'nested invalid parameter', [good, '--output', out, '--params-file', nested]
    yield 'nested invalid parameter offline', [good, '--output', out, '--params-file', nested,
                                               '--offline']
    yield 'bad remap', [good, '--output', out, '--remap', 'wrench_cmd']
    yield 'bad option', [good, '--output', out, '--rate', '-1']
    yield 'unknown option', [good, '--output', out, '--frobnicate']
    yield 'plot without compare', [good, '--output', out, '--plot', tmp_path / 'p.png']
    # rcl reads -1 as its default (domain 0); Fast DDS cannot map 300 to ports.
    yield 'domain id -1', [good, '--output', out, '--domain-id', '-1']
    yield 'domain id 300', [good, '--output', out, '--domain-id', '300']
    yield 'domain id not a number', [good, '--output', out, '--domain-id', 'x']
    yield 'offline with rate', [good, '--output', out, '--offline', '--rate', '1']
    yield 'output name too long', [good, '--output', tmp_path / ('x' * 300)]
    # metadata.yaml claiming another count than the storage holds: for the input ...
    yield 'input count', [miscounted(good, tmp_path / 'miscounted_input'), '--output', out]
    # ... and for the golden.
    yield 'golden count', [good, '--output', out, '--compare',
                           miscounted(golden, tmp_path / 'miscounted_golden',
                                      '/thruster_setpoints')]


def miscounted(src, dst, topic='/wrench_cmd', delta=-1):
    """Copy bag ``src`` to ``dst`` with metadata.yaml's count of ``topic`` changed by ``delta``."""
    shutil.copytree(src, dst)
    meta = yaml.safe_load((dst / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    for entry in info['topics_with_message_count']:
        if entry['topic_metadata']['name'] == topic:
            entry['message_count'] += delta
    info['message_count'] += delta
    (dst / 'metadata.yaml').write_text(yaml.safe_dump(meta))
    return dst


def test_each_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    before = set(os.listdir(tmp_path))
    for name, argv in _bad_inputs(tmp_path):
        before = set(os.listdir(tmp_path))
        code, text = run(argv, capsys)
        assert code == 2, (name, text)
        assert 'error' in text, (name, text)
        assert set(os.listdir(tmp_path)) == before, name   # no output, no temporary left


def test_console_script(tmp_path):
    # The installed entry point (what `ros2 run hybrid_allocator_ros replay_bag` runs).
    exe = find_executable('replay_bag')
    proc = subprocess.run([exe, str(tmp_path / 'missing'), '--output', str(tmp_path / 'o')],
                          capture_output=True, text=True, timeout=60, env=ros_environment())
    assert proc.returncode == 2 and 'no such bag' in proc.stderr


class SlowTuningNode:
    """
    A stand-in for the allocator whose tuning messages come 0.7 s after its setpoints.

    More than the 0.5 s after which replay_bag once stopped waiting for a tuning topic for the
    rest of the run (its later messages then went into the bag as unsolicited, out of order).
    """

    DELAY = 0.7

    def __init__(self):
        import threading

        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from geometry_msgs.msg import Wrench
        from hybrid_allocator_ros.node import messages as rm
        from std_msgs.msg import Float64MultiArray, Int16MultiArray
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        node = self.node = rclpy.create_node('hybrid_allocator', context=self.context)
        for name, value in (('publish_tuning', True), ('force_scale', 1.0),
                            ('torque_scale', 1.0), ('input_timeout', 0.0),
                            ('fault_bounds', [1.0] * 4)):
            node.declare_parameter(name, value)
        layout = rm.thruster_layout(4)
        setpoints = node.create_publisher(Int16MultiArray, rm.SETPOINTS_TOPIC, rm.OUTPUT_QOS)
        demands = node.create_publisher(Float64MultiArray, rm.DEMANDS_TOPIC, rm.OUTPUT_QOS)
        achieved = node.create_publisher(Wrench, rm.ACHIEVED_TOPIC, rm.OUTPUT_QOS)
        in_force = node.create_publisher(Float64MultiArray, rm.FAULTS_IN_FORCE_TOPIC,
                                         rm.LATCHED_QOS)

        def on_wrench(msg):
            setpoints.publish(rm.setpoints_message([int(100 * msg.force.x)] * 4, layout))
            time.sleep(self.DELAY)
            demands.publish(rm.float_array_message([msg.force.x] * 4, layout))
            achieved.publish(msg)
        node.create_subscription(Wrench, rm.WRENCH_TOPIC, on_wrench, rm.OUTPUT_QOS)
        node.create_subscription(Float64MultiArray, rm.FAULTS_TOPIC, lambda _: None,
                                 rm.FAULTS_SUB_QOS)
        in_force.publish(rm.float_array_message([1.0] * 4, layout))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.running = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self.running:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        import rclpy
        self.running = False
        self.thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def test_late_tuning_messages_stay_with_their_wrench():
    fake = SlowTuningNode()
    topics = {'wrench': '/wrench_cmd', 'faults': '/thruster_faults',
              'setpoints': '/thruster_setpoints', 'in_force': '/thruster_faults_in_force'}
    tuning = {'/thruster_demands': FLOAT64_ARRAY, '/wrench_achieved': WRENCH}
    client = lockstep.LockstepClient(topics, tuning, timeout=10.0)
    try:
        client.wait_ready()
        assert client.tuning == tuning
        for k in (1, 2, 3):
            msg = bagio.make_wrench(0.1 * k, 0.0, 0.0)
            status, unsolicited, answers = client.send_wrench(
                bagio.serialize(msg, WRENCH), msg)
            assert status is lockstep.Outcome.ANSWERED and unsolicited == [], (k, status)
            assert sorted(t for t, _, _ in answers) == [
                '/thruster_demands', '/thruster_setpoints', '/wrench_achieved'], k
            assert bagio.deserialize(answers[[t for t, _, _ in answers].index(
                '/thruster_demands')][1], FLOAT64_ARRAY).data.tolist() == [0.1 * k] * 4
        assert client.drain() == []
    finally:
        client.close()
        fake.close()


def test_pipelined_plain_and_offline_outputs_are_byte_identical(tmp_path, capsys):
    # region_sweep has every barrier: two fault messages and two rejected (NaN, inf) wrenches
    # between runs of pipelined ones. On one machine the three outputs are the same bytes.
    outputs = {}
    for mode, extra in (('pipelined', []), ('plain', ['--no-pipeline']),
                        ('offline', ['--offline'])):
        out = tmp_path / mode / 'golden'
        out.parent.mkdir()
        code, text = run(golden_args('region_sweep') + extra + [
            '--output', out, '--compare', DATA / 'region_sweep' / 'golden',
            '--json', tmp_path / f'{mode}.json'], capsys)
        assert code == 0, text
        result = json.loads((tmp_path / f'{mode}.json').read_text())
        assert result['mode'] == ('offline' if mode == 'offline' else 'lockstep')
        assert result['pipelined'] is (mode == 'pipelined')
        assert (result['answered'], result['rejected']) == (205, 2)
        if mode == 'offline':
            assert 'OFFLINE' in text and 'not exercised' in text
        outputs[mode] = bag_bytes(out)
    assert outputs['pipelined'] == outputs['plain'] == outputs['offline']


def test_json_result_for_each_exit_status(tmp_path, capsys):
    golden = DATA / 'square_heading300' / 'golden'
    perturbed = tmp_path / 'perturbed'
    perturbed_copy(golden, perturbed, index=7, delta=-2)
    cases = [
        (0, 'agree', ['--compare', golden]),
        (0, 'ok', []),
        (1, 'regression', ['--compare', perturbed]),
        (2, 'unusable', ['--compare', DATA / 'arc_ht1_off' / 'golden']),
    ]
    for k, (code, verdict, extra) in enumerate(cases):
        path = tmp_path / f'r{k}.json'
        got, text = run(golden_args('square_heading300') + extra + [
            '--output', tmp_path / f'out{k}', '--json', path], capsys)
        assert got == code, text
        r = json.loads(path.read_text())
        assert (r['exit_code'], r['verdict']) == (code, verdict), r
        assert r['input'].endswith('input') and r['output'].endswith(f'out{k}')
        assert r['tolerance'] == 0 and r['wall_time_s'] > 0
        if code == 2:
            assert 'not recorded from this input' in r['error']
            assert not (tmp_path / f'out{k}').exists()
            continue
        assert r['error'] is None
        assert r['counts'] == {'/rov/wrench_cmd': {'stored': 320, 'replayed': 320},
                               '/rov/thruster_faults': {'stored': 1, 'replayed': 1}}
        assert (r['wrenches'], r['answered'], r['unanswered']) == (320, 320, 0)
        if verdict == 'ok':
            assert r['golden'] is None and r['compared'] == 0 and r['max_diff'] is None
        else:
            assert r['compared'] == 320 and len(r['max_diff']) == 4
    r = json.loads((tmp_path / 'r2.json').read_text())
    assert r['beyond_tolerance'] == 1 and r['max_diff'][0] == 2
    first = r['first_mismatch']
    assert first['index'] == 7 and first['new'][0] - first['golden'][0] == 2
    assert first['time_ns'] == setpoints_of(golden)[7][0] and len(first['tau']) == 3
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith('.')] == []


def test_stopped_node_is_detected_at_once_and_leaves_no_output(tmp_path, capsys, monkeypatch):
    # SIGSTOP the node halfway: alive but silent. The replay names the wrench it waited for,
    # long before --timeout, exits 1 and leaves no output bag.
    nodes = []
    start = NodeProcess.start
    monkeypatch.setattr(NodeProcess, 'start', lambda self: (nodes.append(self), start(self))[1])
    send = lockstep.LockstepClient.pipeline_send

    def pipeline_send(self, raw, label):
        if str(label).startswith('wrench #150 '):
            os.kill(nodes[0].proc.pid, signal.SIGSTOP)
        return send(self, raw, label)
    monkeypatch.setattr(lockstep.LockstepClient, 'pipeline_send', pipeline_send)
    try:
        code, text = run(golden_args('arc_ht1_off') + [
            '--output', tmp_path / 'out', '--timeout', '60', '--json', tmp_path / 'r.json'],
            capsys)
    finally:
        # Whatever happened, never leave a stopped node behind (its death signal from
        # PR_SET_PDEATHSIG, SIGTERM, would wait for a SIGCONT forever).
        if nodes and nodes[0].running():
            os.kill(nodes[0].proc.pid, signal.SIGCONT)
            nodes[0].stop()
    assert code == 1, text
    # Found stopped (its process state), not after --timeout: the message says which.
    assert 'is stopped' in text and 'replay failed' in text, text
    assert not (tmp_path / 'out').exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['r.json']
    r = json.loads((tmp_path / 'r.json').read_text())
    assert r['verdict'] == 'regression' and 'is stopped' in r['error']
    assert 0 < r['unanswered'] and r['answered'] < 300
    assert not nodes[0].running()


@pytest.mark.parametrize('sig', STOP_SIGNALS)
def test_signal_removes_everything_the_run_created(tmp_path, sig):
    # A paced replay (--rate 1, 30 s of bag) interrupted after its node has started: exit 130,
    # the node stopped, no partial output beside OUTPUT_BAG, no node log in $TMPDIR.
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    env = ros_environment(base={**os.environ, 'TMPDIR': str(tmp)})
    out_dir = tmp_path / 'outputs'
    out_dir.mkdir()
    proc = subprocess.Popen(
        [sys.executable, '-m', 'hybrid_allocator_ros.bag.replay',
         str(DATA / 'arc_ht1_off' / 'input'), '--output', str(out_dir / 'out'), '--rate', '1',
         '--json', str(out_dir / 'r.json')],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=default_signals)
    node_pid = None
    deadline = time.monotonic() + 30
    while node_pid is None and time.monotonic() < deadline and proc.poll() is None:
        try:
            children = Path(f'/proc/{proc.pid}/task/{proc.pid}/children').read_text().split()
        except OSError:
            children = []
        if children and list(tmp.glob('replay_bag_node_*.log')):
            node_pid = int(children[0])
        time.sleep(0.1)
    assert node_pid is not None, proc.communicate(timeout=30)
    time.sleep(3.0)    # well into the replay
    assert any(p.name.startswith('.out.partial-') for p in out_dir.iterdir())
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert 'interrupted' in err
    assert list(out_dir.iterdir()) == []
    assert [p.name for p in tmp.iterdir() if not p.name.startswith('hybrid_allocator_ros-')] == []
    assert not Path(f'/proc/{node_pid}').exists() or \
        Path(f'/proc/{node_pid}/stat').read_text().split(') ')[1][0] == 'Z'


def test_a_message_not_replayed_is_exit_2_with_both_numbers(tmp_path, capsys, monkeypatch):
    # The count check before any verdict, should the reading ever lose one: the last wrench
    # of the input (or the last setpoints message of the golden) goes missing on the way.
    from hybrid_allocator_ros.bag import reader
    messages = reader.InputBag.messages

    def lossy(self, names):
        items = list(messages(self, names))
        if self.path.name == lossy.bag and lossy.topic in names:
            victim = max(i for i, m in enumerate(items) if m[0] == lossy.topic)
            del items[victim]
        return iter(items)
    monkeypatch.setattr(reader.InputBag, 'messages', lossy)
    for topic, where in (('/wrench_cmd', 'input'), ('/thruster_setpoints', 'golden')):
        lossy.topic, lossy.bag = topic, where
        out = tmp_path / f'out_{where}'
        code, text = run(golden_args('fault_steps_s2') + [
            '--output', out, '--compare', DATA / 'fault_steps_s2' / 'golden'], capsys)
        assert code == 2, text
        assert f'{where}: topic {topic}: the storage holds 300 messages, 299 were read' in text
        assert not out.exists()


def test_another_participant_on_the_node_topics_is_a_failure(tmp_path):
    # A second wrench_cmd publisher in the replay's domain (another tool, another replay that
    # picked the same domain): its commands would reach the node. The client refuses to go on
    # (replay_bag checks at every barrier and at the end: exit 1, no output) once the DDS
    # graph shows it; a participant not yet discovered cannot be seen.
    import rclpy
    from geometry_msgs.msg import Wrench
    topics = {'wrench': '/wrench_cmd', 'faults': '/thruster_faults',
              'setpoints': '/thruster_setpoints', 'in_force': '/thruster_faults_in_force'}
    client = lockstep.LockstepClient(topics, {}, timeout=2.0)
    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    intruder = rclpy.create_node('intruder', context=context, start_parameter_services=False)
    try:
        client.check_private()          # our own publishers only
        intruder.create_publisher(Wrench, '/wrench_cmd', 10)
        deadline = time.monotonic() + 20
        while (client.node.count_publishers('/wrench_cmd') < 2
               and time.monotonic() < deadline):
            time.sleep(0.05)
        with pytest.raises(lockstep.ReplayFailure,
                           match='2 publishers on /wrench_cmd .*another participant'):
            client.check_private()
    finally:
        intruder.destroy_node()
        rclpy.shutdown(context=context)
        client.close()


def test_vehicle_params_file_gives_the_same_bytes_offline_and_lockstep(tmp_path, capsys):
    # bluerov2_heavy.yaml is keyed /**, flat dotted names, FLU, newtons and an output.order
    # that swaps the front pair: the offline replay must read it and reorder as the node does.
    from hybrid_allocator_ros.node.parameters import load_file, vehicle_file
    params = vehicle_file('bluerov2_heavy')
    order = load_file(params)['output.order']
    names = load_file(params)['thrusters.names']
    swap = [names.index(s) for s in order]
    assert swap != list(range(4))
    bag = tmp_path / 'input'
    with bagio.AtomicBagWriter(bag) as w:
        w.add_topic('/wrench_cmd', WRENCH)
        w.add_topic('/thruster_faults', FLOAT64_ARRAY, bagio.QOS_LATCHED)
        # Inside Phi, saturating (150 N surge), yaw and sway, then front_right at half.
        wrenches = [(20.0, 5.0, 1.0), (150.0, 0.0, 0.0), (0.0, 0.0, 8.0), (-30.0, 40.0, -2.0),
                    (float('nan'), 0.0, 0.0), (10.0, -10.0, 0.5), (60.0, 20.0, 3.0)]
        for k, (x, y, n) in enumerate(wrenches):
            if k == 5:
                w.write('/thruster_faults', T0 + k * 10**8 - 1, bagio.serialize(
                    bagio.make_array(FLOAT64_ARRAY, [1.0, 0.5, 1.0, 1.0]), FLOAT64_ARRAY))
            w.write('/wrench_cmd', T0 + k * 10**8,
                    bagio.serialize(bagio.make_wrench(x, y, n), WRENCH))
    outputs = {}
    for mode, extra in (('lockstep', []), ('offline', ['--offline'])):
        out = tmp_path / mode / 'out'
        out.parent.mkdir()
        code, text = run([bag, '--params-file', params, '--output', out] + extra, capsys)
        assert code == 0, text
        outputs[mode] = bag_bytes(out)
    assert outputs['lockstep'] == outputs['offline']
    # And the order is the driver's: the output bag holds the allocation-order setpoints of
    # the core (offline.expected) permuted by output.order.
    from hybrid_allocator_ros.bag import offline
    want = [tuple(r.setpoints.tolist()[i] for i in swap)
            for _, _, _, r in offline.expected(bag, params) if r is not None]
    got = [sp for _, sp in setpoints_of(tmp_path / 'lockstep' / 'out')]
    assert got == want and len(got) == 6
    assert any(sp[0] != sp[1] for sp in got)


def test_a_fault_state_the_core_refuses_replays_alike_offline_and_lockstep(tmp_path, capsys):
    # six_thruster with s_1 = 2e-9: the core refuses that state (nearly dependent thrusters),
    # so the node keeps the state in force and echoes it; offline does the same.
    from hybrid_allocator_ros.node.parameters import vehicle_file
    params = vehicle_file('six_thruster')
    bag = tmp_path / 'input'
    with bagio.AtomicBagWriter(bag) as w:
        w.add_topic('/wrench_cmd', WRENCH)
        w.add_topic('/thruster_faults', FLOAT64_ARRAY, bagio.QOS_LATCHED)
        for k, faults in enumerate([[2e-9] + [1.0] * 5, [0.5] + [1.0] * 5]):
            w.write('/thruster_faults', T0 + k * 10**9, bagio.serialize(
                bagio.make_array(FLOAT64_ARRAY, faults), FLOAT64_ARRAY))
            w.write('/wrench_cmd', T0 + k * 10**9 + 1,
                    bagio.serialize(bagio.make_wrench(900.0, 300.0, 200.0), WRENCH))
    outputs, results = {}, {}
    for mode, extra in (('lockstep', []), ('offline', ['--offline'])):
        out = tmp_path / mode / 'out'
        out.parent.mkdir()
        code, text = run([bag, '--params-file', params, '--output', out,
                          '--json', tmp_path / f'{mode}.json'] + extra, capsys)
        assert code == 0, text
        outputs[mode] = bag_bytes(out)
        results[mode] = json.loads((tmp_path / f'{mode}.json').read_text())
    assert outputs['lockstep'] == outputs['offline']
    assert results['lockstep']['answered'] == results['offline']['answered'] == 2
    reader = bagio.open_reader(tmp_path / 'lockstep' / 'out')
    try:
        conns = bagio.connections_for(reader, '/thruster_faults_in_force')
        echoes = [bagio.deserialize(raw, FLOAT64_ARRAY).data.tolist()
                  for _, _, raw in bagio.stream(reader, conns)]
    finally:
        reader.close()
    assert [1.0] * 6 in echoes and [0.5] + [1.0] * 5 in echoes
    assert not any(e[0] == 2e-9 for e in echoes)


def test_setpoints_only_records_no_tuning_topic_and_is_the_same_in_every_mode(tmp_path, capsys):
    """--setpoints-only: the node publishes no tuning message, the setpoints are the full run's.

    Pipelined, plain and offline give the same bytes; against the full golden the setpoints
    agree, and the bag's topics are the golden's minus the two tuning topics, each of the
    others with the golden's count.
    """
    golden = DATA / 'region_sweep' / 'golden'
    outputs = {}
    for mode, extra in (('pipelined', []), ('plain', ['--no-pipeline']),
                        ('offline', ['--offline'])):
        out = tmp_path / mode / 'out'
        out.parent.mkdir()
        code, text = run(golden_args('region_sweep') + extra + [
            '--setpoints-only', '--output', out, '--compare', golden], capsys)
        assert code == 0, text
        outputs[mode] = bag_bytes(out)
    assert outputs['pipelined'] == outputs['plain'] == outputs['offline']
    new, full = open_input_bag(tmp_path / 'pipelined' / 'out'), open_input_bag(golden)
    want = {t: i.count for t, i in full.topics.items()
            if not t.endswith(('/thruster_demands', '/wrench_achieved'))}
    assert {t: i.count for t, i in new.topics.items()} == want
    assert len(want) == len(full.topics) - 2
