"""Per-call time and accuracy of HybridAllocator.allocate() against quadprog, in one run.

The baseline is what a user would write with an established QP solver: quadprog solving
min ||W_v (B u - tau)||^2 / delta + u^T W u subject to |u_i| <= s_i (delta = 1e-7, the
weighted form of the same lexicographic problem, valid inside and outside Phi), with its
matrices built once per fault state; only the linear term changes per call.

Both are timed over tau drawn uniformly from the unit cube ("cold": the allocator's warm start
is off) and over a smooth trajectory sweeping every region ("warm": warm start on). Accuracy is
against an independent exact reference (scipy's bounded-variable least squares for stage 1,
quadprog's equality-constrained QP for stage 2). Machines here are noisy: read the ratios.

    python bench/bench_allocation.py [--samples 20000]
"""

import argparse
import gc
import itertools
import os
import sys
import time

import numpy as np
import quadprog
from scipy.optimize import lsq_linear

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from hybrid_allocator_ros.allocation import DEFAULT_B, HybridAllocator, fault_weights  # noqa

FAULT_STATES = {
    'fault-free': [1.0, 1.0, 1.0, 1.0],
    's2=0.5': [1.0, 0.5, 1.0, 1.0],
    'HT1 off': [0.0, 1.0, 1.0, 1.0],
    'HT2 off': [1.0, 0.0, 1.0, 1.0],
    'HT2+HT3 off': [1.0, 0.0, 0.0, 1.0],
}
DELTA = 1e-7


class QuadprogAllocator:
    """The baseline: one weighted QP per call, matrices built once per fault state."""

    def __init__(self, B, s):
        alive = np.asarray(s) > 1e-9
        self.alive = alive
        self.B = B[:, alive]
        sa = np.asarray(s, float)[alive]
        self.G = self.B.T @ self.B / DELTA + np.diag(fault_weights(sa))
        n = len(sa)
        self.C = np.hstack([np.eye(n), -np.eye(n)])
        self.b = np.concatenate([-sa, -sa])
        self.BT = self.B.T / DELTA

    def allocate(self, tau):
        u = np.zeros(len(self.alive))
        u[self.alive] = quadprog.solve_qp(self.G, self.BT @ tau, self.C, self.b, 0)[0]
        return u


def reference(B, s, tau):
    """Exact lexicographic optimum, independent of the package's solver."""
    alive = np.asarray(s) > 1e-9
    Ba, sa = B[:, alive], np.asarray(s, float)[alive]
    u = np.zeros(B.shape[1])
    r = lsq_linear(Ba, tau, bounds=(-sa, sa), method='bvls', tol=1e-14, max_iter=100 * len(sa))
    if np.linalg.norm(Ba @ r.x - tau) > 1e-9:
        u[alive] = r.x        # outside Phi: the stage-1 minimiser is unique for this B
        return u
    n = len(sa)
    C = np.hstack([Ba.T, np.eye(n), -np.eye(n)])
    u[alive] = quadprog.solve_qp(np.diag(fault_weights(sa)), np.zeros(n), C,
                                 np.concatenate([tau, -sa, -sa]), 3)[0]
    return u


def trajectory(n):
    k = np.arange(n) * 0.002
    return 1.1 * np.stack([np.sin(3 * k), np.sin(5 * k + 1.0), np.sin(7 * k + 2.0)], axis=1)


