"""
``replay_suite``: replay a suite of bags through the allocator node, one verdict for CI.

    replay_suite MANIFEST.yaml | DIRECTORY [--jobs N] [--shard K/N] [--offline]
                 [--setpoints-only] [--junit-xml FILE] [--json FILE] [--plot-dir DIR]
                 [--output-dir DIR]

Each case is one ``replay_bag`` subprocess (``replay_bag INPUT --output ... --compare GOLDEN
--json ...``), so every case gets replay_bag's own checks (counts, stalled node, OS errors) and
its own private DDS domain (replay_bag holds a ``process.PrivateDomain``: concurrent cases never
share one). Up to ``--jobs`` cases (default: all cores) run at once.

A manifest (YAML)::

    defaults:                  # optional: applied to every case
      params_file: params/eps_0.1.yaml
      tolerance: 0
    cases:
      - name: arc_ht1_off      # optional: default the input's directory name
        input: arc_ht1_off/input
        golden: arc_ht1_off/golden       # optional: without it the case only replays
        params_file: null                # null: the node's defaults
        remap: ['/rov/wrench_cmd:=wrench_cmd']
        topic_prefix: /rov
        tolerance: 1

Relative paths are relative to the manifest's directory. A DIRECTORY instead of a manifest: every
subdirectory NAME holding a bag ``NAME/input`` is a case, with golden ``NAME/golden`` and
parameter file ``NAME/params.yaml`` when they exist.

Exit status: 0 every case passed (agree; ok for a case without golden), 1 a case regressed (and
none was unusable), 2 a case's input was unusable or the manifest/usage is wrong (an incomplete
suite has no verdict, so 2 wins over 1), 130 interrupted (every replay_bag stopped first).
"""

import argparse
from dataclasses import dataclass, field
import hashlib
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time

import yaml

from . import report
from .progress import parse_progress, ProgressBoard
from .topics import parse_remaps, TopicMap
from ..process import die_with_parent, find_executable, interrupted, signals_as_exceptions

PROG = 'replay_suite'
EXIT_OK, EXIT_REGRESSION, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

CASE_KEYS = ('name', 'input', 'golden', 'params_file', 'remap', 'topic_prefix', 'tolerance')
DEFAULT_KEYS = ('params_file', 'remap', 'topic_prefix', 'tolerance')
VERDICT_CODES = {'agree': EXIT_OK, 'ok': EXIT_OK, 'regression': EXIT_REGRESSION}


class ManifestError(Exception):
    """A manifest that cannot be used; the message names the file and line."""


class UsageError(Exception):
    """Bad command line: exit status 2."""


@dataclass
class Case:
    """One replay: paths are absolute, ``line`` is where the manifest defines it (or None)."""

    name: str
    input_bag: str
    golden: str = None
    params_file: str = None
    remap: list = field(default_factory=list)
    topic_prefix: str = None
    tolerance: int = 0
    line: int = None


def _where(path, node):
    return f'{path}:{node.start_mark.line + 1}'


def _scalar(path, node, key, kinds):
    """Return the Python value of a scalar node, checked against ``kinds`` ('str', 'int')."""
    if not isinstance(node, yaml.ScalarNode):
        raise ManifestError(f'{_where(path, node)}: {key} must be a single value')
    value = yaml.safe_load(yaml.serialize(node))
    if value is None and 'null' in kinds:
        return None
    if 'int' in kinds and isinstance(value, int) and not isinstance(value, bool):
        return value
    if 'str' in kinds and isinstance(value, str):
        return value
    raise ManifestError(f'{_where(path, node)}: {key} must be {" or ".join(kinds)}, '
                        f'not {node.value!r}')


def _mapping(path, node, what, allowed):
    if not isinstance(node, yaml.MappingNode):
        raise ManifestError(f'{_where(path, node)}: {what} must be a mapping (key: value)')
    out = {}
    for key_node, value_node in node.value:
        key = key_node.value
        if key not in allowed:
            raise ManifestError(f'{_where(path, key_node)}: unknown key {key!r} in {what} '
                                f'(allowed: {", ".join(allowed)})')
        if key in out:
            raise ManifestError(f'{_where(path, key_node)}: {key!r} given twice in {what}')
        out[key] = (key_node, value_node)
    return out


