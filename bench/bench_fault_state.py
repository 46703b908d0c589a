"""Where a new fault state's time goes: set_fault_bounds, FaultState, its batch and its gauge.

Medians over fresh fault bounds s_i in [0.3, 1] (the fault estimate of bench_allocation.py),
garbage collection off; the machine is shared, so read the parts against their sum.

    python bench/bench_fault_state.py [--calls 2000]
"""

import argparse
import gc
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--calls', type=int, default=2000)
    args = parser.parse_args()
    print(f'{"layout":<14} {"set_fault_bounds":>16} {"FaultState":>10} {"batch_sets":>10} '
          f'{"gauge":>6} {"rest":>6}   (p50, microseconds)')
    for name, B in layouts():
        n = B.shape[1]
        alloc = HybridAllocator(B=B)
        S = np.random.default_rng(5).uniform(0.3, 1.0, (args.calls, n))
        t_set = median_us([lambda s=s: alloc.set_fault_bounds(s.tolist()) for s in S])
        t_state = median_us([lambda s=s: FaultState(
            alloc._Bn, s, alloc.u_min, alloc.u_max, alloc._weighting, alloc.epsilon,
            layout=alloc._layout) for s in S])
        sides, masks = alloc._weighting.sides, _layout(n)[4]
        weights = [[1.0 + 2.0 * (1.0 / x - 1.0) for x in s] for s in S.tolist()]
        alive = tuple(range(n))
        t_batch = median_us([lambda w=w: batch_sets(alloc._layout, alive, w, sides, masks, REL)
                             for w in weights])
        state = alloc._state
        t_gauge = median_us([lambda: state._build_gauge(n)] * args.calls)
        print(f'{name:<14} {t_set:16.1f} {t_state:10.1f} {t_batch:10.1f} {t_gauge:6.1f} '
              f'{t_state - t_batch - t_gauge:6.1f}')


if __name__ == '__main__':
    main()
