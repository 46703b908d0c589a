"""What a suite run reports: the summary table, a JUnit XML file and a JSON file.

Each case result is a dict (``suite.CaseRun.result``) built from the case's own
``replay_bag --json`` report. JUnit: one ``testcase`` per case; a regression is a ``failure``
whose message names the first mismatch (log time, tau, golden and new setpoints), an unusable
input an ``error`` with the reason. Files are written atomically (a temporary file renamed).
"""

import json
import os
import tempfile
import xml.etree.ElementTree as ET

PASSING = ('agree', 'ok')


def _fmt_diff(max_diff):
    if not max_diff:
        return '-'
    return ' '.join(str(int(d)) for d in max_diff)


def summary_table(results, title='replay_suite'):
    """Return the summary table: case, messages compared, max |diff| per thruster, verdict."""
    header = ('case', 'compared', 'max diff per thruster', 'verdict', 'wall s')
    rows = [(r['name'], '-' if r.get('compared') is None or r['verdict'] == 'unusable'
             else str(r['compared']),
             _fmt_diff(r.get('max_diff')), r['verdict'], f'{r["wall_time_s"]:.1f}')
            for r in results]
    widths = [max(len(h), *(len(row[k]) for row in rows)) if rows else len(h)
              for k, h in enumerate(header)]
    right = (False, True, False, False, True)

    def line(cells):
        return '  '.join(c.rjust(w) if r else c.ljust(w)
                         for c, w, r in zip(cells, widths, right)).rstrip()

    out = [title, line(header), line(['-' * w for w in widths])]
    out += [line(row) for row in rows]
    for r in results:
        if r['verdict'] not in PASSING:
            out.append(f'{r["name"]}: {failure_message(r)}')
    return '\n'.join(out)


def failure_message(result):
    """Return one line saying why a case did not pass (first mismatch, or the error)."""
    fm = result.get('first_mismatch')
    if result['verdict'] == 'regression' and fm:
        tau = ', '.join(f'{v:.6g}' for v in fm.get('tau') or [])
        return (f'first mismatch at wrench #{fm.get("index")} (log time {fm.get("time_ns")} '
                f'ns), tau = [{tau}]: golden {list(fm.get("golden") or [])}, '
                f'new {list(fm.get("new") or [])}'
                + (f'; {result["beyond_tolerance"]} of {result["compared"]} beyond tolerance '
                   f'{result.get("tolerance", 0)}' if result.get('beyond_tolerance') is not None
                   else ''))
    return result.get('error') or f'{result["verdict"]} (replay_bag exit {result["exit_code"]})'


def _atomic_write(path, text):
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f'.{os.path.basename(path)}.', dir=directory)
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def junit_xml(results, suite_name='replay_suite', properties=None):
    """Return JUnit XML text: one testsuite, one testcase per case."""
    failures = sum(r['verdict'] == 'regression' for r in results)
    errors = sum(r['verdict'] not in PASSING + ('regression',) for r in results)
    total = sum(r['wall_time_s'] for r in results)
    root = ET.Element('testsuites', name=suite_name, tests=str(len(results)),
                      failures=str(failures), errors=str(errors), time=f'{total:.3f}')
    suite = ET.SubElement(root, 'testsuite', name=suite_name, tests=str(len(results)),
                          failures=str(failures), errors=str(errors), skipped='0',
                          time=f'{total:.3f}')
    if properties:
        props = ET.SubElement(suite, 'properties')
        for key, value in properties.items():
            ET.SubElement(props, 'property', name=str(key), value=str(value))
    for r in results:
        case = ET.SubElement(suite, 'testcase', classname=suite_name, name=r['name'],
                             time=f'{r["wall_time_s"]:.3f}')
        details = '\n'.join(f'{k}: {json.dumps(r.get(k))}' for k in (
            'input', 'golden', 'params_file', 'mode', 'counts', 'compared',
            'beyond_tolerance', 'max_diff', 'first_mismatch', 'exit_code', 'command'))
        if r['verdict'] == 'regression':
            el = ET.SubElement(case, 'failure', message=failure_message(r), type='regression')
            el.text = details
        elif r['verdict'] not in PASSING:
            el = ET.SubElement(case, 'error', message=failure_message(r), type=r['verdict'])
            el.text = details
        out = ET.SubElement(case, 'system-out')
        out.text = details
    ET.indent(root)
    return ET.tostring(root, encoding='unicode', xml_declaration=True) + '\n'


def write_junit(path, results, suite_name='replay_suite', properties=None):
    """Write the JUnit XML file atomically."""
    _atomic_write(path, junit_xml(results, suite_name, properties))


def write_json(path, report):
    """Write the suite's JSON report atomically."""
    _atomic_write(path, json.dumps(report, indent=2, sort_keys=False) + '\n')
