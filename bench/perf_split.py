"""
Split a ``perf record`` of a replay into CPU per wrench: each process, DDS threads, Python.

    python -c "import sys; sys.path.insert(0, 'bench'); import bench_replay as b; \
        from pathlib import Path; b.make_bag(Path('/tmp/bag60k'), 60000)"
    perf record -F 999 -g -o perf.data -- python -m hybrid_allocator_ros.bag.replay \
        /tmp/bag60k --output /tmp/out60k --setpoints-only
    python bench/perf_split.py perf.data 60000 [--frequency 999]

perf's cpu-clock samples (one per 1/frequency s of CPU) are grouped by process (the two with
the most samples: the replay and the node it starts, whose command name is hybrid_allocato)
and by where they fell: a thread Fast DDS started (``dds.*``: its asynchronous writer, its
shared-memory receive and event threads), or the process's main thread in libpython and
Python extension modules, in the DDS, rcl and rclpy libraries, in libc, or in the kernel
(mostly futex wake-ups of the DDS threads on a machine like this one). Start-up is included:
subtract a short run's figures for the steady state.
"""

import argparse
import collections
import subprocess

#: Shared objects of the main thread counted as Python's own work.
PYTHON = ('libpython', 'cpython-', 'openblas', 'libm.so')
#: Shared objects of the main thread counted as the middleware's.
MIDDLEWARE = ('rclpy_pybind11', 'fastrtps', 'fastdds', 'librmw', 'librcl', 'fastcdr', 'rcutils',
              'libstdc++')


def samples(path):
    """Return Counter {(pid, tid, command, shared object): samples} of a perf.data file."""
    out = subprocess.run(['perf', 'script', '-i', str(path), '-F', 'pid,tid,comm,ip,dso', '-G'],
                         capture_output=True, text=True, check=True).stdout
    counts = collections.Counter()
    for line in out.splitlines():
        parts = line.split()
        if len(parts) < 3 or '/' not in parts[1]:
            continue
        pid, tid = parts[1].split('/')
        dso = line.rsplit('(', 1)[-1].rstrip(')') if '(' in line else '?'
        counts[(pid, tid, parts[0], dso)] += 1
    return counts


def where(pid, tid, command, dso):
    """Return the category of one sample."""
    if pid != tid:
        return 'DDS threads' if command.startswith('dds.') else 'other threads'
    if any(k in dso for k in MIDDLEWARE):
        return 'main: DDS/rcl libraries'
    if 'kernel' in dso or 'vdso' in dso:
        return 'main: kernel'
    if 'libc.so' in dso:
        return 'main: libc'
    if any(k in dso for k in PYTHON):
        return 'main: Python'
    return 'main: other'


def main():
    """Print the split."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('data', help='perf.data of one replay_bag run')
    p.add_argument('wrenches', type=int, help='wrenches the run replayed')
    p.add_argument('--frequency', type=float, default=999.0, help='perf record -F (Hz)')
    args = p.parse_args()
    counts = samples(args.data)
    per_process = collections.Counter()
    for (pid, _, _, _), c in counts.items():
        per_process[pid] += c
    mains = {pid for pid, _ in per_process.most_common(2)}
    node = {pid for (pid, tid, command, _) in counts
            if pid in mains and pid == tid and command.startswith('hybrid_allo')}
    split = collections.Counter()
    for (pid, tid, command, dso), c in counts.items():
        role = 'other' if pid not in mains else 'node' if pid in node else 'replay'
        split[(role, where(pid, tid, command, dso) if role != 'other' else '')] += c
    total = sum(split.values())
    us = 1e6 / args.frequency / args.wrenches
    print(f'{args.data}: {total / args.frequency:.2f} s of CPU, {total * us:.0f} us per wrench')
    for (role, kind), c in sorted(split.items()):
        print(f'  {role:7s} {kind:24s} {100 * c / total:5.1f} %  {c * us:6.1f} us/wrench')


if __name__ == '__main__':
    main()
