"""replay_suite: manifest, shards, parallel cases, exit codes, JUnit and JSON reports.

Most tests run the suite against a stand-in ``replay_bag`` (below) that writes the JSON report
of the ``replay_bag --json`` schema (bag-shared.md) as told by a small ``case.yaml`` in its input
"bag": the suite's own logic is tested without DDS. The last test replays real bags through the
real node when the installed replay_bag has ``--json``.
"""

import hashlib
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import time

from hybrid_allocator_ros.bag import suite
from hybrid_allocator_ros.process import find_executable
from process_util import alive, default_signals, STOP_SIGNALS
import pytest

DATA = Path(__file__).parent / 'data'

junitparser = pytest.importorskip(
    'junitparser', reason='junitparser (requirements.txt) validates the JUnit reports')

STAND_IN = textwrap.dedent('''\
    #!{python}
    """Stand-in replay_bag: behaves as INPUT/case.yaml says, writes the --json report."""
    import argparse, json, os, sys, time
    import yaml
    p = argparse.ArgumentParser()
    p.add_argument('input')
    p.add_argument('--output')
    p.add_argument('--json')
    p.add_argument('--compare')
    p.add_argument('--tolerance', type=int, default=0)
    p.add_argument('--params-file')
    p.add_argument('--remap', action='append', default=[])
    p.add_argument('--topic-prefix')
    p.add_argument('--offline', action='store_true')
    p.add_argument('--storage')
    p.add_argument('--timeout')
    a = p.parse_args()
    spec = yaml.safe_load(open(os.path.join(a.input, 'case.yaml'))) or {{}}
    log = spec.get('log')
    if log:
        with open(log, 'a') as f:
            f.write(json.dumps({{'case': a.input, 'event': 'start'}}) + '\\n')
    if spec.get('hang'):
        import signal

        def cleanup(signum, frame):
            open(spec['hang'] + '.cleaned', 'w').write(str(signum))
            sys.exit(130)

        signal.signal(signal.SIGINT, cleanup)
        # Renamed into place: the test reads it as soon as it exists, never half written.
        open(spec['hang'] + '.pid.tmp', 'w').write(str(os.getpid()))
        os.rename(spec['hang'] + '.pid.tmp', spec['hang'] + '.pid')
        time.sleep(120)
    total = 100
    for done in (25, 50, 75, 100):
        print(f'replay_bag: {{done}}/{{total}} wrench messages ({{done}}.0 %), 999 msg/s',
              file=sys.stderr, flush=True)
        time.sleep(spec.get('sleep', 0.0) / 4)
    if log and spec.get('wait_for'):
        # Parallelism without a clock: this case ends only after the other one has started.
        while sum('"start"' in line for line in open(log)) < spec['wait_for']:
            time.sleep(0.02)
    verdict = spec.get('verdict', 'agree' if a.compare else 'ok')
    code = {{'agree': 0, 'ok': 0, 'regression': 1, 'unusable': 2}}[verdict]
    mismatch = None
    if verdict == 'regression':
        mismatch = {{'index': 17, 'time_ns': 1700000000, 'tau': [100.0, -20.5, 3.25],
                    'golden': [120, -4, 0, 33], 'new': [121, -4, 0, 31]}}
    if spec.get('output_from'):
        # What replay_bag commits on a comparison regression: its output bag.
        import shutil
        shutil.copytree(spec['output_from'], a.output)
    report = {{'input': a.input, 'golden': a.compare, 'output': a.output,
              'params_file': a.params_file, 'mode': 'offline' if a.offline else 'lockstep',
              'verdict': verdict, 'exit_code': code,
              'error': spec.get('error') if verdict == 'unusable' else None,
              'counts': {{'/wrench_cmd': {{'stored': total,
                                          'replayed': spec.get('replayed', total)}}}},
              'wrenches': total, 'answered': total, 'rejected': 0, 'unanswered': 0,
              'compared': total if a.compare else 0,
              'beyond_tolerance': 1 if verdict == 'regression' else 0,
              'tolerance': a.tolerance,
              'max_diff': [1, 0, 0, 2] if a.compare else None,
              'first_mismatch': mismatch, 'wall_time_s': 0.1,
              'argv': sys.argv[1:]}}
    if not spec.get('no_json'):
        with open(a.json, 'w') as f:
            json.dump(report, f)
    if verdict == 'unusable':
        print('replay_bag: error: ' + str(spec.get('error')), file=sys.stderr)
    sys.exit(spec.get('exit', code))
''')