def _field(path, key, key_node, node):
    if key == 'remap':
        items = node.value if isinstance(node, yaml.SequenceNode) else [node]
        remap = [_scalar(path, n, 'remap', ('str',)) for n in items]
        for n, r in zip(items, remap):
            try:
                parse_remaps([r])   # replay_bag's own rule, reported at the manifest's line
            except ValueError as exc:
                raise ManifestError(f'{_where(path, n)}: {exc}') from None
        return remap
    if key == 'tolerance':
        value = _scalar(path, node, key, ('int',))
        if value < 0:
            raise ManifestError(f'{_where(path, node)}: tolerance must be >= 0')
        return value
    nullable = ('str', 'null') if key in ('golden', 'params_file', 'topic_prefix') else ('str',)
    return _scalar(path, node, key, nullable)


def _resolve(base, value):
    if value is None:
        return None
    p = Path(os.path.expanduser(value))
    return str(p if p.is_absolute() else (base / p))


def load_manifest(path):
    """Return the cases of a YAML manifest; ManifestError names the line of any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f'{path}: cannot read the manifest ({exc})') from exc
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        line = f':{mark.line + 1}' if mark is not None else ''
        raise ManifestError(f'{path}{line}: not valid YAML ({getattr(exc, "problem", exc)})') \
            from exc
    if root is None:
        raise ManifestError(f'{path}:1: empty manifest (expected "cases:" and a list)')
    top = _mapping(path, root, 'the manifest', ('defaults', 'cases'))
    if 'cases' not in top:
        raise ManifestError(f'{_where(path, root)}: no "cases:" list')
    base = path.parent.resolve()
    defaults = {}
    if 'defaults' in top:
        for key, (key_node, node) in _mapping(path, top['defaults'][1], 'defaults',
                                              DEFAULT_KEYS).items():
            defaults[key] = (_field(path, key, key_node, node), node)
    cases_node = top['cases'][1]
    if not isinstance(cases_node, yaml.SequenceNode) or not cases_node.value:
        raise ManifestError(f'{_where(path, cases_node)}: "cases" must be a non-empty list')
    cases, names = [], {}
    for item in cases_node.value:
        fields = _mapping(path, item, 'a case', CASE_KEYS)
        if 'input' not in fields:
            raise ManifestError(f'{_where(path, item)}: case without "input"')
        values = {k: v for k, (v, _n) in defaults.items()}
        nodes = {k: n for k, (_v, n) in defaults.items()}
        for key, (key_node, node) in fields.items():
            values[key] = _field(path, key, key_node, node)
            nodes[key] = node
        for key in ('input', 'golden', 'params_file'):
            if values.get(key) is None:
                continue
            values[key] = _resolve(base, values[key])
            if not os.path.exists(values[key]):
                raise ManifestError(f'{_where(path, nodes[key])}: {key} {values[key]} '
                                    'does not exist')
        name = values.get('name') or _default_name(values['input'])
        if name in names:
            raise ManifestError(f'{_where(path, item)}: case name {name!r} used twice (first '
                                f'at line {names[name]}); give each case a unique "name"')
        names[name] = item.start_mark.line + 1
        values['name'] = name
        values['input_bag'] = values.pop('input')
        cases.append(Case(line=item.start_mark.line + 1, **values))
    return cases


def _default_name(input_path):
    p = Path(input_path)
    # NAME/input -> NAME (the directory convention); otherwise the bag's own name.
    return p.parent.name if p.name == 'input' and p.parent.name else p.name.split('.')[0]


def discover(directory):
    """Return the cases of a directory: NAME/input, NAME/golden, NAME/params.yaml."""
    directory = Path(directory).resolve()
    cases = []
    for sub in sorted(p for p in directory.iterdir() if p.is_dir()):
        bag = sub / 'input'
        if not bag.exists():
            continue
        golden = sub / 'golden'
        params = sub / 'params.yaml'
        cases.append(Case(name=sub.name, input_bag=str(bag),
                          golden=str(golden) if golden.exists() else None,
                          params_file=str(params) if params.exists() else None))
    if not cases:
        raise ManifestError(f'{directory}: no case (expected subdirectories NAME/input)')
    return cases


def parse_shard(text):
    """Return (K, N) from 'K/N' with 1 <= K <= N; ValueError otherwise."""
    try:
        k, n = (int(x, 10) for x in text.split('/'))
    except ValueError:
        raise ValueError(f'--shard {text!r}: expected K/N, e.g. 2/4') from None
    if not 1 <= k <= n:
        raise ValueError(f'--shard {text!r}: need 1 <= K <= N')
    return k, n


def shard_of(name, count):
    """Return the shard (1..count) of a case: SHA-256 of its name, never Python's salted hash.

    The same case lands in the same shard on every machine and run, and adding a case moves no
    other case.
    """
    digest = hashlib.sha256(name.encode('utf-8')).digest()
    return int.from_bytes(digest[:8], 'big') % count + 1


def select_shard(cases, shard):
    """Return the cases of shard (K, N), in manifest order."""
    if shard is None:
        return list(cases)
    k, n = shard
    return [c for c in cases if shard_of(c.name, n) == k]


def _safe(name):
    return ''.join(ch if ch.isalnum() or ch in '-_.' else '_' for ch in name) or 'case'


def file_stems(cases):
    """Return {case name: a file name stem}, unique even where two names sanitise alike."""
    stems, taken = {}, set()
    for case in cases:
        stem, k = _safe(case.name), 1
        while stem in taken:
            k += 1
            stem = f'{_safe(case.name)}-{k}'
        taken.add(stem)
        stems[case.name] = stem
    return stems


def _child_setup():
    # A suite started in the background of a shell inherits SIGINT ignored, and so would every
    # replay_bag: restore the default so that the SIGINT the suite forwards reaches it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith('linux'):
        die_with_parent()


class CaseRun:
    """One running ``replay_bag`` subprocess and what it reported."""

    def __init__(self, case, argv, json_path, output, board):
        self.case = case
        self.argv = argv
        self.json_path = json_path
        self.output = output
        self.board = board
        self.proc = None
        self.stderr_tail = []
        self._reader = None
        self.t0 = None
        self.wall = None
        self.timed_out = None
        self._signalled = None

    def start(self):
        """Start replay_bag (from the main thread: the death signal follows the starter)."""
        self.t0 = time.monotonic()
        self.board.start(self.case.name)
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True, errors='replace', start_new_session=True,
            preexec_fn=_child_setup)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        return self

    def _read(self):
        for line in self.proc.stderr:
            progress = parse_progress(line)
            if progress is not None:
                self.board.update(self.case.name, *progress)
            else:
                self.stderr_tail = (self.stderr_tail + [line.rstrip('\n')])[-20:]

    def poll(self):
        """Return the exit code once the process ended (and its stderr is read), else None."""
        code = self.proc.poll()
        if code is None:
            return None
        self._reader.join()
        if self.wall is None:
            self.wall = time.monotonic() - self.t0
        return code

    def interrupt(self, sig=signal.SIGINT):
        """Ask replay_bag to stop (SIGINT: it removes its partial output and stops its node)."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def check_deadline(self, limit):
        """Stop a case that has run longer than ``limit`` seconds (SIGINT, SIGTERM, SIGKILL)."""
        if limit is None or self.proc.poll() is not None:
            return
        elapsed = time.monotonic() - self.t0
        if self.timed_out is None and elapsed > limit:
            self.timed_out = limit
            self._signalled = signal.SIGINT
            self.interrupt()
        elif self.timed_out is not None and elapsed > limit + 15.0:
            self.kill()
        elif self._signalled == signal.SIGINT and elapsed > limit + 5.0:
            self._signalled = signal.SIGTERM
            self.interrupt(signal.SIGTERM)

    def kill(self):
        """Last resort for a replay_bag that ignores SIGINT."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()

    def result(self):
        """Return the case result dict (replay_bag's JSON report, checked against its exit)."""
        code = self.proc.returncode
        case = self.case
        res = {'name': case.name, 'input': case.input_bag, 'golden': case.golden,
               'params_file': case.params_file, 'line': case.line, 'exit_code': code,
               'wall_time_s': round(self.wall, 3), 'command': self.argv,
               'compared': None, 'max_diff': None, 'first_mismatch': None,
               'beyond_tolerance': None, 'tolerance': case.tolerance, 'error': None,
               'counts': None, 'mode': None, 'plot': None, 'wrenches': None,
               'answered': None, 'rejected': None, 'unanswered': None}
        data, why = None, None
        try:
            with open(self.json_path, encoding='utf-8') as f:
                data = json.load(f)
        except FileNotFoundError:
            why = 'wrote no JSON report'
        except (OSError, ValueError) as exc:
            why = f'wrote an unreadable JSON report ({exc})'
        if data is not None and data.get('exit_code') != code:
            why = f'JSON report says exit {data.get("exit_code")}, the process exited {code}'
            data = None
        tail = '; '.join(line for line in self.stderr_tail if line.strip())[-600:]
        if self.timed_out is not None:
            # Like a stalled node in replay_bag: the code under test did not answer, exit 1.
            res['verdict'] = 'regression'
            res['error'] = (f'no verdict within --case-timeout {self.timed_out:g} s '
                            f'(replay_bag stopped, exit {code})' + (f': {tail}' if tail else ''))
            return res
        if data is None:
            # Without its report the suite cannot vouch for the case: only a regression that
            # replay_bag itself signalled (exit 1) stays a regression.
            res['verdict'] = 'regression' if code == EXIT_REGRESSION else 'unusable'
            res['error'] = f'replay_bag exited {code} and {why}' + (f': {tail}' if tail else '')
            return res
        for key in ('compared', 'max_diff', 'first_mismatch', 'beyond_tolerance', 'counts',
                    'mode', 'tolerance', 'error', 'answered', 'rejected', 'unanswered',
                    'wrenches'):
            if key in data:
                res[key] = data[key]
        verdict = data.get('verdict')
        if verdict not in ('agree', 'ok', 'regression', 'unusable'):
            res['verdict'] = 'unusable'
            res['error'] = f'replay_bag reported an unknown verdict {verdict!r}'
        else:
            res['verdict'] = verdict
        short = {t: c for t, c in (res.get('counts') or {}).items()
                 if isinstance(c, dict) and c.get('stored') != c.get('replayed')}
        if res['verdict'] in report.PASSING and short:
            # A pass means every stored message was replayed once; the suite checks it again.
            res['verdict'] = 'unusable'
            res['error'] = '; '.join(f'{t}: replayed {c.get("replayed")} of {c.get("stored")} '
                                     'stored messages' for t, c in sorted(short.items())) + \
                f' (replay_bag reported {verdict})'
        if res['verdict'] not in report.PASSING and not res['error'] and tail:
            res['error'] = tail
        return res


def build_parser():
    """Return the argument parser."""
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Replay a suite of bags (a YAML manifest or a directory of cases) through\n'
        'the hybrid_allocator node, in parallel, each case its own replay_bag in its own\n'
        'private DDS domain. Exit 0: every case passed, 1: a regression, 2: an unusable\n'
        'input or usage (also beside a regression: the suite has no verdict), 130:\n'
        'interrupted.')
    p.add_argument('suite', metavar='MANIFEST|DIR', help='YAML manifest or directory of cases')
    p.add_argument('--jobs', '-j', type=int, default=os.cpu_count() or 1, metavar='N',
                   help='cases run at once (default: the number of cores, %(default)s)')
    p.add_argument('--shard', metavar='K/N',
                   help='run only shard K of N (by a stable hash of the case name)')
    p.add_argument('--offline', action='store_true',
                   help="replay_bag --offline: the core and the node's conversions without DDS "
                   '(fast first check; does not exercise the node)')
    p.add_argument('--setpoints-only', action='store_true',
                   help='replay_bag --setpoints-only: await and record only the setpoints (and '
                   'the fault-state echo), not the tuning topics (faster; --compare checks '
                   'setpoints either way)')
    p.add_argument('--junit-xml', metavar='FILE', help='write a JUnit XML report')
    p.add_argument('--json', metavar='FILE', help='write a JSON report')
    p.add_argument('--plot-dir', metavar='DIR',
                   help="write each regressing case's plot here (NAME.png; passing cases "
                   'are not plotted)')
    p.add_argument('--output-dir', metavar='DIR',
                   help="keep each case's output bag and JSON report here (default: a "
                   'temporary directory, removed at the end)')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default=None,
                   help="storage of the output bags (default: replay_bag's)")
    p.add_argument('--timeout', type=float, metavar='S',
                   help='replay_bag --timeout (seconds to wait for the node)')
    p.add_argument('--case-timeout', type=float, metavar='S',
                   help='stop a case that has no verdict after S seconds and count it as a '
                   'regression (default: none; replay_bag detects a stalled node itself)')
    p.add_argument('--replay-bag', metavar='EXE', default=None,
                   help='the replay_bag executable (default: the installed one)')
    p.add_argument('--list', action='store_true', help='print the selected cases and exit')
    p.add_argument('--quiet', '-q', action='store_true', help='no progress display')
    return p


