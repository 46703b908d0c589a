"""process.py: node processes never outlive their owner, tools run in a private domain."""

import fcntl
import os
import signal
import subprocess
import sys
import time

from hybrid_allocator_ros import process
from hybrid_allocator_ros.process import (
    check_domain_id, NodeProcess, NoPrivateDomain, PrivateDomain, ros_environment,
    signals_as_exceptions, Terminated)
from process_util import alive
import pytest

PARENT = """
import sys, time
from hybrid_allocator_ros.process import NodeProcess
child = NodeProcess(sys.executable, args=['-c', 'import time; time.sleep(120)']).start()
print(child.proc.pid, flush=True)
time.sleep(120)
"""


def test_child_dies_when_its_parent_is_killed():
    parent = subprocess.Popen([sys.executable, '-c', PARENT], stdout=subprocess.PIPE,
                              env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    child = int(parent.stdout.readline())
    assert alive(child)
    parent.send_signal(signal.SIGKILL)   # no finally, no atexit: only the death signal helps
    parent.wait()
    deadline = time.monotonic() + 10.0
    while alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    if alive(child):
        os.kill(child, signal.SIGKILL)
        raise AssertionError('the child outlived its SIGKILLed parent')


def test_stop_escalates_and_returns_the_exit_code():
    p = NodeProcess(sys.executable, args=['-c', 'import time; time.sleep(60)']).start()
    assert p.running()
    assert p.stop(timeout=2.0) != 0 and not p.running()
    with NodeProcess(sys.executable, args=['-c', 'pass']) as q:
        q.proc.wait()
    assert q.proc.returncode == 0


@pytest.fixture
def lock_dir(tmp_path, monkeypatch):
    """Private lock directory: these tests must not take domains real runs need."""
    monkeypatch.setenv(process.LOCK_DIR_ENV, str(tmp_path / 'locks'))
    return tmp_path / 'locks'


def test_private_domain_is_never_the_users(monkeypatch, lock_dir):
    for user in ('0', '60', '77', '101'):
        monkeypatch.setenv('ROS_DOMAIN_ID', user)
        with PrivateDomain() as dom:
            assert str(dom.domain_id) != user and 60 <= dom.domain_id <= 101
    env = ros_environment(42)
    assert env['ROS_DOMAIN_ID'] == '42' and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


@pytest.mark.parametrize('bad', [-1, 102, 300, 'x', '1.5', '', None, 7.0, True])
def test_domain_ids_outside_fast_dds_range_are_refused(bad):
    with pytest.raises(ValueError, match='domain id'):
        check_domain_id(bad)
    with pytest.raises(ValueError):
        ros_environment(bad) if bad is not None else ros_environment(base={})


def test_domain_ids_inside_the_range_are_accepted():
    assert [check_domain_id(d) for d in (0, 101, '42', ' 7 ')] == [0, 101, 42, 7]
    # The RTPS default port mapping: participant 0's metatraffic unicast port PB + DG d + d1
    # (7400 + 250 d + 10) must stay below Linux's ephemeral range (32768): d <= 101.
    fits = [d for d in range(0, 300) if 7400 + 250 * d + 10 < 32768]
    assert fits == list(process.DOMAIN_IDS)
    assert ros_environment(base={'ROS_DOMAIN_ID': '5'})['ROS_DOMAIN_ID'] == '5'
    with pytest.raises(ValueError, match='outside'):
        ros_environment(base={'ROS_DOMAIN_ID': '-1'})


HOLDER = """
import sys, time
from hybrid_allocator_ros.process import PrivateDomain
# No port probe: other test runs' nodes may be in private domains of their own right now.
with PrivateDomain(wait=0.0, probe=False) as dom:
    print(dom.domain_id, flush=True)
    sys.stdin.readline()
"""


def _holders(count, env):
    procs = [subprocess.Popen([sys.executable, '-c', HOLDER], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
             for _ in range(count)]
    return procs, [p.stdout.readline().strip() for p in procs]


def test_concurrent_private_domains_are_never_shared(lock_dir):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    env.pop('ROS_DOMAIN_ID')
    count = len(process.PRIVATE_DOMAINS)
    procs, ids = _holders(count, env)
    try:
        # Every domain taken, each by exactly one process (pids modulo 42 collide freely).
        assert sorted(int(i) for i in ids) == list(process.PRIVATE_DOMAINS)
        late, late_ids = _holders(1, env)
        assert late[0].wait(timeout=30) != 0 and late_ids == ['']
        # A holder killed without any cleanup frees its domain: the kernel drops the flock.
        procs[0].kill()
        procs[0].wait()
        again, again_ids = _holders(1, env)
        assert again_ids == [ids[0]]
        again[0].communicate('\n', timeout=30)
    finally:
        for p in procs[1:]:
            p.communicate('\n', timeout=30)


def test_two_holders_in_one_process_get_different_domains(lock_dir):
    with PrivateDomain(probe=False) as a, PrivateDomain(probe=False) as b:
        assert a.domain_id != b.domain_id
        held = a.domain_id
    with PrivateDomain(probe=False) as c:
        # Released on exit: the next run starting at the same place gets the same domain.
        assert c.domain_id == held


def test_a_domain_some_other_program_uses_is_skipped(lock_dir):
    import socket
    first = process._candidates('none')[0]
    # What the first participant of a domain binds (RTPS: 7400 + 250 d + 10), as a program that
    # takes no lock would.
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        squatter.bind(('0.0.0.0', 7400 + 250 * first + 10))
    except OSError:
        squatter.close()
        pytest.skip(f'domain {first} is really in use right now')
    try:
        assert process.domain_in_use(first)
        with PrivateDomain(avoid='none', wait=0.0) as dom:
            assert dom.domain_id != first
    finally:
        squatter.close()
    assert not process.domain_in_use(first)


def test_a_running_node_marks_its_domain_in_use(private_domain, lock_dir, tmp_path):
    # The probe against real Fast DDS: a node whose domain has no lock in lock_dir (this run
    # holds it in the machine's lock directory, so no other run can be there).
    domain = private_domain
    log = tmp_path / 'node.log'
    with NodeProcess('hybrid_allocator', env=ros_environment(domain), log_path=log) as node:
        deadline = time.monotonic() + 30
        while not process.domain_in_use(domain) and node.running() \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert process.domain_in_use(domain), log.read_text()
        with pytest.raises(NoPrivateDomain):
            PrivateDomain(avoid='', wait=0.0, domains=[domain]).acquire()


@pytest.fixture
def signals_at_default():
    """SIGTERM and SIGHUP at their default action for the test (a runner may ignore SIGHUP)."""
    saved = {sig: signal.signal(sig, signal.SIG_DFL) for sig in (signal.SIGTERM, signal.SIGHUP)}
    yield
    for sig, old in saved.items():
        signal.signal(sig, old)


def test_signals_as_exceptions_runs_finally_blocks(signals_at_default):
    cleaned = []
    with pytest.raises(Terminated) as info:
        with signals_as_exceptions():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
            finally:
                cleaned.append(True)
    assert cleaned == [True] and info.value.signum == signal.SIGTERM
    assert isinstance(info.value, BaseException) and not isinstance(info.value, Exception)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL


def test_signals_as_exceptions_leaves_an_ignored_signal_ignored(signals_at_default):
    """Under nohup (SIGHUP ignored) a hangup must not end the tool: it stays ignored."""
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    with signals_as_exceptions():
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN)
        os.kill(os.getpid(), signal.SIGHUP)
        time.sleep(0.05)
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_conftest_domain_comes_from_process():
    import conftest
    domain = os.environ['ROS_DOMAIN_ID']
    assert check_domain_id(domain) in process.DOMAIN_IDS and domain != '0'
    assert conftest.SESSION_DOMAIN.domain_id == int(domain)
    assert int(domain) in process.held_domains(conftest.LOCK_DIR)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_a_participant_outside_a_held_domain_is_refused(private_domain):
    import rclpy
    from rclpy.context import Context
    with PrivateDomain() as dom:
        free = dom.domain_id
    # Released, so any run may take it now: no participant of the tests may go there.
    for domain in (free, 0):
        with pytest.raises(AssertionError, match=f'DDS domain {domain}, which this test run'):
            rclpy.init(context=Context(), domain_id=domain)
        with pytest.raises(AssertionError, match=f'DDS domain {domain}, which this test run'):
            subprocess.Popen([sys.executable, '-c', ''], env=ros_environment(domain))
    for domain in (private_domain, None):   # None: the session's, from ROS_DOMAIN_ID
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        context.try_shutdown()
    subprocess.run([sys.executable, '-c', ''], env=ros_environment(private_domain), check=True)


SESSION = """
import sys
sys.path.insert(0, sys.argv[1])
import conftest
print(conftest.SESSION_DOMAIN.domain_id, flush=True)
sys.stdin.readline()
"""


def test_two_test_runs_given_one_domain_do_not_share_it(private_domain, lock_dir):
    # What a pytest session does first (conftest), twice at once, both given one ROS_DOMAIN_ID:
    # the second refuses instead of hearing the first.
    env = dict(ros_environment(private_domain), PYTHONPATH=os.pathsep.join(sys.path))
    here = os.path.dirname(os.path.abspath(__file__))

    def session():
        return subprocess.Popen([sys.executable, '-c', SESSION, here], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=env)
    first = session()
    try:
        assert first.stdout.readline().strip() == str(private_domain)
        out, err = session().communicate(timeout=60)
        assert out == '' and f'ROS_DOMAIN_ID={private_domain}: DDS domain(s)' in err, err
        assert 'unset ROS_DOMAIN_ID' in err
    finally:
        first.communicate('\n', timeout=60)
    out, err = session().communicate('\n', timeout=60)   # released with the first session
    assert out.strip() == str(private_domain), err


@pytest.mark.parametrize('argv', [
    ['--domain-id', '-1'], ['--domain-id', '102'], ['--domain-id', '300'],
    ['--domain-id', 'x'], ['--duration', 'nan'], ['--duration', 'inf'],
    ['--duration=-inf'], ['--duration', '-3'], ['--duration', '0'], ['--duration', 'soon']])
def test_sim_trial_refuses_bad_domain_and_duration_with_exit_2(argv, tmp_path, capsys):
    from hybrid_allocator_ros.sim import trial
    with pytest.raises(SystemExit) as info:
        trial.main(['arc_ccw', '--output-dir', str(tmp_path)] + argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    option, value = argv if len(argv) == 2 else argv[0].split('=')
    assert option in err and value in err


def test_sim_trial_runs_in_a_held_private_domain(tmp_path, monkeypatch, lock_dir):
    from hybrid_allocator_ros.sim import trial
    seen = []

    def fake_run_dds(scenario, accommodation, out_dir, env=None, **_kw):
        domain = int(env['ROS_DOMAIN_ID'])
        seen.append(domain)
        if domain not in process.PRIVATE_DOMAINS:
            raise KeyboardInterrupt   # --domain-id given: used as it is
        # Held for the run: a concurrent run cannot get it.
        lock = os.path.join(lock_dir, f'domain-{domain}.lock')
        fd = os.open(lock, os.O_RDONLY)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
        raise KeyboardInterrupt

    monkeypatch.setattr(trial, 'run_dds', fake_run_dds)
    assert trial.main(['arc_ccw', '--accommodation', 'on', '--output-dir', str(tmp_path)]) == 130
    assert len(seen) == 1 and seen[0] in process.PRIVATE_DOMAINS
    assert str(seen[0]) != os.environ['ROS_DOMAIN_ID']
    # Released when sim_trial returns.
    with PrivateDomain(wait=0.0) as again:
        assert again.domain_id == seen[0]
    seen.clear()
    assert trial.main(['arc_ccw', '--accommodation', 'on', '--domain-id', '33',
                       '--output-dir', str(tmp_path)]) == 130
    assert seen == [33]


def _interrupt_inside_rclpy_deserialize(monkeypatch):
    """Return what rclpy raises when Ctrl-C lands while it builds a message in Python."""
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray
    import std_msgs.msg._multi_array_layout as layout_module
    data = serialize_message(Float64MultiArray(data=[1.0, 2.0]))

    def interrupt(self, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(layout_module.MultiArrayLayout, '__init__', interrupt)
    try:
        deserialize_message(data, Float64MultiArray)
    except BaseException as exc:  # noqa: B902 - what comes out is the point
        return exc
    finally:
        monkeypatch.undo()
    raise AssertionError('the interrupt did not come out of deserialize_message')


def test_an_interrupt_a_c_extension_re_raised_is_still_an_interrupt(monkeypatch):
    # The real chain: pybind11 turns a KeyboardInterrupt raised in the message's Python
    # constructor into a TypeError (seen when sim_trial was interrupted under load).
    exc = _interrupt_inside_rclpy_deserialize(monkeypatch)
    assert not isinstance(exc, KeyboardInterrupt) and isinstance(exc, Exception)
    assert process.interrupted(exc)
    assert process.interrupted(KeyboardInterrupt())
    assert process.interrupted(process.Terminated(signal.SIGTERM))
    assert not process.interrupted(TypeError('Unable to convert function return value'))
    try:
        try:
            raise ValueError('first')
        except ValueError as first:
            raise RuntimeError('second') from first
    except RuntimeError as chained:
        assert not process.interrupted(chained)


def test_sim_trial_exits_130_when_the_interrupt_comes_out_as_another_error(
        monkeypatch, tmp_path, capsys):
    from hybrid_allocator_ros.sim import trial
    exc = _interrupt_inside_rclpy_deserialize(monkeypatch)

    def run(*args, **kwargs):
        raise exc

    monkeypatch.setattr(trial, 'run_in_process', run)
    code = trial.main(['arc_ccw', '--in-process', '--duration', '1', '--accommodation', 'on',
                       '--output-dir', str(tmp_path)])
    assert code == 130
    assert 'interrupted' in capsys.readouterr().err
