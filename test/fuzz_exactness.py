"""Targeted fuzz of the core at dPhi against the independent reference (``exact_box``).

Each seed draws a layout (n = 4..6, columns of ~100 in size, some 1e-3 of the others, one row
in other units, asymmetric bounds, partial fault bounds s_i, sometimes a thruster dead), a W_v
(diagonal, full of condition up to 1e4, or I) and a tau on a facet, an edge or a vertex of
Phi, moved off it along the facet's normal by 0 or +-1e-13..1e-8 of |tau|. It is allocated in
every mode, from three starts (``STARTS``), compiled and not: 'warm', after a call 1e-4 of
|tau| away; 'ahead', the same after one more as far before it and the idle work a node does
(``HybridAllocator.prepare``, its fault state settled), which then certifies the pattern one
call ahead (tau's motion extrapolated: on tau, or 1e-12..1e-5 of |tau| off it) and has the
call try it first (the hint); 'carried', the call before in another fault state with the same
thrusters alive (each live s_i moved by up to 5 %, as a fault estimate moves it), then the
change and ``prepare()``, which re-warms from that call's pattern; 'cold', warm start off. Every
least-squares call, and every call with tau on dPhi or moved into a facet, is checked against
the reference: u within ``OFF`` of the bounds' span, else its residual |W_v (B u - tau)| and
cost no worse than the reference's beyond round-off; its setpoints are compared with the
reference's (``setpoints_off``; a u at a rounding boundary can differ by round-off).

Usage: ``python test/fuzz_exactness.py [--seeds FIRST LAST]`` (``make fuzz``; seeds 0..5000
by default, 60,000 calls in about 5 minutes). A call off by more than ``OFF`` is counted
``reference_worse`` when its residual is smaller than the reference's beyond round-off (BVLS
can stop short), ``tied`` when the two residuals are within round-off and u is no worse in
one of the two stages (which pattern is the optimum is then beyond double precision), else
``off``; each is listed; a call whose reference is not finite (BVLS can fail) is
``reference_failed``, listed and not checked; ``hinted`` counts the 'ahead' calls whose
pattern the hint named, ``carried`` the 'carried' calls whose re-warm kept the pattern of the
call before (both checked like any other). Exit codes: 0 no call off; 1 a call off; 2 an
allocator error that is not a refusal (listed), or nothing checked.
"""

import argparse
import sys

from allocation_reference import exact_box, residual_tie, weights
from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.allocation.allocator import MODES, SETS_AFTER
import numpy as np

#: A call is off when max |u - u_ref| exceeds this share of a thruster's span.
OFF = 1e-6
#: How each case is started (see the module docstring).
STARTS = ('warm', 'ahead', 'carried', 'cold')