def time_calls(fn, taus):
    out = []
    times = np.empty(len(taus))
    gc.disable()
    try:
        for i, tau in enumerate(taus):
            t0 = time.perf_counter_ns()
            r = fn(tau)
            times[i] = time.perf_counter_ns() - t0
            out.append(r)
    finally:
        gc.enable()
    return times / 1000.0, out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--samples', type=int, default=20000)
    parser.add_argument('--accuracy-samples', type=int, default=3000)
    parser.add_argument('--trajectory', type=int, default=30000,
                        help='calls of the long trajectory (30000 = 10 min at 50 Hz)')
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    cube = rng.uniform(-1.0, 1.0, (args.samples, 3))
    smooth = trajectory(args.samples)
    print(f'{args.samples} calls per case; times in microseconds; ratio = allocate / quadprog')
    print(f'{"fault state":<12} {"case":<5} {"alloc p50":>9} {"alloc p99":>9} {"qp p50":>8} '
          f'{"qp p99":>8} {"p50/qp50":>8} {"p99/qp50":>8} {"max|du| alloc":>13} '
          f'{"max|du| qp":>10} {"steps":>5} {"qp steps":>8}')
    worst = {'p50': 0.0, 'p99': 0.0, 'steps': 0}
    for name, s in FAULT_STATES.items():
        qp = QuadprogAllocator(DEFAULT_B, s)
        for case, taus, warm in (('cold', cube, False), ('warm', smooth, True)):
            alloc = HybridAllocator(fault_bounds=s, warm_start=warm)
            lists = [t.tolist() for t in taus]
            # Interleave the two timings so that machine noise hits both alike.
            ta, res = time_calls(alloc.allocate, lists)
            tq, _ = time_calls(qp.allocate, taus)
            ta2, _ = time_calls(alloc.allocate, lists)
            ta = np.minimum(ta, ta2)
            tq2, qres = time_calls(qp.allocate, taus)
            tq = np.minimum(tq, tq2)
            m = min(args.accuracy_samples, len(taus))
            idx = np.linspace(0, len(taus) - 1, m).astype(int)
            err_a = err_q = 0.0
            steps_a = steps_q = 0
            for i in idx:
                u_ref = reference(DEFAULT_B, s, taus[i])
                sp_ref = alloc.output.quantise(u_ref)
                err_a = max(err_a, float(np.abs(res[i].u - u_ref).max()))
                err_q = max(err_q, float(np.abs(qres[i] - u_ref).max()))
                steps_a = max(steps_a, int(np.abs(res[i].setpoints - sp_ref).max()))
                steps_q = max(steps_q, int(np.abs(alloc.output.quantise(qres[i]) - sp_ref).max()))
            a50, a99, q50, q99 = (np.median(ta), np.percentile(ta, 99), np.median(tq),
                                  np.percentile(tq, 99))
            worst['p50'] = max(worst['p50'], a50 / q50)
            worst['p99'] = max(worst['p99'], a99 / q50)
            worst['steps'] = max(worst['steps'], steps_a)
            print(f'{name:<12} {case:<5} {a50:9.2f} {a99:9.2f} {q50:8.2f} {q99:8.2f} '
                  f'{a50 / q50:8.2f} {a99 / q50:8.2f} {err_a:13.2e} {err_q:10.2e} '
                  f'{steps_a:5d} {steps_q:8d}')
    print(f'worst: median {worst["p50"]:.2f}x and p99 {worst["p99"]:.2f}x the QP median '
          f'(targets 0.50x, 1.00x); max setpoint difference {worst["steps"]} steps (target 1)')
    fault_state_switch()
    long_trajectory(args.trajectory)
    forced_paths(cube[:5000])


def six_thruster_b():
    """Return B of a 6-thruster vehicle: four vectored at 45 deg, two lateral (rows X, Y, N)."""
    x = np.array([0.3, 0.3, -0.3, -0.3, 0.4, -0.4])
    y = np.array([0.2, -0.2, 0.2, -0.2, 0.0, 0.0])
    a = np.radians([45.0, -45.0, 135.0, -135.0, 90.0, 90.0])
    return np.array([np.cos(a), np.sin(a), x * np.sin(a) - y * np.cos(a)])


def layouts():
    """Return the benchmarked layouts: pairs of a name and an effectiveness matrix."""
    return (('n = 4 (paper)', DEFAULT_B), ('n = 6', six_thruster_b()))