@pytest.fixture
def stand_in(tmp_path):
    exe = tmp_path / 'replay_bag_stand_in'
    exe.write_text(STAND_IN.format(python=sys.executable))
    exe.chmod(0o755)
    return str(exe)


def make_case(root, name, golden=True, **spec):
    bag = root / name / 'input'
    bag.mkdir(parents=True)
    (bag / 'case.yaml').write_text(json.dumps(spec))
    if golden:
        (root / name / 'golden').mkdir()
    return bag


def run_suite(*argv):
    res = subprocess.run([sys.executable, '-m', 'hybrid_allocator_ros.bag.suite', *map(str, argv)],
                         capture_output=True, text=True, timeout=300)
    return res


def write_manifest(path, text):
    path.write_text(textwrap.dedent(text))
    return path


def test_every_case_agrees_exit_0_with_junit_and_json(tmp_path, stand_in):
    for name in ('a', 'b', 'c'):
        make_case(tmp_path / 'bags', name)
    junit, js = tmp_path / 'r.xml', tmp_path / 'r.json'
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--junit-xml', junit,
                    '--json', js)
    assert res.returncode == 0, res.stderr
    assert [line.split()[0] for line in res.stdout.splitlines()[3:6]] == ['a', 'b', 'c']
    assert 'agree' in res.stdout and '1 0 0 2' in res.stdout
    xml = junitparser.JUnitXml.fromfile(str(junit))
    cases = [c for s in xml for c in s]
    assert [c.name for c in cases] == ['a', 'b', 'c']
    assert all(c.is_passed for c in cases)
    assert all('counts: {"/wrench_cmd": {"stored": 100, "replayed": 100}}' in c.system_out
               and 'command: [' in c.system_out for c in cases)
    report = json.loads(js.read_text())
    assert report['exit_code'] == 0 and [c['verdict'] for c in report['cases']] == ['agree'] * 3


def test_a_regression_exits_1_and_the_junit_failure_names_the_first_mismatch(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'good')
    make_case(tmp_path / 'bags', 'bad', verdict='regression')
    junit = tmp_path / 'r.xml'
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--junit-xml', junit)
    assert res.returncode == 1, res.stderr
    xml = junitparser.JUnitXml.fromfile(str(junit))
    (s,) = list(xml)
    assert (s.tests, s.failures, s.errors) == (2, 1, 0)
    bad = next(c for c in s if c.name == 'bad')
    (failure,) = bad.result
    assert isinstance(failure, junitparser.Failure)
    for text in ('#17', '1700000000', '100, -20.5, 3.25', '[120, -4, 0, 33]', '[121, -4, 0, 31]'):
        assert text in failure.message