def case_argv(exe, case, stem, args):
    """Return the replay_bag command line of one case (its files are ``stem``.out/.json).

    Never ``--plot``: replay_bag would draw every case's plot, passing or not; the suite draws
    the regressing cases' plots afterwards from their output bags (``plot_regressions``).
    """
    argv = [exe, case.input_bag, '--output', str(stem.with_suffix('.out')),
            '--json', str(stem.with_suffix('.json'))]
    if case.golden:
        argv += ['--compare', case.golden, '--tolerance', str(case.tolerance)]
    if case.params_file:
        argv += ['--params-file', case.params_file]
    for r in case.remap or ():
        argv += ['--remap', r]
    if case.topic_prefix:
        argv += ['--topic-prefix', case.topic_prefix]
    if args.offline:
        argv += ['--offline']
    if args.setpoints_only:
        argv += ['--setpoints-only']
    if args.storage:
        argv += ['--storage', args.storage]
    if args.timeout is not None:
        argv += ['--timeout', repr(args.timeout)]
    return argv


def suite_exit_code(results):
    """0 all passed; 2 any unusable (the suite is incomplete: no verdict); else 1 any regressed."""
    verdicts = {r['verdict'] for r in results}
    if verdicts - {'agree', 'ok', 'regression'}:
        return EXIT_USAGE
    if 'regression' in verdicts:
        return EXIT_REGRESSION
    return EXIT_OK