def fault_state_switch(calls=2000):
    """Time a new fault state every call (a fault estimate) against quadprog building its own.

    Each call puts fresh s_i in force and allocates one tau; quadprog builds G, C, b for the same
    s_i and solves. Also set_fault_bounds alone, and a cached state. After each call
    ``HybridAllocator.prepare()``, as the node calls it once per wake-up (not timed: with a new
    state every call it builds nothing ahead, see README), so that the allocator sees the
    fault estimate it is: a new state replaced after one call.
    """
    rng = np.random.default_rng(5)
    print(f'\nnew fault state every call ({calls} calls): times in microseconds')
    print(f'{"layout":<14} {"set p50":>8} {"set p99":>8} {"set max":>8} {"set+alloc p50":>13} '
          f'{"p99":>7} {"qp build+solve p50":>18} {"ratio p50":>9} {"cached p50":>10}')
    for name, B in layouts():
        n = B.shape[1]
        alloc = HybridAllocator(B=B)
        S = rng.uniform(0.3, 1.0, (calls, n))
        taus = (B @ rng.uniform(-1.2, 1.2, (calls, n)).T).T
        t_set, t_all, t_qp = np.empty(calls), np.empty(calls), np.empty(calls)
        gc.disable()
        try:
            for k in range(calls):
                s, tau = S[k].tolist(), taus[k].tolist()
                t0 = time.perf_counter_ns()
                alloc.set_fault_bounds(s)
                t1 = time.perf_counter_ns()
                alloc.allocate(tau)
                t2 = time.perf_counter_ns()
                QuadprogAllocator(B, S[k]).allocate(taus[k])
                t3 = time.perf_counter_ns()
                t_set[k], t_all[k], t_qp[k] = t1 - t0, t2 - t0, t3 - t2
                alloc.prepare()
            cached = np.empty(200)
            for k in range(200):
                s = S[k % 2].tolist()
                t0 = time.perf_counter_ns()
                alloc.set_fault_bounds(s)
                cached[k] = time.perf_counter_ns() - t0
        finally:
            gc.enable()
        t_set, t_all, t_qp, cached = t_set / 1e3, t_all / 1e3, t_qp / 1e3, cached / 1e3
        print(f'{name:<14} {np.median(t_set):8.1f} {np.percentile(t_set, 99):8.1f} '
              f'{t_set.max():8.1f} {np.median(t_all):13.1f} {np.percentile(t_all, 99):7.1f} '
              f'{np.median(t_qp):18.1f} {np.median(t_all) / np.median(t_qp):9.2f} '
              f'{np.median(cached):10.1f}')
    print('targets: a new fault state in force in <= 200 us (n = 4), <= 1000 us (n = 6)')