def test_plot_dir_draws_the_regressing_cases_only(tmp_path, stand_in):
    # replay_bag is never asked to plot (a passing case would pay for a plot thrown away);
    # the suite draws a regressing case's plot from the output bag replay_bag committed.
    sweep = DATA / 'region_sweep'
    make_case(tmp_path, 'good', golden=False)
    make_case(tmp_path, 'bad', golden=False, verdict='regression',
              output_from=str(sweep / 'golden_eps_0.1'))
    make_case(tmp_path, 'stalled', golden=False, verdict='regression')   # no output bag
    manifest = write_manifest(tmp_path / 'suite.yaml', f"""\
        cases:
          - {{name: good, input: good/input, golden: {sweep}/golden}}
          - {{name: bad, input: bad/input, golden: {sweep}/golden}}
          - {{name: stalled, input: stalled/input, golden: {sweep}/golden}}
        """)
    plots, js = tmp_path / 'plots', tmp_path / 'r.json'
    res = run_suite(manifest, '--replay-bag', stand_in, '--plot-dir', plots, '--json', js)
    assert res.returncode == 1, res.stderr
    cases = {c['name']: c for c in json.loads(js.read_text())['cases']}
    assert not any('--plot' in c['command'] for c in cases.values())
    assert [p.name for p in plots.iterdir()] == ['bad.png']
    assert (plots / 'bad.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert [cases[n]['plot'] for n in ('good', 'bad', 'stalled')] == [
        None, str(plots / 'bad.png'), None]
    assert 'stalled: no plot (no output bag' in res.stderr


def test_the_suite_plots_what_replay_bag_plots(tmp_path):
    # The independent reference: the pairs replay_bag --plot collects while it replays.
    from hybrid_allocator_ros.bag import plot, replay
    from hybrid_allocator_ros.bag.topics import TopicMap
    for case, golden, params in (('region_sweep', 'golden', 'scaling.yaml'),
                                 ('fault_steps_s2', 'golden', 'scaling.yaml'),
                                 ('region_sweep', 'golden_eps_0.1', None)):
        out = tmp_path / f'{case}_{golden}.out'
        argv = [str(DATA / case / 'input'), '--output', str(out), '--offline', '--quiet',
                '--compare', str(DATA / case / golden), '--plot', str(tmp_path / 'p.png')]
        argv += ['--params-file', str(DATA / 'params' / params)] if params else []
        run = replay.Replay(replay.build_parser().parse_args(argv))
        assert run.run() == (1 if params else 0)
        drawn = plot.bag_plot_data(out, DATA / case / golden, TopicMap())
        want = run.plot_data
        assert len(want['times']) > 200
        for key in ('times', 'golden', 'new', 'start_ns'):
            assert drawn[key] == want[key], (case, key)
        # The output bag also holds the start-up echo, at the first fault's time.
        assert dict(drawn['faults']) == dict(want['faults'])


def test_an_unusable_input_exits_2_even_next_to_a_regression(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'bad', verdict='regression')
    make_case(tmp_path / 'bags', 'broken', verdict='unusable',
              error='/x/input: metadata.yaml says 300 messages, the storage holds 0')
    junit, js = tmp_path / 'r.xml', tmp_path / 'r.json'
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--junit-xml', junit,
                    '--json', js)
    assert res.returncode == 2, res.stderr
    assert 'storage holds 0' in res.stdout
    (s,) = list(junitparser.JUnitXml.fromfile(str(junit)))
    assert (s.failures, s.errors) == (1, 1)
    broken = next(c for c in s if c.name == 'broken')
    assert isinstance(broken.result[0], junitparser.Error)
    assert 'storage holds 0' in broken.result[0].message
    assert json.loads(js.read_text())['exit_code'] == 2


def test_a_replay_bag_without_its_report_is_never_a_pass(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'silent', no_json=True)
    make_case(tmp_path / 'bags', 'liar', exit=1)   # report says 0, process says 1
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--json', tmp_path / 'r.json')
    cases = {c['name']: c for c in json.loads((tmp_path / 'r.json').read_text())['cases']}
    assert cases['silent']['verdict'] == 'unusable'
    assert 'no JSON report' in cases['silent']['error']
    assert cases['liar']['verdict'] == 'regression'
    assert res.returncode == 2


