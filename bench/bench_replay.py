"""
Benchmark replay_bag: lock-step throughput through the real node, memory on long bags.

    python bench/bench_replay.py [--messages 100000] [--small 10000] [--keep DIR]
                                 [--modes pipelined,plain,offline,setpoints-pipelined,...]

In one run, on bags generated into a temporary directory (10 ms apart, a fault message every
10,000 wrenches):

1. two baselines, reading and publishing alone (decode and publish every wrench over DDS,
   rclpy, raw CDR, no node, no subscriber, no waiting), differing only in the reader:

   - ``baseline read+publish (our reader)``: reader.open_input_bag, as replay_bag reads today;
   - ``issue-11 baseline (rosbags reader)``: rosbags' Reader (bagio.open_reader / stream),
     exactly the loop of the benchmark issue 11 quoted its 61,258 msg/s from (commit
     5862f3e), the definition its ratio 0.024 (and 0.24, ten times it) refers to. On these
     mcap bags both readers run within noise of each other (both
     170-180k msg/s on a quiet 2-core machine, as does 5862f3e's own code today): the
     issue's 61,258 was a loaded machine's figure, not a slower reader's. Both are printed;

2. replay_bag through the real hybrid_allocator node, as a subprocess, in each mode:
   ``plain`` lock-step (``--no-pipeline``: one wrench, then its answers), ``pipelined`` (the
   default: wrenches between barriers in flight together, matched by count) and ``offline``
   (``--offline``: the core in process, no node, no DDS), and ``setpoints-pipelined`` /
   ``setpoints-plain`` (``--setpoints-only``: the tuning topics neither awaited nor recorded,
   so the node publishes one message per wrench): wrench messages per second of the
   replay loop, wall time including the node's start, the replay process's peak RSS and the
   node's CPU seconds per wrench, on the long bag and on a bag ten times shorter (memory must
   not grow with bag length). The pipelined and plain outputs are compared byte for byte.

Prints absolute figures and ratios against both baselines and against plain lock-step
measured in the same run (no timing assertions). The machine may be shared: compare ratios
only. The target is issue 11's "ten times today's wrench msg/s on the same machine":
pipelined / plain lock-step >= 10 in the same run (plain runs at the issue's 1,450 msg/s on
a quiet 2-core machine, so >= ~14,500 msg/s too). Its ratio 0.24 against the baseline came
from a baseline measured under load (61,258 msg/s; the same code reads 166-181k today), so
the ratios against the baselines are printed for information, not as the target.
"""

import argparse
import contextlib
import math
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hybrid_allocator_ros.bag import bagio, scenarios  # noqa: E402
from hybrid_allocator_ros.bag.reader import open_input_bag  # noqa: E402
from hybrid_allocator_ros.process import PrivateDomain, ros_environment  # noqa: E402

MODES = {'plain': ['--no-pipeline'], 'pipelined': [], 'offline': ['--offline'],
         'setpoints-plain': ['--no-pipeline', '--setpoints-only'],
         'setpoints-pipelined': ['--setpoints-only']}

# Peak RSS from VmHWM, which exec resets: ru_maxrss would carry over the high-water mark of the
# (forked) benchmark process itself, which grows with the bags it generated.
MEASURE = r"""
import re, sys, time
from hybrid_allocator_ros.bag.replay import main
t = time.monotonic()
code = main(sys.argv[1:])
with open('/proc/self/status') as f:
    hwm = re.search(r'VmHWM:\s+(\d+) kB', f.read()).group(1)
print(f'BENCH wall={time.monotonic() - t:.3f} maxrss_kb={hwm}', file=sys.stderr)
sys.exit(code)
"""