def run_cases(cases, args, out_dir, exe, board):
    """Run the cases, at most ``args.jobs`` at once; return their results in case order."""
    stems = file_stems(cases)
    pending = list(cases)
    running, finished = [], {}
    try:
        while pending or running:
            while pending and len(running) < args.jobs:
                case = pending.pop(0)
                stem = out_dir / stems[case.name]
                argv = case_argv(exe, case, stem, args)
                running.append(CaseRun(case, argv, stem.with_suffix('.json'),
                                       stem.with_suffix('.out'), board).start())
            for run in list(running):
                run.check_deadline(args.case_timeout)
                if run.poll() is not None:
                    running.remove(run)
                    res = run.result()
                    finished[run.case.name] = (res, run)
                    board.finish(run.case.name, res['verdict'], run.wall)
            time.sleep(0.05)
    except BaseException:
        # Ctrl-C, SIGTERM, SIGHUP: every replay_bag cleans up after itself (SIGINT), then goes.
        for run in running:
            run.interrupt()
        t0, escalated = time.monotonic(), False
        while any(run.proc.poll() is None for run in running) and time.monotonic() < t0 + 15.0:
            if not escalated and time.monotonic() > t0 + 5.0:
                # Once only: a second signal could cut a replay_bag's own clean-up short.
                escalated = True
                for run in running:
                    run.interrupt(signal.SIGTERM)
            time.sleep(0.05)
        for run in running:
            run.kill()
        raise
    finally:
        board.close()
    return [finished[c.name] for c in cases]