def test_the_json_report_has_the_documented_keys_for_every_case(tmp_path, stand_in):
    # docs/bag_suite.md is the schema: every case carries every key, reported or not.
    doc = (Path(__file__).parent.parent / 'docs' / 'bag_suite.md').read_text()
    para = doc.split('**`--json FILE`**', 1)[1].split('\n\n', 1)[0]
    top = para.split('a list with one object', 1)[0]
    per_case = para.split('did not report it):', 1)[1].split('. `exit_code` is', 1)[0]
    import re
    top_keys, case_keys = (re.findall(r'`(\w+)`', text) for text in (top, per_case))
    make_case(tmp_path / 'bags', 'silent', no_json=True)
    make_case(tmp_path / 'bags', 'fine')
    run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--json', tmp_path / 'r.json')
    report = json.loads((tmp_path / 'r.json').read_text())
    assert set(report) == set(top_keys) and len(case_keys) > 15
    for case in report['cases']:
        assert sorted(case) == sorted(case_keys), case['name']


def test_a_pass_with_messages_not_replayed_is_unusable(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'short', replayed=99)
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--json', tmp_path / 'r.json')
    assert res.returncode == 2
    (case,) = json.loads((tmp_path / 'r.json').read_text())['cases']
    assert case['verdict'] == 'unusable'
    assert '/wrench_cmd: replayed 99 of 100 stored messages' in case['error']


def test_cases_run_in_parallel(tmp_path, stand_in):
    # Each case waits until both have started: with --jobs 1 this would never finish, so the
    # case's own wait_for loop is bounded by the test timeout of run_suite.
    log = tmp_path / 'events.log'
    for name in ('x', 'y'):
        make_case(tmp_path / 'bags', name, log=str(log), wait_for=2)
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--jobs', '2')
    assert res.returncode == 0, res.stderr
    assert sum('"start"' in line for line in log.read_text().splitlines()) == 2


def test_manifest_options_reach_replay_bag(tmp_path, stand_in):
    make_case(tmp_path, 'one', log=str(tmp_path / 'log'))
    (tmp_path / 'p.yaml').write_text('hybrid_allocator:\n  ros__parameters: {}\n')
    manifest = write_manifest(tmp_path / 'suite.yaml', """\
        defaults:
          params_file: p.yaml
          tolerance: 2
        cases:
          - name: first
            input: one/input
            golden: one/golden
            remap: ['/rov/wrench_cmd:=wrench_cmd']
            topic_prefix: /rov
          - name: second
            input: one/input
            params_file: null
            tolerance: 0
        """)
    res = run_suite(manifest, '--replay-bag', stand_in, '--offline', '--json', tmp_path / 'r.json')
    assert res.returncode == 0, res.stderr
    argvs = {c['name']: c['command'][1:]
             for c in json.loads((tmp_path / 'r.json').read_text())['cases']}
    first, second = argvs['first'], argvs['second']
    assert first[first.index('--compare') + 1] == str(tmp_path / 'one' / 'golden')
    assert first[first.index('--params-file') + 1] == str(tmp_path / 'p.yaml')
    assert first[first.index('--tolerance') + 1] == '2'
    assert first[first.index('--remap') + 1] == '/rov/wrench_cmd:=wrench_cmd'
    assert first[first.index('--topic-prefix') + 1] == '/rov'
    assert '--offline' in first and '--offline' in second
    assert '--compare' not in second and '--params-file' not in second
    assert 'offline' in res.stdout


def test_names_that_sanitise_alike_get_their_own_files(tmp_path, stand_in):
    make_case(tmp_path, 'one')
    manifest = write_manifest(tmp_path / 'suite.yaml', """\
        cases:
          - {name: 'a/b', input: one/input, golden: one/golden}
          - {name: 'a_b', input: one/input, golden: one/golden}
        """)
    out = tmp_path / 'out'
    res = run_suite(manifest, '--replay-bag', stand_in, '--output-dir', out)
    assert res.returncode == 0, res.stdout + res.stderr
    assert sorted(p.name for p in out.glob('*.json')) == ['a_b-2.json', 'a_b.json']