def make_bag(path, n):
    """Write a bag of ``n`` wrench commands (and a fault message every 10,000)."""
    def events():
        for k in range(n):
            t = scenarios.T0 + k * 10_000_000
            if k % 10_000 == 0:
                yield t, 'faults', [1.0, 0.5 if (k // 10_000) % 2 else 1.0, 1.0, 1.0]
            yield (t + 1, 'wrench', [round(0.6 * math.sin(k / 97.0), 6),
                                     round(0.5 * math.cos(k / 61.0), 6),
                                     round(0.3 * math.sin(k / 37.0), 6)])
    scenarios.write_input(path, events())


@contextlib.contextmanager
def _read_ours(path):
    """Open ``path`` as replay_bag does (reader.open_input_bag); yield its wrenches' CDR bytes."""
    with open_input_bag(path) as bag:
        yield (raw for _, _, raw in bag.messages(['/wrench_cmd']))


@contextlib.contextmanager
def _read_rosbags(path):
    """Open ``path`` with rosbags' Reader as issue 11's benchmark did; yield the wrenches."""
    reader = bagio.open_reader(path)
    try:
        conns = bagio.connections_for(reader, '/wrench_cmd')
        yield (raw for _, _, raw in bagio.stream(reader, conns))
    finally:
        reader.close()


OURS, ISSUE = 'baseline read+publish (our reader)', 'issue-11 baseline (rosbags reader)'
#: label -> how the baseline reads the bag.
BASELINES = {OURS: _read_ours, ISSUE: _read_rosbags}


def baseline(path, domain_id, reader):
    """Read ``path`` with ``reader`` and publish every wrench raw, no subscriber; return msg/s.

    Timed from the first message to the last, the bag already open, as in issue 11's loop.
    """
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import Wrench
    context = rclpy.Context()
    rclpy.init(args=[], context=context, domain_id=domain_id)
    node = rclpy.create_node('bench_replay_baseline', context=context,
                             start_parameter_services=False)
    pub = node.create_publisher(Wrench, '/bench_wrench_cmd',
                                QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    count = 0
    with reader(path) as messages:
        t = time.perf_counter()
        for raw in messages:
            bagio.deserialize(raw, bagio.WRENCH)   # replay_bag decodes each wrench as well
            pub.publish(raw)
            count += 1
        elapsed = time.perf_counter() - t
    node.destroy_node()
    rclpy.shutdown(context=context)
    return count / elapsed, elapsed


def _cpu_seconds(pid):
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def replay(path, out, mode, domain_id):
    """
    Run replay_bag on ``path`` in a subprocess.

    Returns (msg/s, wall s, peak RSS MiB, node CPU s, replay CPU s).

    The node's CPU time is sampled from /proc while it runs (it is the replay's child). The
    replay holds a private domain of its own (never ``domain_id``, the baseline's).
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, '-c', MEASURE, str(path), '--output', str(out)]
                            + MODES[mode], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ros_environment(domain_id), cwd=str(ROOT))
    node_cpu, own_cpu, node = 0.0, 0.0, None
    while proc.poll() is None:
        try:
            own_cpu = _cpu_seconds(proc.pid)
            if node is None:
                children = Path(f'/proc/{proc.pid}/task/{proc.pid}/children').read_text()
                node = children.split()[0] if children.split() else None
            if node is not None:
                node_cpu = _cpu_seconds(node)
        except (OSError, IndexError):
            pass
        time.sleep(0.2)
    _, stderr = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f'replay_bag {mode} failed ({proc.returncode}):\n{stderr[-3000:]}')
    rate = float(re.findall(r'wrench messages \(100\.0 %\), (\d+) msg/s', stderr)[-1])
    bench = re.search(r'BENCH wall=([\d.]+) maxrss_kb=(\d+)', stderr)
    return rate, float(bench.group(1)), int(bench.group(2)) / 1024.0, node_cpu, own_cpu


def main():
    """Run the benchmark and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--messages', type=int, default=100_000)
    p.add_argument('--small', type=int, default=10_000)
    p.add_argument('--modes', default='pipelined,plain,offline,setpoints-pipelined,'
                   'setpoints-plain',
                   help='comma-separated replay modes (default: all: pipelined, plain, '
                   'offline and with --setpoints-only setpoints-pipelined, setpoints-plain)')
    p.add_argument('--keep', metavar='DIR', help='generate the bags here and keep them')
    args = p.parse_args()
    modes = [m for m in args.modes.split(',') if m]
    unknown = set(modes) - set(MODES)
    if unknown:
        p.error(f'unknown modes {sorted(unknown)} (choose from {sorted(MODES)})')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    tmp = None
    if args.keep:
        work = Path(args.keep)
        work.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory()
        work = Path(tmp.name)
    try:
        with PrivateDomain() as domain:
            # The replays pick their own private domains; the baseline publishes in this one.
            _run(args, modes, work, domain.domain_id)
    finally:
        if tmp is not None:
            tmp.cleanup()


def _run(args, modes, work, domain_id):
    rss = {}
    for label, n in (('long', args.messages), ('short', args.small)):
        bag = work / f'bench_{n}'
        t = time.perf_counter()
        make_bag(bag, n)
        size = sum(f.stat().st_size for f in bag.iterdir()) / 2**20
        print(f'{label}: generated {n} wrench messages in {time.perf_counter() - t:.1f} s '
              f'({size:.1f} MiB)', flush=True)
        bases = {}
        for name, reader in BASELINES.items():
            bases[name], base_s = baseline(bag, domain_id, reader)
            print(f'{label}: {name} {bases[name]:,.0f} msg/s ({base_s:.2f} s)', flush=True)
        base_rate, issue_rate = bases[OURS], bases[ISSUE]
        rates = {}
        for mode in modes:
            # Same bag name in every mode (it is written into the bag), so bytes compare.
            out = work / f'{mode}_{n}' / 'out'
            rate, wall, peak, node_cpu, own_cpu = replay(bag, out, mode, domain_id)
            rates[mode] = rate
            rss.setdefault(mode, {})[label] = (n, peak)
            # CPU per wrench, start-up included (dominant on short bags).
            cpu = (f', CPU per wrench: node {1e6 * node_cpu / n:.0f} us, replay '
                   f'{1e6 * own_cpu / n:.0f} us' if mode != 'offline'
                   else f' (no node), CPU per wrench {1e6 * own_cpu / n:.0f} us')
            print(f'{label}: {mode} {rate:,.0f} msg/s, {wall:.1f} s wall incl. node start, '
                  f'peak RSS {peak:.0f} MiB{cpu}; ratio to our-reader baseline '
                  f'{rate / base_rate:.3f}, to issue-11 baseline {rate / issue_rate:.3f}',
                  flush=True)
        if 'plain' in rates:
            for mode in ('pipelined', 'offline'):
                if mode in rates:
                    print(f'{label}: {mode}/plain lock-step {rates[mode] / rates["plain"]:.1f}x'
                          + (' (target 10x)' if mode == 'pipelined' else ''), flush=True)
        if 'setpoints-plain' in rates and 'setpoints-pipelined' in rates:
            print(f'{label}: setpoints-pipelined/plain lock-step '
                  f'{rates["setpoints-pipelined"] / rates.get("plain", float("nan")):.1f}x, '
                  f'/setpoints-plain '
                  f'{rates["setpoints-pipelined"] / rates["setpoints-plain"]:.1f}x', flush=True)
        for fast, slow in (('pipelined', 'plain'), ('setpoints-pipelined', 'setpoints-plain')):
            if fast not in rates or slow not in rates:
                continue
            same = all((work / f'{slow}_{n}' / 'out' / name).read_bytes()
                       == (work / f'{fast}_{n}' / 'out' / name).read_bytes()
                       for name in ('out.mcap', 'metadata.yaml'))
            print(f'{label}: {fast} output byte-identical to {slow}: {same}', flush=True)
            if not same:
                from hybrid_allocator_ros.bag.compare import bag_differences
                a, b = work / f'{fast}_{n}' / 'out', work / f'{slow}_{n}' / 'out'
                print(f'{label}: within the golden promise: {bag_differences(a, b) or "yes"}; '
                      f'exact: {bag_differences(a, b, float_tolerance=0.0)}', flush=True)
    for mode, figures in rss.items():
        if 'long' in figures and 'short' in figures:
            (n_l, rss_l), (n_s, rss_s) = figures['long'], figures['short']
            print(f'memory ({mode}): peak RSS {rss_l:.0f} MiB for {n_l} messages vs '
                  f'{rss_s:.0f} MiB for {n_s}: ratio {rss_l / rss_s:.2f} for '
                  f'{n_l / n_s:.0f}x the messages')


if __name__ == '__main__':
    main()
