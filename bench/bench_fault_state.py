"""Where a new fault state's time goes: set_fault_bounds, FaultState and what it builds later.

Medians over fresh fault bounds s_i in [0.3, 1] (the fault estimate of bench_allocation.py),
garbage collection off; the machine is shared, so read the parts against their sum.
set_fault_bounds here is an allocator's whose prepare() is never called, which computes each
state's free sets at once (``batch_sets``). FaultState alone builds no free set, no
pseudoinverse and no gauge: each when a call first needs it (as in the node, where
prepare() runs); "+ pseudoinverse" and "+ gauge" are what a fresh state's first need of them
adds.

Then, with ``--pauses``, what an idle pause before each call does to it, as a 100 Hz fault
estimate's 10 ms cycle does in the node: a fault message's core work as the node does it
(set_fault_bounds, prepare, allocate, prepare) after a sleep of each pause, alternated in one
loop with a reference of about the same size that is none of this package's code
(``copy.deepcopy`` of a nested list of floats, pure-Python standard library), each p50 and its
ratio to the same with no pause. Where both grow alike, a pause costs the machine (its caches
and its idle state), not this code: that factor multiplies a fault state's cost at 100 Hz.

    python bench/bench_fault_state.py [--calls 2000] [--pauses 0 1 5 10]
"""

import argparse
import copy
import gc
import itertools
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from bench_allocation import layouts  # noqa: E402, I100
from hybrid_allocator_ros.allocation import HybridAllocator  # noqa: E402
from hybrid_allocator_ros.allocation.closed_form import batch_sets  # noqa: E402
from hybrid_allocator_ros.allocation.solver import _layout, FaultState, REL  # noqa: E402


def median_us(calls):
    """Return the median time of the calls in microseconds (the first 100 are warm-up)."""
    times = []
    gc.disable()
    try:
        for call in calls:
            t0 = time.perf_counter_ns()
            call()
            times.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    return float(np.median(times[100:])) / 1e3


def paused_us(calls, pause, repeats):
    """Return the p50 (microseconds) of each of ``calls``, each timed after a sleep of pause s.

    The calls alternate in one loop, ``repeats`` rounds (the first tenth warm-up), so that
    each meets the machine as the others do.
    """
    times = [[] for _ in calls]
    gc.disable()
    try:
        for _ in range(repeats):
            for call, out in zip(calls, times):
                if pause:
                    time.sleep(pause)
                t0 = time.perf_counter_ns()
                call()
                out.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    return [float(np.median(t[repeats // 10:])) / 1e3 for t in times]


def pause_table(pauses, repeats):
    """Print the fault message's core work and the reference after each pause (module doc)."""
    print(f'\nafter an idle pause ({repeats} calls each; x: over the same with no pause)')
    print(f'{"layout":<14} {"pause ms":>8} {"fault message":>20} {"reference":>18}')
    for name, B in layouts():
        n = B.shape[1]
        alloc = HybridAllocator(B=B)
        rng = np.random.default_rng(5)
        S = rng.uniform(0.3, 1.0, (repeats, n)).tolist()
        taus = (rng.uniform(-1.0, 1.0, (repeats, 3)) * np.abs(B).sum(axis=1)).tolist()
        data = [[float(i) * 0.5, [float(i), float(-i)], {'k': float(i)}]
                for i in range(8 * n)]
        base = None
        for pause in pauses:
            it = itertools.count()

            def fault_message():
                j = next(it) % repeats
                alloc.set_fault_bounds(S[j])
                alloc.prepare()
                alloc.allocate(taus[j])
                alloc.prepare()
            t = paused_us([fault_message, lambda: copy.deepcopy(data)], pause * 1e-3, repeats)
            base = base or t
            print(f'{name:<14} {pause:8g} {t[0]:9.1f} us x{t[0] / base[0]:5.2f} '
                  f'{t[1]:8.1f} us x{t[1] / base[1]:5.2f}', flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--calls', type=int, default=2000)
    parser.add_argument('--pauses', type=float, nargs='*', default=[],
                        metavar='MS', help='idle pauses before each call, in ms (first 0)')
    args = parser.parse_args()
    if args.pauses and args.pauses[0] != 0:
        parser.error('--pauses: the first must be 0 (the baseline of the ratios)')
    if any(p < 0 for p in args.pauses):
        parser.error('--pauses must be >= 0')
    print(f'{"layout":<14} {"set_fault_bounds":>16} {"FaultState":>10} {"batch_sets":>10} '
          f'{"+ pseudoinverse":>15} {"+ gauge":>7}   (p50, microseconds)')
    for name, B in layouts():
        n = B.shape[1]
        alloc = HybridAllocator(B=B)
        S = np.random.default_rng(5).uniform(0.3, 1.0, (args.calls, n))
        t_set = median_us([lambda s=s: alloc.set_fault_bounds(s.tolist()) for s in S])

        def fresh(s):
            return FaultState(alloc._Bn, s, alloc.u_min, alloc.u_max, alloc._weighting,
                              alloc.epsilon, layout=alloc._layout)
        t_state = median_us([lambda s=s: fresh(s) for s in S])
        t_pinv = median_us([lambda s=s: fresh(s)._build_pinv() for s in S]) - t_state
        t_gauge = median_us([lambda s=s: fresh(s)._build_gauge() for s in S]) - t_state
        sides, masks = alloc._weighting.sides, _layout(n)[4]
        weights = [[1.0 + 2.0 * (1.0 / x - 1.0) for x in s] for s in S.tolist()]
        alive = tuple(range(n))
        t_batch = median_us([lambda w=w: batch_sets(alloc._layout, alive, w, sides, masks, REL)
                             for w in weights])
        print(f'{name:<14} {t_set:16.1f} {t_state:10.1f} {t_batch:10.1f} {t_pinv:15.1f} '
              f'{t_gauge:7.1f}')
    if args.pauses:
        pause_table(args.pauses, min(args.calls, 600))


if __name__ == '__main__':
    main()