def test_a_replay_bag_that_is_not_executable_is_a_usage_error(tmp_path):
    make_case(tmp_path / 'bags', 'a')
    (tmp_path / 'not_exe').write_text('')
    res = run_suite(tmp_path / 'bags', '--replay-bag', tmp_path / 'not_exe')
    assert res.returncode == 2 and 'not an executable' in res.stderr


@pytest.mark.parametrize('text, line, words', [
    ('cases:\n  - input: a/input\n    tolerence: 1\n', 3, 'unknown key'),
    ('cases:\n  - input: a/input\n  - golden: a/golden\n', 3, 'without "input"'),
    ('cases:\n  - input: a/input\n    tolerance: -1\n', 3, 'tolerance must be >= 0'),
    ('cases:\n  - input: a/input\n    tolerance: x\n', 3, 'tolerance must be int'),
    ('cases:\n  - input: a/input\n  - input: a/input\n', 3, 'used twice'),
    ('cases:\n  - input: a/input\n\n  - input: nowhere\n', 4, 'does not exist'),
    ('cases:\n  - input: a/input\n    remap: [wrench]\n', 3, 'not of the form FROM:=TO'),
    ('cases:\n  - input: a/input\n    remap: ["wrench:= "]\n', 3, 'has an empty side'),
    ('cases:\n  - input: a/input\n   golden: [\n', 3, 'not valid YAML'),
    ('defaults:\n  tolerance: 1\n  input: x\ncases: []\n', 3, 'unknown key'),
    ('cases: []\n', 1, 'non-empty list'),
    ('cases:\n  - input: a/input\ncases:\n  - input: a/input\n', 3, 'given twice'),
])
def test_a_manifest_error_names_the_line(tmp_path, stand_in, text, line, words):
    make_case(tmp_path, 'a')
    manifest = write_manifest(tmp_path / 'suite.yaml', text)
    res = run_suite(manifest, '--replay-bag', stand_in)
    assert res.returncode == 2
    assert f'{manifest}:{line}:' in res.stderr and words in res.stderr, res.stderr