def long_trajectory(calls, passes=3):
    """Time every call of a long trajectory through every region, with fault changes (spikes).

    tau sweeps beyond Phi and back (three incommensurate sines per axis); every 500 calls the
    fault state changes (healthy, a partial fault, a dead thruster, fresh random s_i), so new
    saturation patterns keep being met. A plain pseudoinverse matmul (NumPy P @ tau) is timed
    alternately in the same loop: its worst is the machine's own jitter. quadprog is timed on
    the same taus and fault states.

    The trajectory runs ``passes`` times, each with a fresh allocator, so each pass does the
    same work at the same call (its first uses are the same: checked). A call's time is the
    least over the passes, for allocate, the matmul and quadprog alike: a pause of the machine
    falls on one pass, a first-use spike of the code on all of them. The row "one pass" shows
    the worst call of each pass on its own over 5 p50 + that pass's jitter, the issue's
    measure read literally: on this machine it swings with whether a pause of the machine
    lands on an allocate call (2-4 us) or on a matmul (1 us). The worst call is that after
    the allocator's first call (its start-up, printed on its own).

    Each layout runs twice: as is, and with ``HybridAllocator.prepare()`` after every call and
    after every change of fault state, as the node calls it once per executor wake-up, after
    publishing (idle work, outside the timed call: its own cost is printed below the row). It
    builds rows ahead and certifies the next call's pattern ahead (its hint): how many of the
    calls that change pattern took the hint's pattern is printed too (the hint is tried first
    once the warm pattern fails, so these are the calls it certified).
    """
    print(f'\nlong trajectory, {calls} calls, fault change every 500, least of {passes} passes: '
          'times in microseconds')
    print(f'{"layout":<16} {"p50":>6} {"p99":>7} {"max":>7} {"jitter":>7} '
          f'{"max/(5p50+jit)":>14} {"qp p50":>7} {"p50/qp":>7} {"p99/qp":>7} {"patterns":>8} '
          f'{"steps":>5}')
    for (name, B), ahead in itertools.product(layouts(), (False, True)):
        n = B.shape[1]
        k = np.arange(calls) * 0.02
        ext = np.abs(B).sum(axis=1)
        taus = 1.2 * ext * np.stack([np.sin(0.31 * k) * np.sin(0.05 * k + 0.3),
                                     np.sin(0.23 * k + 1.0) * np.sin(0.07 * k),
                                     np.sin(0.17 * k + 2.0) * np.sin(0.03 * k + 1.1)], axis=1)
        rng = np.random.default_rng(11)
        states = [np.ones(n), np.r_[1.0, 0.5, np.ones(n - 2)], np.r_[0.0, np.ones(n - 1)]]
        fault = [states[(j // 500) % 3] if (j // 500) % 4 else rng.uniform(0.3, 1.0, n)
                 for j in range(0, calls, 500)]
        P = np.linalg.pinv(B)
        lists = taus.tolist()
        t_a, t_j, t_q = (np.empty((passes, calls)) for _ in range(3))
        firsts, sides = np.zeros((passes, calls), int), np.zeros((passes, calls), int)
        t_p, ahead_built, changes, hinted = np.zeros(calls), 0, 0, 0
        for rep in range(passes):
            alloc = HybridAllocator(B=B)
            results = []
            gc.disable()
            try:
                for j in range(calls):
                    if j % 500 == 0:
                        alloc.set_fault_bounds(fault[j // 500])
                        if ahead:
                            got = alloc.prepare()
                            ahead_built += got if rep == 0 else 0
                    tau = lists[j]
                    st = alloc._state
                    built, batch = st.rows_built(), len(st._batch)
                    warm, hint = alloc._warm, alloc._hint
                    t0 = time.perf_counter_ns()
                    r = alloc.allocate(tau)
                    t1 = time.perf_counter_ns()
                    P @ taus[j]
                    t2 = time.perf_counter_ns()
                    t_a[rep, j], t_j[rep, j] = t1 - t0, t2 - t1
                    firsts[rep, j] = st.rows_built() - built
                    sides[rep, j] = len(st._batch) - batch
                    results.append(r)
                    if rep == 0 and warm is not None and alloc._warm is not None and \
                            alloc._warm[1] != warm[1]:
                        changes += 1
                        hinted += hint is not None and hint[0] is warm and \
                            hint[1][0] == alloc._warm[1]
                    if ahead:
                        t3 = time.perf_counter_ns()
                        got = alloc.prepare()
                        t4 = time.perf_counter_ns()
                        if rep == 0:
                            ahead_built += got
                            t_p[j] = t4 - t3
                for j in range(calls):
                    if j % 500 == 0:
                        qp = QuadprogAllocator(B, fault[j // 500])
                    t0 = time.perf_counter_ns()
                    qp.allocate(taus[j])
                    t_q[rep, j] = time.perf_counter_ns() - t0
            finally:
                gc.enable()
        same = bool((firsts == firsts[0]).all() and (sides == sides[0]).all())
        t_a, t_j, t_q, t_p = t_a / 1e3, t_j / 1e3, t_q / 1e3, t_p / 1e3
        steps = 0
        for j in range(0, calls, max(1, calls // 300)):
            s = fault[j // 500]
            u_ref = reference(B, s, taus[j])
            steps = max(steps, int(np.abs(results[j].setpoints -
                                          alloc.output.quantise(u_ref)).max()))
        least_a, least_j, least_q = t_a.min(axis=0), t_j.min(axis=0), t_q.min(axis=0)
        # The allocator's first call (its start-up, from tau = 0 to a tau far out) is shown
        # on its own: the worst is that of the control loop after it.
        a50, a99, amax, jit, q50 = (np.median(least_a), np.percentile(least_a, 99),
                                    least_a[1:].max(), least_j.max(), np.median(least_q))
        patterns = sum(st.rows_built() for st in alloc._states.values())
        label = name.split(' (')[0] + (' + prepare' if ahead else '')
        print(f'{label:<16} {a50:6.2f} {a99:7.2f} {amax:7.1f} {jit:7.1f} '
              f'{amax / (5 * a50 + jit):14.2f} {q50:7.2f} {a50 / q50:7.2f} {a99 / q50:7.2f} '
              f'{patterns:8d} {steps:5d}')
        one = [t_a[r].max() / (5 * np.median(t_a[r]) + t_j[r].max()) for r in range(passes)]
        print(f'{"":<16} one pass: max/(5p50+jit) ' + ', '.join(f'{x:.2f}' for x in one) +
              f' (worst calls {", ".join(f"{x:.0f}" for x in t_a.max(axis=1))} us, jitter '
              f'{", ".join(f"{x:.0f}" for x in t_j.max(axis=1))} us)')
        f0, s0 = firsts[0], sides[0]
        worst = 1 + np.argsort(least_a[1:])[::-1][:5]
        over = int((least_a[1:] > 5 * a50 + jit).sum())
        print(f'{"":<16} calls with a first use {int((f0 > 0).sum())} '
              f'({100.0 * (f0 > 0).mean():.2f} %), with two or more {int((f0 > 1).sum())}, '
              f'with an SVD batch side {int((s0 > 0).sum())}'
              f'{"" if same else " (NOT the same in every pass)"}; over 5 p50 + jitter {over}; '
              f'the first call {least_a[0]:.0f} us ({f0[0]} first used); the 5 worst after it '
              '(us: patterns first used, batch sides): '
              + ', '.join(f'{least_a[j]:.0f}: {f0[j]}, {s0[j]}' for j in worst))
        if ahead:
            print(f'{"":<16} prepare() after each call: {ahead_built} patterns built ahead, '
                  f'mean {t_p.mean():.2f} us, p99 {np.percentile(t_p, 99):.1f} us, max '
                  f'{t_p.max():.0f} us per call; of {changes} calls that change pattern, '
                  f"{hinted} took the hint's pattern")
    print('targets: max/(5 p50 + jitter) <= 1, p99/qp <= 1.00, p50/qp <= 0.30; steps vs the '
          'reference (sampled) <= 1')


def forced_paths(taus):
    """Time the slow paths on their own: what the worst case costs when no seed certifies."""
    from hybrid_allocator_ros.allocation.solver import FaultState
    print('\nforced paths, fault-free, cold (seed patterns switched off): times in microseconds')
    qp = QuadprogAllocator(DEFAULT_B, [1.0] * 4)
    tq, _ = time_calls(qp.allocate, taus)
    q50 = np.median(tq)
    saved = FaultState.PDAS_STEPS
    FaultState.PDAS_STEPS = 0
    try:
        for label, max_it in (('fixed-point iteration (eq. 16-21), cap 100', 100),
                              ('fixed-point iteration, cap 10', 10),
                              ('exhaustive step only (cap 0)', 0)):
            alloc = HybridAllocator(warm_start=False, max_iterations=max_it)
            ta, res = time_calls(alloc.allocate, [t.tolist() for t in taus])
            its = np.array([r.iterations for r in res])
            print(f'  {label:<44} p50 {np.median(ta):7.2f} p99 {np.percentile(ta, 99):7.2f} '
                  f'max {ta.max():7.2f}  ({np.median(ta) / q50:.2f}x / '
                  f'{np.percentile(ta, 99) / q50:.2f}x QP median); iterations p50 '
                  f'{np.median(its):.0f} max {its.max()}')
    finally:
        FaultState.PDAS_STEPS = saved


if __name__ == '__main__':
    main()