def draw(seed):
    """Return one case (a dict) of the fuzz: layout, W_v, bounds, s, tau and tau before it."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 7))
    B = rng.normal(size=(3, n)) * 100
    if rng.random() < 0.4:
        B[:, rng.integers(n)] *= 10 ** -rng.uniform(0, 3)
    if rng.random() < 0.4:
        B[rng.integers(3)] *= 10 ** rng.uniform(-1, 1)
    lo = -rng.uniform(0.3, 1, n)
    hi = rng.uniform(0.3, 1, n)
    s = np.where(rng.random(n) < 0.5, 1.0, rng.uniform(0.2, 1, n))
    if n > 4 and rng.random() < 0.2:
        s[rng.integers(n)] = 0.0
    kind = rng.integers(3)
    if kind == 0:
        W_v = np.diag(rng.uniform(0.5, 3, 3))
    elif kind == 1:
        Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        W_v = Q @ np.diag(10 ** -rng.uniform(0, 4, 3)) @ Q.T
        W_v = (W_v + W_v.T) / 2
    else:
        W_v = np.eye(3)
    L, H = s * lo, s * hi
    alive = np.flatnonzero(s > 0)
    a, b = rng.choice(alive, 2, replace=False)
    normal = np.cross(B[:, a], B[:, b])
    # The face of Phi with this normal: every other thruster at the bound its column leans to.
    u = np.where(normal @ B > 0, H, L)
    geometry = int(rng.integers(3))          # 0 facet, 1 edge, 2 vertex
    for j in [a, b][:2 - geometry]:
        u[j] = rng.uniform(L[j], H[j])
    tau = B @ u
    d = 0.0 if rng.random() < 0.2 else rng.choice([-1, 1]) * 10 ** rng.uniform(-13, -8)
    tau = tau + d * np.linalg.norm(tau) * normal / np.linalg.norm(normal)
    before = tau - rng.normal(size=3) * 1e-4 * np.linalg.norm(tau)
    # In Phi: on dPhi, or into a facet's interior (from an edge or a vertex, -normal can leave).
    inside = d == 0.0 or (d < 0 and geometry == 0)
    # The 'ahead' start's extrapolation misses tau by this (drawn last: the rest is as before).
    miss = rng.normal(size=3) * np.linalg.norm(tau) * (
        0.0 if rng.random() < 0.3 else 10 ** rng.uniform(-12, -5))
    # The 'carried' start's fault state before (drawn last too).
    s_before = np.where(s > 0, np.minimum(s * rng.uniform(0.95, 1.05, n), 1.0), 0.0)
    return {'B': B, 'lo': lo, 'hi': hi, 's': s, 'W_v': W_v, 'tau': tau, 'before': before,
            'inside': inside, 'miss': miss, 's_before': s_before}


def run(first, last, out=print):
    """Fuzz seeds first..last-1; return (exit code, counts)."""
    counts = dict.fromkeys(('calls', 'refused', 'errors', 'reference_failed', 'checked', 'off',
                            'reference_worse', 'tied', 'setpoints_off', 'hinted', 'carried'), 0)
    for seed in range(first, last):
        c = draw(seed)
        ref = None
        for mode in MODES:
            for warm in STARTS:
                counts['calls'] += 1
                try:
                    alloc = HybridAllocator(B=c['B'], W_v=c['W_v'], fault_bounds=c['s'],
                                            u_min=c['lo'], u_max=c['hi'], mode=mode,
                                            warm_start=warm != 'cold', compiled=seed % 2 == 0)
                except ValueError:
                    counts['refused'] += 1      # a reason given: conditioning beyond the limits
                    continue
                if warm == 'carried':
                    try:
                        alloc.set_fault_bounds(c['s_before'])
                    except ValueError:
                        counts['refused'] += 1  # the state before, beyond the limits
                        continue
                try:
                    hint = None
                    if warm == 'carried':
                        alloc.allocate(c['before'])
                        kept = alloc._warm
                        alloc.set_fault_bounds(c['s'])
                        alloc.prepare()
                        if kept is not None and alloc._warm is not None and \
                                alloc._warm[1] == kept[1]:
                            counts['carried'] += 1  # re-warmed from the pattern before
                        result = alloc.allocate(c['tau'])
                    if warm == 'ahead':
                        # tau's motion extrapolated from the two calls before lands on tau,
                        # or misses it by up to 1e-5 of |tau| ('miss').
                        alloc.allocate(2 * c['before'] - c['tau'] - c['miss'])
                        for _ in range(SETS_AFTER):
                            alloc.prepare()
                    if warm in ('warm', 'ahead'):
                        alloc.allocate(c['before'])
                    if warm == 'ahead':
                        alloc.prepare()
                        hint = alloc._hint
                    if warm != 'carried':
                        result = alloc.allocate(c['tau'])
                    if hint is not None and alloc._warm is not None and \
                            alloc._warm[1] == hint[1][0]:
                        counts['hinted'] += 1   # certified by the hint's pattern
                except Exception as e:          # noqa: B902 - every failure is counted
                    counts['errors'] += 1
                    out(f'seed {seed} {mode} warm={warm}: {e!r}')
                    continue
                if mode != 'least_squares' and not c['inside']:
                    continue                    # outside Phi the approximation is the mode's
                if ref is None:
                    ref = exact_box(c['tau'], c['B'], c['s'] * c['lo'], c['s'] * c['hi'],
                                    c['s'], c['W_v'])
                if not np.isfinite(ref).all():
                    counts['reference_failed'] += 1     # BVLS's own NaN: nothing to check
                    out(f'seed {seed} {mode} warm={warm}: the reference failed ({ref})')
                    continue
                counts['checked'] += 1
                _check(seed, mode, warm, c, result, ref, counts, out, alloc.output.quantise)
    code = 2 if counts['errors'] or not counts['checked'] else 1 if counts['off'] else 0
    return code, counts


def _check(seed, mode, warm, c, result, ref, counts, out, quantise):
    u = result.u
    span = np.where(c['s'] > 0, c['s'] * (c['hi'] - c['lo']), 1.0)
    err = float(np.max(np.abs(u - ref) / span))
    # The allocator's own output stage (its gains per side: u_max, u_min) on the reference.
    if (result.setpoints != quantise(ref)).any():
        counts['setpoints_off'] += 1
    if err <= OFF:
        return
    B, W_v, tau = c['B'], c['W_v'], c['tau']
    j_u = np.linalg.norm(W_v @ (B @ u - tau))
    j_ref = np.linalg.norm(W_v @ (B @ ref - tau))
    tie = residual_tie(B, W_v, tau)
    in_box = np.all(u >= c['s'] * c['lo'] - 1e-12) and np.all(u <= c['s'] * c['hi'] + 1e-12)
    if in_box and j_u < j_ref - tie:
        counts['reference_worse'] += 1
        out(f'seed {seed} {mode} warm={warm}: the reference is worse, u off by {err:.2e} of '
            f"the span, residual {j_u:.3e} against the reference's {j_ref:.3e}")
        return
    alive = c['s'] > 0
    w = weights(c['s'][alive])
    cost_u, cost_ref = w @ u[alive] ** 2, w @ ref[alive] ** 2
    if in_box and j_u <= j_ref + tie and (j_u <= j_ref or cost_u <= cost_ref * (1 + 1e-12)):
        # Residuals within round-off of each other, and u no worse in one of the two stages:
        # which pattern is the optimum is beyond double precision (README, "What is
        # guaranteed").
        counts['tied'] += 1
        out(f'seed {seed} {mode} warm={warm}: tied, u off by {err:.2e} of the span, residual '
            f"{j_u:.3e} against the reference's {j_ref:.3e}")
        return
    counts['off'] += 1
    out(f'seed {seed} {mode} warm={warm}: u off by {err:.2e} of the span, '
        f"residual {j_u:.3e} against the reference's {j_ref:.3e}")


def main(argv=None):
    """Run the fuzz and print its counts; the exit code is run()'s."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', nargs=2, type=int, default=(0, 5000),
                        metavar=('FIRST', 'LAST'))
    args = parser.parse_args(argv)
    code, counts = run(*args.seeds)
    print(' '.join(f'{k}={v}' for k, v in counts.items()))
    return code


if __name__ == '__main__':
    sys.exit(main())