@pytest.mark.parametrize('sig', STOP_SIGNALS)
def test_a_signal_stops_every_running_case_and_exits_130(tmp_path, stand_in, sig):
    marks = [tmp_path / f'hang{k}' for k in range(2)]
    for k, mark in enumerate(marks):
        make_case(tmp_path / 'bags', f'h{k}', hang=str(mark))
    proc = subprocess.Popen([sys.executable, '-m', 'hybrid_allocator_ros.bag.suite',
                             str(tmp_path / 'bags'), '--replay-bag', stand_in, '--jobs', '2',
                             '--json', str(tmp_path / 'r.json')],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    deadline = time.monotonic() + 60
    while not all(Path(f'{m}.pid').exists() for m in marks) and time.monotonic() < deadline:
        time.sleep(0.05)
    pids = [int(Path(f'{m}.pid').read_text()) for m in marks]
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    # Each replay_bag was asked to clean up (SIGINT) and is gone; no report claims a verdict.
    assert [Path(f'{m}.cleaned').read_text() for m in marks] == [str(int(signal.SIGINT))] * 2
    assert not any(alive(pid) for pid in pids)
    assert not (tmp_path / 'r.json').exists()
    assert 'interrupted' in err


def test_cases_get_sigint_even_when_the_suite_was_started_with_it_ignored(tmp_path, stand_in):
    # A shell's background job inherits SIGINT ignored; the suite's cases must not.
    mark = tmp_path / 'hang'
    make_case(tmp_path / 'bags', 'h', hang=str(mark))
    proc = subprocess.Popen([sys.executable, '-m', 'hybrid_allocator_ros.bag.suite',
                             str(tmp_path / 'bags'), '--replay-bag', stand_in],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 60
    while not Path(f'{mark}.pid').exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert Path(f'{mark}.cleaned').read_text() == str(int(signal.SIGINT))


def test_a_case_past_its_timeout_is_stopped_and_a_regression(tmp_path, stand_in):
    mark = tmp_path / 'hang'
    make_case(tmp_path / 'bags', 'stuck', hang=str(mark))
    make_case(tmp_path / 'bags', 'fine')
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--case-timeout', '1',
                    '--json', tmp_path / 'r.json')
    assert res.returncode == 1, res.stderr
    cases = {c['name']: c for c in json.loads((tmp_path / 'r.json').read_text())['cases']}
    assert cases['stuck']['verdict'] == 'regression'
    assert '--case-timeout 1 s' in cases['stuck']['error']
    assert Path(f'{mark}.cleaned').exists()   # stopped with SIGINT, so it cleaned up
    assert cases['fine']['verdict'] == 'agree'
    assert not alive(int(Path(f'{mark}.pid').read_text()))


def test_progress_bars_on_a_terminal(tmp_path, stand_in):
    import pty
    make_case(tmp_path / 'bags', 'tty_case')
    leader, follower = pty.openpty()
    proc = subprocess.Popen([sys.executable, '-m', 'hybrid_allocator_ros.bag.suite',
                             str(tmp_path / 'bags'), '--replay-bag', stand_in],
                            stdout=subprocess.PIPE, stderr=follower, text=True)
    os.close(follower)
    out, _ = proc.communicate(timeout=120)
    seen = b''
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:
            break
        if not chunk:
            break
        seen += chunk
    os.close(leader)
    text = seen.decode()
    assert proc.returncode == 0, text
    assert '\x1b[2K' in text and 'tty_case [' in text and '100/100' in text
    assert 'replay_suite: tty_case: started' not in text   # bars, not plain lines
    assert 'agree' in out


def _names(cases):
    return [c.name for c in cases]


def test_shards_are_disjoint_complete_and_stable(tmp_path):
    cases = [suite.Case(name=f'case_{k:03d}', input_bag='x') for k in range(60)]
    shards = [_names(suite.select_shard(cases, (k, 4))) for k in range(1, 5)]
    assert sorted(sum(shards, [])) == _names(cases)
    assert all(shards) and len(set(sum(shards, []))) == 60
    # The documented rule, computed independently: SHA-256 of the name, first 8 bytes, mod N.
    for c in cases:
        digest = int(hashlib.sha256(c.name.encode()).hexdigest()[:16], 16)
        assert c.name in shards[digest % 4]
    # Adding a case moves no other case.
    more = _names(suite.select_shard(cases + [suite.Case(name='new', input_bag='x')], (2, 4)))
    assert [n for n in more if n != 'new'] == shards[1]


def test_shard_assignment_does_not_depend_on_the_hash_seed(tmp_path, stand_in):
    for k in range(12):
        make_case(tmp_path / 'bags', f'bag{k}')
    listed = []
    for seed in ('0', '1', '12345'):
        res = subprocess.run(
            [sys.executable, '-m', 'hybrid_allocator_ros.bag.suite', str(tmp_path / 'bags'),
             '--shard', '2/3', '--list'], capture_output=True, text=True, timeout=60,
            env=dict(os.environ, PYTHONHASHSEED=seed))
        assert res.returncode == 0, res.stderr
        listed.append(res.stdout.split())
    assert listed[0] == listed[1] == listed[2] and 0 < len(listed[0]) < 12


@pytest.mark.parametrize('bad', ['0/3', '4/3', '1', 'a/b', '2/0'])
def test_bad_shards_are_usage_errors(tmp_path, stand_in, bad):
    make_case(tmp_path / 'bags', 'a')
    res = run_suite(tmp_path / 'bags', '--shard', bad, '--replay-bag', stand_in)
    assert res.returncode == 2 and '--shard' in res.stderr


def test_progress_is_plain_lines_when_not_a_tty(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'a')
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in)
    assert '\x1b[' not in res.stderr
    assert 'replay_suite: a: started' in res.stderr
    assert 'replay_suite: a: agree' in res.stderr