def plot_regressions(pairs, plot_dir, stems):
    """Draw ``plot_dir/STEM.png`` for each regressing case; passing cases cost nothing.

    The plot is drawn from the case's output bag and its golden (``plot.bag_plot_data``: the
    pairs ``replay_bag --plot`` draws). A regression that left no output bag (a stalled or
    dead node: replay_bag removes its partial output) has nothing to draw, and says so.
    """
    for res, run in pairs:
        if res['verdict'] != 'regression' or not run.case.golden:
            continue
        if not run.output.exists():
            print(f'{PROG}: {run.case.name}: no plot (no output bag: the replay did not '
                  'finish)', file=sys.stderr)
            continue
        from .bagio import BagError
        from .plot import bag_plot_data, plot_comparison
        dest = plot_dir / f'{stems[run.case.name]}.png'
        try:
            data = bag_plot_data(run.output, run.case.golden,
                                 TopicMap(run.case.remap, run.case.topic_prefix))
            plot_comparison(data, dest, run.case.tolerance)
        except (BagError, OSError, ValueError) as exc:
            print(f'{PROG}: {run.case.name}: cannot plot ({exc})', file=sys.stderr)
            continue
        res['plot'] = str(dest)


def main(argv=None):
    """Entry point of the ``replay_suite`` console script; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return EXIT_USAGE if exc.code else EXIT_OK
    try:
        with signals_as_exceptions():
            return _main(args)
    except (ManifestError, UsageError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted; every replay_bag stopped', file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: B902 - Ctrl-C re-raised by a C extension: see interrupted
        if not interrupted(exc):
            raise
        print(f'{PROG}: interrupted; every replay_bag stopped', file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(args):
    if args.jobs < 1:
        raise UsageError('--jobs must be >= 1')
    if args.case_timeout is not None and not args.case_timeout > 0:
        raise UsageError('--case-timeout must be > 0')
    try:
        shard = parse_shard(args.shard) if args.shard else None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not os.path.exists(args.suite):
        raise UsageError(f'{args.suite}: no such manifest or directory')
    # Reports are written after every case ran: an unwritable place must fail first.
    for option, path in (('--junit-xml', args.junit_xml), ('--json', args.json)):
        if path:
            parent = os.path.dirname(os.path.abspath(path))
            if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
                raise UsageError(f'{option} {path}: cannot write there ({parent} is not a '
                                 'writable directory)')
    cases = (discover(args.suite) if os.path.isdir(args.suite)
             else load_manifest(args.suite))
    selected = select_shard(cases, shard)
    shard_text = f'shard {shard[0]}/{shard[1]}: ' if shard else ''
    if args.list:
        for c in selected:
            print(c.name)
        return EXIT_OK
    try:
        exe = args.replay_bag or find_executable('replay_bag')
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    if not (os.path.isfile(exe) and os.access(exe, os.X_OK)):
        raise UsageError(f'--replay-bag {exe}: not an executable file')
    for path, what in ((args.junit_xml, '--junit-xml'), (args.json, '--json')):
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise UsageError(f'{what} {path}: directory does not exist')
    print(f'{PROG}: {shard_text}{len(selected)} of {len(cases)} cases, {args.jobs} at once'
          + (' (offline: the core without DDS, not the node)' if args.offline else ''),
          file=sys.stderr, flush=True)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix='replay_suite_') as tmp:
        out_dir = Path(args.output_dir) if args.output_dir else Path(tmp)
        if args.output_dir:
            out_dir.mkdir(parents=True, exist_ok=True)
            stems = file_stems(selected)
            taken = [c.name for c in selected if (out_dir / f'{stems[c.name]}.out').exists()]
            if taken:
                raise UsageError(f'--output-dir {out_dir}: outputs of {taken} exist already')
        if args.plot_dir:
            # Plots are drawn after every case ran: a place they cannot go must fail first.
            try:
                Path(args.plot_dir).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UsageError(f'--plot-dir {args.plot_dir}: cannot create it '
                                 f'({exc.strerror or exc})') from exc
            if not os.access(args.plot_dir, os.W_OK | os.X_OK):
                raise UsageError(f'--plot-dir {args.plot_dir}: not a writable directory')
        board = ProgressBoard([c.name for c in selected], enabled=not args.quiet)
        pairs = run_cases(selected, args, out_dir, exe, board) if selected else []
        if args.plot_dir:
            plot_regressions(pairs, Path(args.plot_dir), file_stems(selected))
        results = [res for res, _run in pairs]
    wall = time.monotonic() - t0
    code = suite_exit_code(results)
    title = (f'{PROG}: {shard_text}{len(results)} cases in {wall:.1f} s'
             + (' (offline)' if args.offline else ''))
    print(report.summary_table(results, title))
    summary = {'suite': os.path.abspath(args.suite), 'shard': args.shard,
               'offline': args.offline, 'jobs': args.jobs, 'exit_code': code,
               'wall_time_s': round(wall, 3), 'total_cases': len(cases), 'cases': results}
    try:
        if args.junit_xml:
            report.write_junit(args.junit_xml, results, properties={
                'suite': os.path.abspath(args.suite), 'shard': args.shard or '1/1',
                'mode': 'offline' if args.offline else 'lockstep'})
        if args.json:
            report.write_json(args.json, summary)
    except OSError as exc:
        raise UsageError(f'cannot write the report {exc.filename or ""}: '
                         f'{exc.strerror or exc}') from exc
    return code


if __name__ == '__main__':
    sys.exit(main())