def test_progress_board_draws_one_bar_per_case_on_a_tty():
    import io
    from hybrid_allocator_ros.bag.progress import parse_progress, ProgressBoard
    out = io.StringIO()
    board = ProgressBoard(['a', 'bb'], stream=out, tty=True)
    board.start('a')
    board.start('bb')
    board.update('a', *parse_progress('replay_bag: 50/200 wrench messages (25.0 %), 9 msg/s'))
    board.finish('bb', 'regression', 1.5)
    last = out.getvalue().rsplit('\x1b[2F', 1)[1]
    lines = last.replace('\x1b[2K', '').splitlines()
    assert lines[0].startswith('a ') and '50/200' in lines[0] and '25.0 %' in lines[0]
    assert lines[1].startswith('bb') and 'regression (1.5 s)' in lines[1]


def _replay_bag_has_json():
    try:
        exe = find_executable('replay_bag')
    except FileNotFoundError:
        return False
    res = subprocess.run([exe, '--help'], capture_output=True, text=True, timeout=60)
    return '--json' in res.stdout


@pytest.mark.skipif(not _replay_bag_has_json(), reason='replay_bag --json not there yet')
def test_real_bags_through_the_real_node(tmp_path):
    manifest = write_manifest(tmp_path / 'suite.yaml', f"""\
        cases:
          - name: fault_steps_s2
            input: {DATA}/fault_steps_s2/input
            golden: {DATA}/fault_steps_s2/golden
          - name: region_sweep_scaling
            input: {DATA}/region_sweep/input
            golden: {DATA}/region_sweep/golden
            params_file: {DATA}/params/scaling.yaml
        """)
    junit = tmp_path / 'r.xml'
    res = run_suite(manifest, '--junit-xml', junit, '--json', tmp_path / 'r.json',
                    '--plot-dir', tmp_path / 'plots')
    cases = {c['name']: c for c in json.loads((tmp_path / 'r.json').read_text())['cases']}
    assert cases['fault_steps_s2']['verdict'] == 'agree', res.stdout + res.stderr
    # mode: scaling changes every command outside Phi (region_sweep has 48 of them): a
    # regression against the default golden, with its plot.
    sweep = cases['region_sweep_scaling']
    assert sweep['verdict'] == 'regression', res.stdout + res.stderr
    assert sweep['first_mismatch']['golden'] != sweep['first_mismatch']['new']
    assert res.returncode == 1
    assert [p.name for p in (tmp_path / 'plots').iterdir()] == ['region_sweep_scaling.png']
    assert len(list(junitparser.JUnitXml.fromfile(str(junit)))[0]) == 2


def test_an_unwritable_report_is_exit_2_before_any_case_runs(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'a')
    for option in ('--junit-xml', '--json'):
        res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, option,
                        '/nonexistent/dir/report')
        assert res.returncode == 2, res.stderr
        assert f'{option} /nonexistent/dir/report: cannot write there' in res.stderr
        assert 'Traceback' not in res.stderr
        assert 'agree' not in res.stdout   # refused before the cases, not after


def test_a_plot_dir_that_cannot_be_made_is_exit_2_before_any_case_runs(tmp_path, stand_in):
    make_case(tmp_path / 'bags', 'a')
    (tmp_path / 'file').write_text('')
    res = run_suite(tmp_path / 'bags', '--replay-bag', stand_in, '--plot-dir',
                    tmp_path / 'file' / 'plots')
    assert res.returncode == 2, res.stderr
    assert '--plot-dir' in res.stderr and 'cannot create it' in res.stderr
    assert 'Traceback' not in res.stderr and 'agree' not in res.stdout
