"""The core on general layouts: asymmetric bounds, rows in physical units, tau on and near dPhi.

Every expected value comes from allocation_reference (scipy's BVLS for stage 1, quadprog for
stage 2, scipy's LP for Phi and the scaling), never from the package's solver.
"""

import gc
import itertools
import threading
import time
import weakref
import zlib

import pytest

pytest.importorskip('quadprog', reason='pip install quadprog==0.1.14 for the core tests')

from allocation_reference import (B_PAPER, exact_box, in_phi, max_scaling_box,  # noqa: E402, I100
                                  quantise, residual_tie, weights)
from hybrid_allocator_ros.allocation import (attainable_halfspaces, attainable_volume,  # noqa
                                             codegen, HybridAllocator, manoeuvrability,
                                             OutputStage, polytope_faces, polytope_volume,
                                             pseudoinverse_region_volume)
from hybrid_allocator_ros.allocation import solver  # noqa: E402
from hybrid_allocator_ros.allocation.allocator import TAU_FAR  # noqa: E402
from hypothesis import given, settings, strategies as st  # noqa: E402
import numpy as np  # noqa: E402

MODES = ('least_squares', 'truncation', 'scaling')


def layout(n, rng, yaw_factor=1.0):
    """Return (B, u_min): n thrusters in N and N m, as a vehicle team would write them.

    u_i = F_i / max_forward_i; column i is max_forward_i (cos a, sin a, x sin a - y cos a).
    """
    x, y = rng.uniform(-0.8, 0.8, (2, n))
    a = rng.uniform(-np.pi, np.pi, n)
    f_max = rng.uniform(20.0, 200.0, n)
    B = f_max * np.array([np.cos(a), np.sin(a), yaw_factor * (x * np.sin(a) - y * np.cos(a))])
    u_min = -rng.uniform(0.3, 1.0, n)
    return B, u_min


def random_state(rng, n, seed, weak, s_min):
    """Return (B, u_min, s, W_v): a random layout, its fault bounds and W_v.

    A share ``weak`` of the s_i in [s_min, 1], one thruster dead when seed % 3 == 0; W_v full
    positive definite for odd seeds, else None.
    """
    B, u_min = layout(n, rng)
    s = np.where(rng.random(n) < weak, rng.uniform(s_min, 1.0, n), 1.0)
    if seed % 3 == 0:
        s[rng.integers(n)] = 0.0
    A = rng.normal(size=(3, 3))
    return B, u_min, s, (A @ A.T + 0.1 * np.eye(3) if seed % 2 else None)


def bounds(s, u_min, u_max):
    s = np.asarray(s, float)
    return s * np.asarray(u_min, float), s * np.asarray(u_max, float)


def boundary_points(B, lo, hi, rng, count):
    """Points exactly on dPhi: on a facet spanned by two columns, the others at a bound."""
    n = B.shape[1]
    out = []
    pairs = list(itertools.combinations(range(n), 2))
    for _ in range(count):
        i, j = pairs[rng.integers(len(pairs))]
        nrm = np.cross(B[:, i], B[:, j]) * rng.choice([-1.0, 1.0])
        if np.linalg.norm(nrm) < 1e-6 * np.linalg.norm(B[:, i]) * np.linalg.norm(B[:, j]):
            continue
        u = np.where(nrm @ B > 0.0, hi, lo)
        u[[i, j]] = rng.uniform(lo[[i, j]], hi[[i, j]])
        out.append(B @ u)
    return out


class Inside(np.ndarray):
    """A tau known to be inside Phi (B u, u strictly inside the box)."""


def taus_for(B, lo, hi, rng, k=12):
    inside = [(B @ rng.uniform(0.9 * lo, 0.9 * hi)).view(Inside) for _ in range(k)]
    on = boundary_points(B, lo, hi, rng, k)
    near = [t * (1.0 + d) for t in on[:k // 2] for d in (1e-12, -1e-12)]
    ext = np.abs(B) @ np.maximum(-lo, hi)
    out = [rng.uniform(-1.4, 1.4, 3) * ext for _ in range(k)]
    return inside + on + near + out + [np.zeros(3), B @ hi, B @ lo]


def pinv_w(B, s):
    w = weights(s)
    Bw = B / w
    return Bw.T @ np.linalg.inv(Bw @ B.T)


def check(alloc, B, s, lo, hi, W_v, taus, scale_u=1e-7):
    """Allocate every tau and compare with the reference in the allocator's mode."""
    alive = np.asarray(s) > 1e-9
    size = (np.abs(B) @ np.maximum(-lo, hi)).max()
    for tau in taus:
        known_inside = isinstance(tau, Inside)
        tau = np.asarray(tau)
        r = alloc.allocate(tau)
        assert np.all(r.u <= hi + 1e-15) and np.all(r.u >= lo - 1e-15), (tau, r)
        ref = exact_box(tau, B, lo, hi, s, W_v)
        # BVLS resolves the residual to ~1e-15: inside, outside, or too close to dPhi to say.
        gap = np.linalg.norm(B @ ref - tau) / size
        refs = [ref]
        if np.linalg.matrix_rank(B[:, alive]) < 3:
            pass                        # every mode gives least squares (documented)
        elif alloc.mode == 'scaling' and gap > 1e-14 and not known_inside:
            refs = [exact_box(max_scaling_box(tau, B, lo, hi) * tau, B, lo, hi, s, W_v)]
        elif alloc.mode == 'truncation' and not known_inside:
            clip = np.zeros(len(s))
            clip[alive] = np.clip(pinv_w(B[:, alive], np.asarray(s)[alive]) @ tau,
                                  lo[alive], hi[alive])
            # On dPhi or within 1e-12 of it (relative along the ray) either side is right.
            refs = [clip] + refs if gap < 1e-10 else [clip]
        err = min(np.abs(r.u - x).max() for x in refs)
        assert err <= scale_u, (alloc.mode, tau.tolist(), r, [x.tolist() for x in refs], gap)


@pytest.mark.parametrize('n', [3, 4, 5, 6])
@pytest.mark.parametrize('mode', MODES)
def test_random_layouts_in_physical_units(n, mode):
    """Random layouts, rows in N and N m, asymmetric bounds, fault states, full W_v."""
    rng = np.random.default_rng(zlib.crc32(f'{n}{mode}'.encode()))
    accepted = 0
    for trial in range(8):
        B, u_min = layout(n, rng, yaw_factor=1000.0 if trial % 4 == 3 else 1.0)
        s = np.ones(n) if trial % 2 == 0 else rng.choice([1.0, 0.6, 0.2], n)
        if trial % 4 == 1 and n >= 4:
            s[rng.integers(n)] = 0.0
        # A full W_v of condition up to the limit, 1e3, in the normalised rows' terms.
        D = 1.0 / np.abs(B).max(axis=1)
        Wq, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        Wn = Wq @ np.diag(np.logspace(0, -rng.uniform(0, 3.999), 3)) @ Wq.T
        W_v = Wn @ np.diag(D) if trial % 3 else np.eye(3)
        lo, hi = bounds(s, u_min, np.ones(n))
        for warm in (False, True):
            try:
                alloc = HybridAllocator(B=B, fault_bounds=s, W_v=W_v, mode=mode,
                                        warm_start=warm, u_min=u_min)
            except ValueError as exc:
                assert 'condition number' in str(exc)
                continue
            accepted += 1
            check(alloc, B, s, lo, hi, W_v, taus_for(B, lo, hi, rng))
    assert accepted >= 10


def test_paper_layout_asymmetric_bounds_hand_worked():
    """Reverse at half strength, tau = (0.3, 0.2, -0.6): HT4 saturates at -0.5, not -0.6.

    Fault-free, the solutions are u_p + lambda z with u_p = (-0.1, 0.7, 1.1, -0.5) and
    z = (1, 1, -1, -1) (the hand-worked case of test_allocation). Now u_3 <= 1 needs
    lambda >= 0.1, u_4 >= -0.5 needs lambda <= 0, u_1 >= -0.5 needs lambda >= -0.4: no
    lambda fits, so tau is outside Phi and stage 1 decides.
    """
    alloc = HybridAllocator(u_min=[-0.5] * 4)
    r = alloc.allocate([0.3, 0.2, -0.6])
    lo, hi = np.full(4, -0.5), np.ones(4)
    np.testing.assert_allclose(r.u, exact_box([0.3, 0.2, -0.6], B_PAPER, lo, hi), atol=1e-9)
    assert r.region == 'outside'
    # Inside: u_p = (0.2, 0.1, 0.3, 0.2) for tau = (0.2, 0.05, 0.0) is feasible; eq. 13.
    r = alloc.allocate([0.2, 0.05, 0.0])
    assert r.region == 'pseudoinverse'
    np.testing.assert_allclose(r.u, pinv_w(B_PAPER, np.ones(4)) @ [0.2, 0.05, 0.0], atol=1e-12)


@pytest.mark.parametrize('s', [[1.0] * 4, [1.0, 0.5, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0],
                               [1.0, 0.0, 0.0, 1.0]])
def test_paper_layout_asymmetric_every_region(s):
    rng = np.random.default_rng(zlib.crc32(str(s).encode()))
    u_min = np.array([-0.5, -0.8, -1.0, -0.3])
    u_max = np.array([1.0, 0.7, 1.0, 1.0])
    lo, hi = bounds(s, u_min, u_max)
    for mode in MODES:
        for warm in (False, True):
            alloc = HybridAllocator(fault_bounds=s, mode=mode, warm_start=warm, u_min=u_min,
                                    u_max=u_max)
            check(alloc, B_PAPER, s, lo, hi, np.eye(3), taus_for(B_PAPER, lo, hi, rng, 25))


def test_asymmetric_geometry():
    """vol(Phi) from the LP-free formula against the facet polytope and Monte Carlo."""
    u_min = np.array([-0.5, -0.8, -1.0, -0.3])
    u_max = np.array([1.0, 0.7, 1.0, 1.0])
    s = [1.0, 0.5, 1.0, 1.0]
    lo, hi = bounds(s, u_min, u_max)
    vol = attainable_volume(B_PAPER, s, u_min, u_max)
    V, F = polytope_faces(*attainable_halfspaces(B_PAPER, s, u_min, u_max))
    assert polytope_volume(V, F) == pytest.approx(vol, rel=1e-9)
    # Every vertex of the facet polytope is B u for some u in the box (LP residual 0).
    for v in V:
        assert in_phi(v, B_PAPER, lo, hi) < 1e-9
    # Monte Carlo share of a bounding box inside Phi (LP membership, independent).
    rng = np.random.default_rng(31)
    ext = np.abs(B_PAPER) @ np.maximum(-lo, hi)
    T = rng.uniform(-ext, ext, (1500, 3))
    share = np.mean([in_phi(t, B_PAPER, lo, hi) < 1e-12 for t in T])
    box = np.prod(2 * ext)
    sigma = np.sqrt(share * (1 - share) / len(T))
    assert abs(vol / box - share) < 4 * sigma
    assert manoeuvrability(B_PAPER, s, u_min, u_max) == pytest.approx(
        vol / attainable_volume(B_PAPER, [1.0] * 4, u_min, u_max))
    # Phi_p: the pseudoinverse's bound test, by Monte Carlo.
    P = pinv_w(B_PAPER, np.asarray(s))
    share_p = np.mean([np.all((P @ t <= hi) & (P @ t >= lo)) for t in T])
    sigma = np.sqrt(share_p * (1 - share_p) / len(T))
    assert abs(pseudoinverse_region_volume(B_PAPER, s, u_min, u_max) / box - share_p) < \
        4 * sigma + 1e-3


def test_output_stage_asymmetric_hand_worked():
    out = OutputStage(4, u_min=[-0.5, -0.5, -1.0, -0.25], u_max=[1.0, 1.0, 0.5, 1.0],
                      directions=[1, -1, 1, 1])
    # Full forward at u_max, full reverse at u_min; HT2's wiring is reversed.
    assert out.setpoints([1.0, 1.0, 0.5, 1.0]) == [100, -100, 100, 100]
    assert out.setpoints([-0.5, -0.5, -1.0, -0.25]) == [-100, 100, -100, -100]
    assert out.setpoints([-0.25, 0.5, 0.25, -0.1]) == [-50, -50, 50, -40]
    quad = OutputStage(2, u_min=[-0.5, -1.0], u_max=[1.0, 1.0], thrust_exponent=2.0)
    # (0.25 / 1)^(1/2) = 0.5; (0.125 / 0.5)^(1/2) = 0.5.
    assert quad.setpoints([0.25, -0.25]) == [50, -50]
    assert quad.setpoints([-0.125, 0.0]) == [-50, 0]
    with pytest.raises(ValueError, match='not both'):
        OutputStage(4, reverse_ratio=[1.0] * 4, u_min=[-0.5] * 4)
    with pytest.raises(ValueError, match='not both'):
        HybridAllocator(reverse_ratio=[1.0] * 4, u_max=[1.0] * 4)
    # The allocator hands its bounds to the output stage: u = u_max is +full_scale.
    alloc = HybridAllocator(u_min=[-0.5] * 4, u_max=[1.0, 1.0, 1.0, 0.8])
    assert alloc.output.u_max == (1.0, 1.0, 1.0, 0.8)


@pytest.mark.parametrize('kwargs, word', [
    ({'u_min': [-1.0, -1.0, 0.0, -1.0]}, 'u_min'), ({'u_min': [-1.0] * 3}, 'u_min'),
    ({'u_max': [1.0, 1.0, -0.1, 1.0]}, 'u_max'), ({'u_max': [1.0, 1.0, np.inf, 1.0]}, 'u_max'),
    ({'u_min': 'abc'}, 'u_min'), ({'W_v': [1e-15, 1.0, 1.0]}, 'W_v'),
    ({'B': np.array([[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 1e-9], [0.0, 0.0, 1.0, 0.0]])},
     'condition number'),
])
def test_bad_bounds_and_conditioning_are_named(kwargs, word):
    with pytest.raises(ValueError, match=word):
        HybridAllocator(**kwargs)


def test_ill_conditioned_fault_state_is_refused_and_the_old_one_kept():
    # HT3 and HT4 are 2e-4 rad apart: condition 1e4 healthy, accepted; with HT3 at 0.1 % its
    # scaled column is 45 times shorter and the pair's condition number (2.2e5) passes 1e5.
    B = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 2e-4], [0.0, 0.0, 1.0, 1.0]])
    alloc = HybridAllocator(B=B)
    with pytest.raises(ValueError, match='condition number'):
        alloc.set_fault_bounds([1.0, 1.0, 0.001, 1.0])
    np.testing.assert_array_equal(alloc.fault_bounds, [1.0] * 4)


# -- the issue's cases --------------------------------------------------------------------
def test_issue_wv_tiny_weight_inside_phi():
    """W_v = [1e-15, 1, 1], tau = (0.5, 0.2, 0.1) inside Phi: (80, 20, 60, 40) or refused."""
    try:
        alloc = HybridAllocator(W_v=[1e-15, 1.0, 1.0])
    except ValueError as exc:
        assert 'condition number' in str(exc)
    else:
        assert alloc.allocate([0.5, 0.2, 0.1]).setpoints.tolist() == [80, 20, 60, 40]
    # Inside Phi the answer does not depend on W_v, up to the accepted condition number.
    full = [[1.0, 0.9, 0.0], [0.0, 1.0, 0.5], [0.0, 0.0, 0.1]]
    for W_v in ([1e-3, 1.0, 1.0], [1.0, 1.0 / 999.0, 1.0], full):
        alloc = HybridAllocator(W_v=W_v)
        assert alloc.allocate([0.5, 0.2, 0.1]).setpoints.tolist() == [80, 20, 60, 40]
    with pytest.raises(ValueError, match='condition number'):
        HybridAllocator(W_v=[1.0, 1e-5, 1.0])
    assert quantise(exact_box([0.5, 0.2, 0.1], B_PAPER, -np.ones(4), np.ones(4))).tolist() == \
        [80, 20, 60, 40]


def test_issue_five_thrusters_yaw_row_times_1000():
    """A healthy 5-thruster layout exact in its own units stays exact with yaw in N m x1000."""
    rng = np.random.default_rng(41)
    B5 = np.array([[0.9, 0.4, 0.2], [0.8, -0.5, -0.3], [-0.2, 1.0, 0.6], [0.1, -0.9, 0.4],
                   [1.0, 0.1, -0.8]]).T / 4.0
    lo, hi = -np.ones(5), np.ones(5)
    for factor in (1.0, 1000.0):
        B = B5 * np.array([[1.0], [1.0], [factor]])
        alloc = HybridAllocator(B=B, warm_start=False)
        taus = taus_for(B, lo, hi, rng, 30)
        check(alloc, B, np.ones(5), lo, hi, np.eye(3), taus)


def test_issue_six_thrusters_near_and_on_the_boundary_every_mode():
    """Allocate tau exactly on dPhi, within 1e-12 of it and 2e-10 outside (n = 6), every mode."""
    rng = np.random.default_rng(43)
    B, u_min = layout(6, rng)
    lo, hi = u_min, np.ones(6)
    on = boundary_points(B, lo, hi, rng, 40)
    taus = on + [t * (1 + d) for t in on for d in (1e-12, -1e-12, 2e-10)]
    for mode in MODES:
        for warm in (False, True):
            alloc = HybridAllocator(B=B, u_min=u_min, mode=mode, warm_start=warm)
            check(alloc, B, np.ones(6), lo, hi, np.eye(3), taus)


def test_issue_scaling_mode_on_a_healthy_six_thruster_layout():
    rng = np.random.default_rng(47)
    B, _ = layout(6, rng)
    lo, hi = -np.ones(6), np.ones(6)
    ext = np.abs(B) @ hi
    taus = [rng.uniform(-2, 2, 3) * ext for _ in range(150)]
    alloc = HybridAllocator(B=B, mode='scaling')
    check(alloc, B, np.ones(6), lo, hi, np.eye(3), taus)


@pytest.mark.parametrize('mode', MODES)
def test_issue_any_finite_tau_is_allocated(mode):
    for B in (None, layout(6, np.random.default_rng(53))[0]):
        alloc = HybridAllocator(B=B, mode=mode)
        for tau in ([1e308, 1e308, -1e308], [1.7e308, 0.0, 0.0], [0.0, -1e300, 5.0],
                    [1e-308, 0.0, 0.0], [5e-324, -5e-324, 0.0]):
            r = alloc.allocate(tau)
            assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.setpoints) <= 100)
        # Far outside, the answer is the exact one for the same direction at TAU_FAR times
        # the attainable set's size (documented), here checked against the reference.
        d = np.array([1.0, 2.0, -1.0])
        Bx = alloc.B
        Bn = Bx / np.abs(Bx).max(axis=1, keepdims=True)
        far = TAU_FAR * np.abs(Bn).sum(axis=1).max() / (1.0 / np.abs(Bx).max(axis=1)).max()
        r = alloc.allocate(1e300 * d)
        tau = far * d / 2.0
        if mode == 'least_squares':
            lo, hi = -np.ones(Bx.shape[1]), np.ones(Bx.shape[1])
            np.testing.assert_allclose(r.u, exact_box(tau, Bx, lo, hi), atol=1e-6)
        np.testing.assert_allclose(r.u, alloc.allocate(tau).u, atol=1e-12)


# -- generated code against its plain form ------------------------------------------------
@pytest.mark.parametrize('n', [3, 4, 6])
def test_generated_rules_equal_their_plain_form_for_every_pattern(n):
    rng = np.random.default_rng(59 + n)
    B, u_min = layout(n, rng)
    s = rng.choice([1.0, 0.5], n)
    fast = HybridAllocator(B=B, fault_bounds=s, u_min=u_min)._state
    plain = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, compiled=False)._state
    step = codegen.compiled('step', n)
    assert step.source.startswith('# saturation-pattern step')
    ext = np.abs(fast.B_alive).sum(axis=1)
    for tau in rng.uniform(-1.2, 1.2, (6, 3)) * ext:
        t = tuple(tau.tolist())
        tn = max(abs(x) for x in t)
        for key in fast._keys:
            c = fast.coefficients(key)
            assert step(*t, tn, key, c) == codegen.step_plain(*t, tn, key, c), key
        assert fast.pseudoinverse(*t, tn) == plain.pseudoinverse(*t, tn)
        assert fast.gauge(*t) == plain.gauge(*t)
    for kind, size in (('pseudoinverse', n), ('gauge', 3)):
        assert codegen.compiled(kind, size).source.startswith('# ')


@pytest.mark.parametrize('n', [3, 4, 6])
def test_step_in_is_step_but_refuses_a_clipped_u(n):
    # step_in: step's proposal or u, except None where step certifies a u that clipped a
    # free thruster's closed form (x past its bound within the round-off allowance). The
    # allowance is widened here so that such certificates occur; x is worked out in rationals.
    from fractions import Fraction
    rng, st, fn, ext = _step_case('step_in', n, 67)
    clipped = certified = 0
    for t, tn, key, c in _widened(st, n, rng.uniform(-1.2, 1.2, (40, 3)) * ext):
        full, got = codegen.step_plain(*t, tn, key, c), fn(*t, tn, key, c)
        assert got == codegen.step_in_plain(*t, tn, key, c), key
        if full.__class__ is not list:
            assert got == full
            continue
        certified += 1
        row = codegen.ROW
        x = [sum(Fraction(a) * Fraction(b) for a, b in zip(c[i * row:i * row + 3], t))
             + Fraction(c[i * row + 3]) for i in range(n)]
        clips = any(k == 0 and not c[i * row + 12] <= x[i] <= c[i * row + 13]
                    for i, k in enumerate(key))
        clipped += clips
        assert got == (None if clips else full), key
    assert clipped and certified > clipped


def _step_case(kind, n, seed):
    """Return (rng, state, generated fn, extent) of a random n-thruster layout for ``kind``."""
    rng = np.random.default_rng(seed + n)
    B, u_min = layout(n, rng)
    st = HybridAllocator(B=B, u_min=u_min)._state
    fn = codegen.compiled(kind, n)
    assert fn.source.startswith('# saturation-pattern step')
    return rng, st, fn, np.abs(st.B_alive).sum(axis=1)


def _widened(st, n, taus):
    """Yield (t, tn, key, rows) for every pattern of ``st`` at each tau, rows' allowance widened.

    Every row's constant allowance gets 0.05, so that steps within it (certificates a free
    thruster's clipping or a saturated one's gradient decides) occur.
    """
    for tau in taus:
        t = tuple(tau.tolist())
        tn = max(abs(x) for x in t)
        for key in st._keys:
            c = list(st.coefficients(key))
            for i in range(n):
                c[i * codegen.ROW + 5] += 0.05
            yield t, tn, key, tuple(c)


@pytest.mark.parametrize('n', [4, 6])
def test_step_out_is_step_but_leaves_a_test_within_its_allowance_unresolved(n):
    """step_out: step's proposal or u, or None for a test within its allowance.

    None where a saturated thruster's nonzero gradient g lay within its allowance e, or a
    free thruster past its bound by no more than its allowance (step clips it), and nothing
    else failed beyond doubt (a free thruster past its bound by more than its allowance, a
    gradient beyond it, or exactly zero with its multiplier's release: worked out in
    rationals). The allowance is widened so that such steps occur (inside Phi, where n > 3
    leaves the stage-2 multipliers to decide); compiled and plain agree.
    """
    from fractions import Fraction
    rng, st, fn, ext = _step_case('step_out', n, 71)
    row = codegen.ROW
    unresolved = certified = 0
    for t, tn, key, c in _widened(st, n, rng.uniform(-1.5, 1.5, (40, 3)) * ext):
        full, got = codegen.step_plain(*t, tn, key, c), fn(*t, tn, key, c)
        assert got == codegen.step_out_plain(*t, tn, key, c), key
        certified += full.__class__ is list
        tq = [Fraction(x) for x in t]
        amb = sure = False
        for i, k in enumerate(key):
            r = c[i * row:i * row + row]
            v = sum(Fraction(a) * b for a, b in zip(r[0:3], tq)) + Fraction(r[3])
            e = Fraction(r[4]) * Fraction(tn) + Fraction(r[5])
            if k:
                m = sum(Fraction(a) * b for a, b in zip(r[6:9], tq)) + Fraction(r[9])
                amb |= v != 0 and -e <= v <= e
                sure |= v > e or v == 0 and m > Fraction(r[10]) * Fraction(tn) + Fraction(r[11])
            else:
                lo, hi = Fraction(r[12]), Fraction(r[13])
                amb |= v > hi or v < lo
                sure |= v > hi + e or v < lo - e
        unresolved += amb and not sure
        assert got == (None if amb and not sure else full), key
    assert unresolved and certified


def test_plain_and_compiled_allocators_agree():
    rng = np.random.default_rng(61)
    B, u_min = layout(5, rng)
    fast = HybridAllocator(B=B, u_min=u_min)
    plain = HybridAllocator(B=B, u_min=u_min, compiled=False)
    ext = np.abs(B) @ np.ones(5)
    for tau in rng.uniform(-1.2, 1.2, (300, 3)) * ext:
        a, b = fast.allocate(tau), plain.allocate(tau)
        assert a.u.tolist() == b.u.tolist() and a.region == b.region


@pytest.mark.parametrize('compiled', [True, False])
def test_pseudoinverse_returns_the_pattern_of_its_clipped_solution(compiled):
    """The inside seed found in the pseudoinverse's pass: hand-worked rows, ties at the bounds."""
    fn = codegen.compiled('pseudoinverse', 3) if compiled else codegen.pseudoinverse_plain
    # Rows p = e_1, e_2, e_3 (no round-off allowance), bounds [-0.5, 0.5], [-1, 2], [-0.25, 1].
    c = (1.0, 0.0, 0.0, 0.0, -0.5, 0.5,
         0.0, 1.0, 0.0, 0.0, -1.0, 2.0,
         0.0, 0.0, 1.0, 0.0, -0.25, 1.0)
    assert fn(0.5, -1.0, 0.0, 1.0, c) == ([0.5, -1.0, 0.0], True, (1, -1, 0))
    assert fn(0.7, 3.0, -0.3, 3.0, c) == ([0.5, 2.0, -0.25], False, (1, 1, -1))
    assert fn(-0.2, 1.5, 0.9, 1.5, c) == ([-0.2, 1.5, 0.9], True, (0, 0, 0))
    # Against eq. 13's weighted pseudoinverse written out here, clipped by NumPy.
    rng = np.random.default_rng(71)
    B, u_min = layout(5, rng)
    s = np.array([1.0, 0.5, 1.0, 0.8, 1.0])
    st = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, compiled=compiled)._state
    lo, hi = np.array(st.lo), np.array(st.hi)
    Bw = st.B_alive / weights(s)[None, :]
    P = Bw.T @ np.linalg.inv(Bw @ st.B_alive.T)
    for tau in rng.uniform(-1.0, 1.0, (200, 3)) * np.abs(st.B_alive).sum(axis=1):
        u, _, key = st.pseudoinverse(*tau.tolist(), float(np.abs(tau).max()))
        x = P @ tau
        np.testing.assert_allclose(u, np.clip(x, lo, hi), atol=1e-12)
        far = np.abs(x - np.clip(x, lo, hi)) > 1e-9
        ref = np.where(x >= hi, 1, np.where(x <= lo, -1, 0))
        assert np.array_equal(np.array(key)[far], ref[far])
        assert key == tuple(1 if a >= h else (-1 if a <= m else 0) for a, m, h in zip(u, lo, hi))


def test_fault_state_cost_is_exposed():
    alloc = HybridAllocator()
    builds = alloc.fault_state_builds
    alloc.set_fault_bounds([1.0, 0.5, 1.0, 1.0])
    assert alloc.fault_state_builds == builds + 1 and alloc.last_build_seconds > 0.0
    alloc.set_fault_bounds([1.0, 1.0, 1.0, 1.0])    # cached: no build
    assert alloc.fault_state_builds == builds + 1


@pytest.mark.parametrize('compiled', [True, False])
def test_a_state_builds_its_pseudoinverse_when_a_call_first_needs_it(compiled):
    """A fault estimate's state: the eq. 13 rows wait for a call, then are the reference's.

    Built by the first call that needs it (``FaultState._pinv_fn``), and before any call
    where a refusal may come of it (the conditioning bound fails: the SVD check), so that
    set_fault_bounds still refuses at once (the test above).
    """
    rng = np.random.default_rng(4860)
    B, u_min = layout(5, rng)
    s = [1.0, 0.6, 0.9, 0.4, 0.75]
    alloc = HybridAllocator(B=B, u_min=u_min, fault_bounds=s, compiled=compiled)
    alloc.prepare()
    alloc.set_fault_bounds([0.9, 0.6, 0.9, 0.4, 0.75])
    st = alloc._state
    assert st._pinv_c is None and (0,) * 5 not in st._patterns_in
    # Inside Phi_p: the weighted pseudoinverse's u (eq. 13-14), in the allocator's units.
    tau = 0.02 * np.abs(B).sum(axis=1)
    r = alloc.allocate(tau)
    assert r.region == 'pseudoinverse' and st._pinv_c is not None
    np.testing.assert_allclose(r.u, pinv_w(B, st._s_all) @ tau, atol=1e-12)
    # P reads it (and builds it on a state no call has used yet).
    fresh = HybridAllocator(B=B, u_min=u_min, fault_bounds=[0.5, 0.6, 0.9, 0.4, 0.75])
    np.testing.assert_allclose(fresh.pseudoinverse_matrix, pinv_w(B, fresh.fault_bounds),
                               atol=1e-12)
    np.testing.assert_allclose(alloc.pseudoinverse_matrix, pinv_w(B, st._s_all), atol=1e-12)
    # Where the conditioning bound fails (HT3 and HT4 nearly parallel, one weak), at once.
    B2 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 2e-4], [0.0, 0.0, 1.0, 1.0]])
    weak = HybridAllocator(B=B2, fault_bounds=[1.0, 1.0, 0.01, 1.0], compiled=compiled)
    assert weak._state.layout.max_cond * weak._state._w_ratio > solver.COND_MAX
    assert weak._state._pinv_c is not None


def test_two_threads_sharing_a_fresh_state_each_find_a_function_with_its_rows(monkeypatch):
    """with_options shares the state: one thread's lazy build must not fail another's call.

    The build is slowed in thread A between its rows and its function (``codegen.compiled``);
    thread B's call comes meanwhile. Both answers are those of an allocator of their own.
    """
    real = codegen.compiled

    def slow(kind, n):
        if kind in ('pseudoinverse', 'gauge') and threading.current_thread().name == 'A':
            time.sleep(0.2)
        return real(kind, n)
    monkeypatch.setattr(codegen, 'compiled', slow)
    B = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0]])
    s = [1.0, 0.8, 1.0, 1.0]
    a = HybridAllocator(B=B, fault_bounds=s, warm_start=False)
    b = a.with_options(1e-9, 20, 'least_squares', False)
    assert b._state is a._state and a._state._pinv_c is None and a._state._gauge_c is None
    tau = [0.1, 0.05, 0.02]
    got = {}

    def run(alloc):
        try:
            got[threading.current_thread().name] = alloc.allocate(tau).setpoints.tolist()
        except Exception as exc:  # noqa: B902 - what the test reports
            got[threading.current_thread().name] = exc
    ta = threading.Thread(target=run, args=(a,), name='A')
    ta.start()
    time.sleep(0.05)
    tb = threading.Thread(target=run, args=(b,), name='B')
    tb.start()
    ta.join()
    tb.join()
    want = HybridAllocator(B=B, fault_bounds=s).allocate(tau).setpoints.tolist()
    assert got == {'A': want, 'B': want}


def test_a_replaced_fault_state_is_freed_at_once():
    """A fault estimate's states go when the cache drops them, with no cyclic collection.

    A state kept alive by a reference cycle would wait for the collector: at 100 states a
    second, its full passes, which the node's frozen start-up objects keep short, would grow.
    """
    rng = np.random.default_rng(4861)
    alloc = HybridAllocator()
    refs = []
    gc.disable()
    try:
        for j in range(40):
            alloc.set_fault_bounds(rng.uniform(0.3, 1.0, 4).tolist())
            alloc.prepare()
            # Every other state replaced before any call (what a call builds lazily, unbuilt).
            for tau in (rng.uniform(-1.0, 1.0, 3), rng.uniform(-0.2, 0.2, 3))[:2 * (j % 2)]:
                alloc.allocate(tau)
                alloc.prepare()
            refs.append(weakref.ref(alloc._state))
        kept = {id(st) for st in alloc._states.values()}
        assert len(kept) == 16
        assert [r() is not None for r in refs] == [id(r()) in kept for r in refs]
    finally:
        gc.enable()


def test_each_side_of_the_batch_is_built_alone_and_alike():
    """The exhaustive step outside Phi builds the W_v side only, the same bits as both built."""
    rng = np.random.default_rng(73)
    B, u_min = layout(6, rng)
    s = [1.0, 0.5, 1.0, 0.8, 1.0, 0.6]
    W_v = [1.0, 0.5, 2.0]
    lone = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, W_v=W_v)._state
    both = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, W_v=W_v)._state
    tau = (lone.B_alive @ np.array(lone.hi) * 1.5).tolist()     # every thruster past its bound
    tn = max(abs(x) for x in tau)
    u, key = lone.exhaustive(*tau, tn, False)
    assert set(lone._batch) == {False}
    C_in, C_out = both.batch()
    assert np.array_equal(lone.batch_side(False), C_out)
    assert (u, key) == both.exhaustive(*tau, tn, False)
    # And the optimum (normalised units, the state's own W_v) against the reference.
    ref = exact_box(tau, lone.B_alive, lone.lo, lone.hi, s=s, W_v=lone.W_v)
    np.testing.assert_allclose(u, ref, atol=1e-7)


@pytest.mark.parametrize('n', [3, 4, 5, 6])
def test_plain_python_rows_equal_the_numpy_batch(n):
    """closed_form's per-pattern rows (Python floats) against the SVD batch, every pattern."""
    rng = np.random.default_rng(67 + n)
    B, u_min = layout(n, rng)
    s = rng.choice([1.0, 0.5, 0.25], n)
    Wq, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    W_v = Wq @ np.diag([1.0, 0.5, 0.1]) @ Wq.T
    state = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, W_v=W_v)._state
    C_in, C_out = state.batch()
    used = 0
    for inside, C in ((True, C_in), (False, C_out)):
        for key in state._keys:
            if state._python_ok(key, inside) is None:
                continue
            used += 1
            got = np.array(state.coefficients(key, inside)).reshape(n, -1)
            want = C[state._index[key]]
            # Values alike to round-off; tolerances (columns 4, 5, 10, 11) differ by design.
            for cols in ([0, 1, 2, 3], [6, 7, 8, 9], [12, 13]):
                scale = 1.0 + np.abs(want[:, cols]).max()
                np.testing.assert_allclose(got[:, cols], want[:, cols], rtol=0,
                                           atol=1e-10 * scale, err_msg=str((key, inside)))
    assert used >= 3 ** n


@settings(max_examples=200, deadline=None)
@given(tau=st.lists(st.floats(-1e308, 1e308, allow_nan=False), min_size=3, max_size=3),
       s=st.lists(st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0)),
                  min_size=4, max_size=4),
       u_min=st.lists(st.floats(-2.0, -0.05), min_size=4, max_size=4),
       mode=st.sampled_from(MODES), warm=st.booleans())
def test_asymmetric_bounds_and_finiteness_for_any_input(tau, s, u_min, mode, warm):
    alloc = HybridAllocator(fault_bounds=s, mode=mode, warm_start=warm, u_min=u_min)
    lo, hi = bounds(s, u_min, np.ones(4))
    for scale in (1.0, 1e-300, 1e-3):
        r = alloc.allocate([scale * x for x in tau])
        assert np.all(np.isfinite(r.u)) and np.all(r.u >= lo) and np.all(r.u <= hi)
        assert np.all(np.abs(r.setpoints) <= 100)
        assert np.all(r.setpoints[np.asarray(s) <= 1e-9] == 0)


@pytest.mark.parametrize('seed', range(12))
def test_small_fault_bounds_with_a_weak_wv_on_the_boundary(seed):
    """s_i down to 0.005 (w_i = 399), W_v of condition up to 1e4, tau on and near dPhi.

    Regression: seed 7 (n = 6, tau on a facet, gauge a hair above 1) certified a wrong
    pattern with the W_v certificate; near dPhi the W_v = I one is used now.
    """
    rng = np.random.default_rng(5000 + seed)
    n = 3 + seed % 4
    B, u_min = layout(n, rng, yaw_factor=1000.0 if seed % 5 == 0 else 1.0)
    s = np.ones(n) if seed % 3 == 0 else rng.choice([1.0, 0.2, 0.02, 0.005], n)
    if seed % 7 == 1 and n >= 4:
        s[rng.integers(n)] = 0.0
    D = 1.0 / np.abs(B).max(axis=1)
    Wq, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Wn = Wq @ np.diag(np.logspace(0, -rng.uniform(0, 3.99), 3)) @ Wq.T
    W_v = Wn @ np.diag(D) if seed % 2 else np.eye(3)
    lo, hi = bounds(s, u_min, np.ones(n))
    taus = taus_for(B, lo, hi, rng, 8)
    for mode in MODES:
        for warm in (False, True):
            alloc = HybridAllocator(B=B, fault_bounds=s, W_v=W_v, mode=mode, warm_start=warm,
                                    u_min=u_min)
            check(alloc, B, s, lo, hi, W_v, taus)


def _bits(values):
    return np.array(values, dtype=float).view(np.int64)


@pytest.mark.parametrize('n', [3, 4, 5, 6])
def test_batch_maps_give_the_scalar_rows_bit_for_bit(n):
    """closed_form.batch_sets (every set at once) against its scalar definition, every pattern.

    Rows in physical units, random fault weights, a dead thruster, W_v full (both sides of
    Phi): each pattern's rows from the state's batch equal python_rows bit for bit (the batch
    is an optimisation of the scalar code, not an approximation), and the same patterns are
    served by the closed form.
    """
    rng = np.random.default_rng(211 + n)
    served = 0
    for trial in range(6):
        B, u_min = layout(n, rng, yaw_factor=1000.0 if trial == 1 else 1.0)
        s = rng.uniform(0.2, 1.0, n)
        if trial >= 3 and n > 3:
            s[rng.integers(n)] = 0.0
        Wq, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        W_v = None if trial % 2 else Wq @ np.diag([1.0, 0.5, 0.1]) @ Wq.T
        state = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, W_v=W_v)._state
        for inside in (True, False):
            for key in state._keys:
                want = state.python_rows(key, inside)
                served_here = state._maps_of(inside or state._identity_W,
                                             state._free_id[state._index[key]]) is not None
                assert served_here == (want is not None), (key, inside)
                if want is None:
                    continue
                served += 1
                got = state.coefficients(key, inside)
                assert np.array_equal(_bits(got), _bits(want)), (trial, key, inside)
    assert served > 6 * 3 ** (n - 1)


def _assert_batch_is_scalar(state):
    """Every pattern's rows from the state's batch equal python_rows bit for bit."""
    served = 0
    for inside in (True, False):
        for key in state._keys:
            want = state.python_rows(key, inside)
            got = state._maps_of(inside or state._identity_W,
                                 state._free_id[state._index[key]])
            assert (got is not None) == (want is not None), (key, inside)
            if want is not None:
                served += 1
                assert np.array_equal(_bits(state.coefficients(key, inside)), _bits(want)), \
                    (key, inside)
    return served


@pytest.mark.parametrize('W_v', [None, [1.0, 0.3, 2.0]])
def test_batch_maps_bit_for_bit_for_one_allocator_s_successive_fault_states(W_v):
    """The paper's B (exact zeros, so -0.0 products) through many fault states of one allocator.

    What the batch caches per alive set and W_v is shared by the states: each state, built
    after others (and again after others), still gives python_rows' bits for every pattern.
    """
    rng = np.random.default_rng(229)
    alloc = HybridAllocator(W_v=W_v)
    states = [np.ones(4), [1.0, 0.5, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0],
              [1.0, 0.0, 0.0, 1.0]]
    states += [rng.uniform(0.2, 1.0, 4) for _ in range(4)]
    states += [np.r_[0.0, rng.uniform(0.2, 1.0, 3)], states[4]]
    served = 0
    for s in states + states[::-1]:
        alloc._states.clear()
        alloc.set_fault_bounds(s)
        served += _assert_batch_is_scalar(alloc._state)
    assert served > 2 * len(states) * 27


def test_batch_maps_leave_dependent_free_sets_to_the_svd_batch():
    """Two parallel thrusters: a pair or triple holding both is the SVD batch's; still exact."""
    rng = np.random.default_rng(223)
    B, u_min = layout(5, rng)
    B[:, 3] = -0.5 * B[:, 1]
    alloc = HybridAllocator(B=B, u_min=u_min)
    state = alloc._state
    ok = [state._maps_of(True, f) is not None for f in range(1 << 5)]
    both = [m for m in range(1 << 5) if m >> 1 & 1 and m >> 3 & 1]
    assert not any(ok[m] for m in both if bin(m).count('1') <= 3)
    assert all(ok[m] for m in both if bin(m).count('1') > 3)
    lo, hi = np.array(state.lo), np.array(state.hi)
    for tau in rng.uniform(-1.2, 1.2, (40, 3)) * np.abs(B).sum(axis=1):
        r = alloc.allocate(tau)
        ref = exact_box(tau, B, lo, hi)
        np.testing.assert_allclose(r.u, ref, atol=1e-7)


def smooth_trajectory(B, calls, dk, w):
    """Return a smooth tau trajectory to 1.3 times Phi's extent and back (sines of rates w)."""
    k = np.arange(calls) * dk
    ext = np.abs(B).sum(axis=1)
    return 1.3 * ext * np.stack([np.sin(w[0] * k), np.sin(w[1] * k + 1.0),
                                 np.sin(w[2] * k + 2.0)], axis=1)


@pytest.mark.parametrize('n', [4, 6])
def test_warm_step_gives_what_the_full_path_gives(n):
    """The warm start's shortcut (no pseudoinverse, no gauge) against the full path.

    A smooth trajectory in and out of Phi: with warm_step switched off every call takes the
    full path; both give the same u to round-off and the same setpoints, and the region
    differs at most within round-off of dPhi.
    """
    rng = np.random.default_rng(227 + n)
    B, u_min = layout(n, rng)
    taus = np.vstack([smooth_trajectory(B, 3000, 0.01, (0.7, 0.5, 0.3)),
                      smooth_trajectory(B, 3000, 0.02, (0.31, 0.23, 0.17))])
    fast = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    full = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    full._state.warm_step = lambda *args: (None,) * 5
    shortcut = regauged = entered = 0
    for tau in taus:
        st = fast._state
        t = (np.array(fast._row_scale) * tau).tolist()
        warm = fast._warm
        taken = st.warm_step(*t, float(np.abs(t).max()), warm) if warm is not None else None
        shortcut += taken is not None and taken[0] is not None
        assert_warm_start_consistent(fast)
        if taken is not None and taken[0] is not None and warm[2]:
            n0, n1, n2, k = st._facet_rows[warm[3]]
            if not (n0 * t[0] + n1 * t[1] + n2 * t[2]) * k > 1.0 + 1e-9:
                g, f = st.gauge(*t)
                if taken[2]:
                    # tau came into Phi: certified with the inside rows, no facet.
                    entered += 1
                    assert g <= 1.0 + 1e-9 and taken[4] is None
                else:
                    # Outside, but no longer by the warm facet: the gauge's facet proved it.
                    regauged += 1
                    assert taken[4] == f != warm[3]
        a, b = fast.allocate(tau), full.allocate(tau)
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
        assert a.setpoints.tolist() == b.setpoints.tolist()
        if a.region != b.region:
            assert abs(fast._state.gauge(*(np.array(fast._row_scale) * tau).tolist())[0]
                       - 1.0) < 1e-9
    assert shortcut > len(taus) // 2
    assert regauged > 0 and entered > 0, (regauged, entered)


def assert_warm_start_consistent(alloc):
    """Check that the warm start's rows are its pattern's own on the side it names."""
    warm = alloc._warm
    if warm is None:
        return
    st = alloc._state
    u, key, outer, facet, c, spans = warm[:6]
    if c is not None:
        assert c == st.coefficients(key, not outer)
    if outer and st._gauge_fn is not None:
        # (B short of rank has no gauge and no warm_step: outer names the W_v rows alone.)
        assert facet is not None
    if spans:
        assert not outer and st._spanning(key)


@pytest.mark.parametrize('seed', range(12))
def test_warm_step_gives_what_the_full_path_gives_on_random_states(seed):
    """The warm start against the full path: random layouts, s_i, dead thrusters and W_v.

    n = 3..6 in physical units, some thrusters weak or out, W_v full positive definite or
    I: along a smooth trajectory in and out of Phi, the same u to 1e-9 and the same setpoints
    in every call, and a region differing only within 1e-9 of dPhi (where either is right).
    """
    rng = np.random.default_rng(3100 + seed)
    B, u_min, s, W_v = random_state(rng, int(rng.integers(3, 7)), seed, 0.3, 0.01)
    try:
        fast = HybridAllocator(B=B, u_min=u_min, W_v=W_v, fault_bounds=s)
    except ValueError:
        pytest.skip('a state the core refuses (its conditioning)')
    full = HybridAllocator(B=B, u_min=u_min, W_v=W_v, fault_bounds=s)
    full._state.warm_step = lambda *args: (None,) * 5
    for tau in smooth_trajectory(B, 600, 0.02, rng.uniform(0.1, 1.0, 3)):
        a, b = fast.allocate(tau), full.allocate(tau)
        assert_warm_start_consistent(fast)
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
        assert a.setpoints.tolist() == b.setpoints.tolist()
        if a.region != b.region:
            g = fast._state.gauge(*(np.array(fast._row_scale) * tau).tolist())[0]
            assert abs(g - 1.0) < 1e-9


def counting_steps(state):
    """Wrap a fault state's generated step and step_in; return the list their calls count in."""
    calls = [0]
    for name in ('_step_fn', '_step_in_fn'):
        fn = getattr(state, name)

        def counted(*args, fn=fn):
            calls[0] += 1
            return fn(*args)
        setattr(state, name, counted)
    return calls


def test_coming_into_phi_frees_the_thruster_of_largest_multiplier_per_depth_first():
    """Coming into Phi from outside, the warm start certifies in two steps in nearly every call.

    tau swings 2 % in and out of dPhi while its direction turns (n = 4..6 in physical units,
    143 entries each). Coming in frees one saturated thruster of the outside pattern; the
    warm start tries first the one of largest stage-1 multiplier per depth m_j / |n . b_j|
    (solver.FaultState._entering): the pattern itself fails, that one certifies. In thruster
    order the same calls take two steps in about a third of the entries. Every entry gives
    the full path's u.
    """
    two = entries = 0
    for seed, n in itertools.product(range(6), (4, 5, 6)):
        rng = np.random.default_rng(seed)
        B, u_min = layout(n, rng)
        alloc = HybridAllocator(B=B, u_min=u_min)
        full = HybridAllocator(B=B, u_min=u_min)
        full._state.warm_step = lambda *args: (None,) * 5
        st = alloc._state
        calls = counting_steps(st)
        a, b = np.linalg.qr(rng.normal(size=(3, 2)))[0].T
        scale = np.array(alloc._row_scale)
        for k in range(3000):
            d = np.cos(0.01 * k) * a + np.sin(0.01 * k) * b
            tau = (1.0 + 0.02 * np.sin(0.3 * k)) / st.gauge(*(d * scale).tolist())[0] * d
            warm = alloc._warm
            calls[0] = 0
            r = alloc.allocate(tau)
            if warm is not None and warm[2] and r.region != 'outside':
                entries += 1
                two += calls[0] <= 2
                np.testing.assert_allclose(r.u, full.allocate(tau).u, atol=1e-9)
    assert entries == 18 * 143
    assert two >= 0.85 * entries, (two, entries)


def test_solve_redoes_no_step_the_warm_start_took():
    """What warm_step tried and saw fail is handed to solve (visited), never certified again.

    Within one call no pattern is stepped twice on the same rows after a step that proposed
    another pattern (a step that certified, or step_in's clipped None, may be redone: solve
    accepts what warm_step may not). Random layouts n = 4..6, W_v I or full, a trajectory in
    and out of Phi; the warm start must have handed over in some calls.
    """
    handed = 0
    for seed, n in itertools.product(range(4), (4, 5, 6)):
        rng = np.random.default_rng(4100 + seed)
        B, u_min = layout(n, rng)
        A = rng.normal(size=(3, 3))
        W_v = A @ A.T + 0.1 * np.eye(3) if seed % 2 else None
        try:
            alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
        except ValueError:
            continue
        st = alloc._state
        seen = {}
        for name in ('_step_fn', '_step_in_fn'):
            fn = getattr(st, name)

            def recorded(t0, t1, t2, tn, key, c, fn=fn):
                out = fn(t0, t1, t2, tn, key, c)
                assert (key, id(c)) not in seen, (key, seen[(key, id(c))])
                if out.__class__ is tuple:
                    seen[(key, id(c))] = out
                return out
            setattr(st, name, recorded)
        warm_step = st.warm_step

        def counted(*args):
            nonlocal handed
            got = warm_step(*args)
            handed += got[0] is None and got[1] is not None
            return got
        st.warm_step = counted
        for tau in smooth_trajectory(B, 3000, 0.02, rng.uniform(0.1, 1.0, 3)):
            seen.clear()
            alloc.allocate(tau)
    assert handed > 0


def test_just_beyond_the_near_band_an_ill_conditioned_W_v_certifies_one_pattern_only():
    """A review's fuzz (seed 1942): tau 1.3e-9 outside dPhi, W_v full (cond 71), three alive.

    The previous call was in the near band (9.9e-10 outside: the W_v = I rows decide); this
    one is just beyond it, where the W_v rows decide. The warm pattern's stage-1 gradient has
    the wrong sign, 5.2e-10 (exact: rational arithmetic), within its rows' round-off
    allowance, 2.5e-9: the warm call certified it, 3e-3 away in u (a setpoint step later in
    that run). Now that sign is left unresolved by the rows and settled from the residual
    (``FaultState._settle``; see the test after the next).
    """
    B = [[25.23219557708897, -26.6048701553039, -67.73660126458049, 53.126417569380976],
         [-11.560529353313996, -78.27365499683226, -93.76336265456416, 27.076783428508325],
         [13.604130397005417, -42.933467283581024, -3.3912014488447175, -41.76281849340913]]
    W_v = [[0.19744533809487358, 0.5510066554068657, -0.3091812357793945],
           [0.5510066554068657, 3.626685783563119, -2.7079331095012087],
           [-0.3091812357793945, -2.7079331095012087, 5.766460956860958]]
    s = np.array([0.0, 1.0, 1.0, 1.0])
    tau = [131.1020008686869, 151.29889857493305, -21.512411445262163]
    alloc = HybridAllocator(B=B, W_v=W_v, fault_bounds=s)
    alloc.allocate([129.44969783265216, 146.8294739863334, -23.785556165302424])
    ref = exact_box(np.array(tau), np.array(B), -s, s, s, np.array(W_v))
    np.testing.assert_allclose(alloc.allocate(tau).u, ref, atol=1e-6)


@pytest.mark.parametrize('compiled', [True, False])
def test_a_short_set_moved_to_the_closed_form_by_its_own_w_v_factor_keeps_a_sign_test(compiled):
    """A targeted fuzz (r7, case 3870): tau 1.4e-7 outside an edge of Phi, W_v full (cond 1e3).

    One cold call. The pattern with the free set {1, 2} has a stage-1 gradient of the wrong
    sign on thruster 3 (exact: rational arithmetic); it is 6.9e-5 from tau in J1 where the
    optimum is 1.4e-8. The bound cond W_v * cond B_F leaves the set to the SVD batch
    (REL * kappa: allowance 3e-11, the sign seen). Routed by the set's own cond(W_v B_F)
    (3.9 cond B_F), as for one commit, the closed form served it, whose REL * kappa^2
    allowance (1e-9) let the wrong sign pass: u 0.12 off (7.5e-2 of the bounds' span;
    setpoints 3 to 12 steps).
    """
    B = [[59.94685624093166, 52.7139365947767, 20.400877040170922, -143.1102059464776,
          -9.670441936515193, -9.783719832382518],
         [4.22083902549061, -85.02523589476833, -75.43132859466489, -136.2998050826055,
          -27.929673720978606, -36.555062358153194],
         [41.73579459199644, 21.691300410867623, 16.0598667969715, 5.725062034898796,
          0.8326123202758929, -20.08229630210941]]
    W_v = [[0.1480748872484391, -0.01003404604455565, -0.43091615482910944],
           [-0.01003404604455565, 0.003898477598861737, 0.025755558236437763],
           [-0.43091615482910944, 0.025755558236437763, 1.267320336116127]]
    u_min = [-0.41434194318676465, -0.7269561535056847, -0.9686128734020507,
             -0.47465781089164727, -0.643717987864723, -0.5819690132604096]
    u_max = [0.7017318437852664, 0.3111035880850014, 0.5412316072734933, 0.9090388477980451,
             0.9017080721304152, 0.5020531731241928]
    tau = [-20.096211500807037, 135.44957675559766, -56.263511383517915]
    alloc = HybridAllocator(B=B, W_v=W_v, u_min=u_min, u_max=u_max, compiled=compiled)
    ref = exact_box(np.array(tau), np.array(B), np.array(u_min), np.array(u_max),
                    W_v=np.array(W_v))
    np.testing.assert_allclose(alloc.allocate(tau).u, ref, atol=1e-6)


def _j1(B, W_v, u, tau):
    return float(np.linalg.norm(np.asarray(W_v) @ (np.asarray(B) @ u - tau)))


@pytest.mark.parametrize('compiled', [True, False])
def test_a_free_thruster_the_rows_would_clip_is_settled_from_the_residual(compiled):
    """A targeted fuzz (r8, case 4072): tau 5e-12 outside a vertex of Phi, W_v cond 9.9e3.

    The warm pattern frees thrusters 0, 2 and 4 (a set of rank 3); its rows put thruster 4
    at 1 + 3.9e-8, past its bound by less than their round-off allowance (REL kappa^2 with
    kappa = cond W_v cond B_F: 2.6e-6), so they clipped it and certified a u whose others
    stayed where 4's overshoot put them: its residual J1 = |W_v (B u - tau)| was 7.3e-7, the
    optimum's (thruster 4 saturated, a cold start's answer) 1e-13, and u was 5.2e-4 of the
    bounds away. Now a clip within the allowance is left unresolved by step_out and the
    free thrusters are computed again accurately (``FaultState._free_values``, allowance
    1e-12 here). The independent reference can miss this one itself (J1 2.1e-9 on one CPU,
    8e-14 on another: its stage 1 can stop short), so the test holds u to the cold start and
    J1 to round-off of tau's size, and to no worse than the reference's beyond that.
    """
    B = [[-59.95466407176941, -118.89270883645544, -40.125527406229054, -34.63895722870634,
          11.192781084243663],
         [-65.18305685680306, 61.73799510294824, -2.4326001113122433, 85.92808560359173,
          32.10281169372924],
         [-14.218621099038609, 64.3150126976171, -14.055676604013877, 53.01448043640948,
          0.478590191951591]]
    W_v = [[0.2814404927051306, 0.2989629236036357, 0.06442623555645162],
           [0.2989629236036357, 0.31857377473836623, 0.06729841730661193],
           [0.06442623555645162, 0.06729841730661193, 0.016396350928946705]]
    s = np.array([0.26478198740634734, 1.0, 0.9085053028389356, 0.6596181574770764, 1.0])
    taus = [[-78.32382337653539, 169.95075312882588, 116.26422302985034],
            [-78.32390170043709, 169.95092307974897, 116.26433929418964],
            [-78.32390170082871, 169.95092308059873, 116.26433929477096]]
    warm = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, compiled=compiled)
    for tau in taus[:2]:
        warm.allocate(tau)
    u = warm.allocate(taus[2]).u
    cold = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, compiled=compiled,
                           warm_start=False).allocate(taus[2]).u
    ref = exact_box(np.array(taus[2]), np.array(B), -s, s, s, np.array(W_v))
    assert np.all(np.abs(u) <= s)
    np.testing.assert_allclose(u, cold, atol=1e-9)
    assert _j1(B, W_v, u, taus[2]) < 1e-11
    tie = residual_tie(B, W_v, taus[2])
    assert _j1(B, W_v, u, taus[2]) <= _j1(B, W_v, ref, taus[2]) + tie


@pytest.mark.parametrize('compiled', [True, False])
def test_on_dphi_a_short_free_set_with_a_residual_does_not_certify(compiled):
    """A targeted fuzz (r8, case 972): tau on dPhi (gauge 1 to round-off), W_v cond 10, n = 6.

    Inside Phi the W_v = I rows decide. The pattern (-1, 0, 1, -1, 0, 1) frees two thrusters
    (rank 2): tau is off their plane, its residual 8.6e-7, but thruster 5's stage-1 gradient
    lay within the rows' allowance and its multiplier kept it saturated: u 1.7e-5 of the
    bounds from the optimum, which frees it (0.999998). A nonzero gradient within the
    allowance is now settled from the residual inside Phi too (``FaultState._signs``: one of
    round-off's size counts as zero there, the optimum's own having none). The reference
    (scipy, quadprog) decides this one.
    """
    B = [[-147.95713552230285, -119.30105649872847, 13.986230748211586, -93.649576223469,
          91.4304973291551, -20.285887211524198],
         [76.36225128507994, 1.7855085746468806, -80.52802060381347, 14.052939054493445,
          -10.50603835268378, 158.25826765587271],
         [14.841982440168335, -17.66415459289131, -34.92594123587582, 45.92293475030401,
          12.289485605855907, 19.02319846175105]]
    W_v = [[0.4724712853982931, 0.1643189416380298, -0.046876604889064276],
           [0.1643189416380298, 0.3672389348012493, -0.000600371454647396],
           [-0.04687660488906429, -0.0006003714546473839, 0.20356911279953413]]
    tau = [389.0975667704039, -18.43385642060838, -54.36770336014439]
    s = np.ones(6)
    for warm_start in (True, False):
        alloc = HybridAllocator(B=B, W_v=W_v, compiled=compiled, warm_start=warm_start)
        alloc.allocate([389.0971776728371, -18.433837986751957, -54.367648992441026])
        u = alloc.allocate(tau).u
        ref = exact_box(np.array(tau), np.array(B), -s, s, s, np.array(W_v))
        np.testing.assert_allclose(u, ref, atol=1e-8)
        assert _j1(B, W_v, u, tau) < 1e-9


@pytest.mark.parametrize('compiled', [True, False])
def test_asymmetric_bounds_a_clipped_free_thruster_outside_is_settled(compiled):
    """A targeted fuzz (r8, case 5871): tau 1e-11 outside a vertex, asymmetric bounds.

    W_v cond 5e3. The optimum frees thrusters 0, 2 and 3; the rows put 0 past its bound
    within their allowance (1.6e-7 of it) and clipped it: J1 2.9e-7, where the optimum's is
    round-off (3e-13: tau is within that of Phi in W_v's metric). The reference's stage 1
    can stop short (1.9e-10 on one CPU); u must do at least as well, to round-off.
    """
    B = [[53.957962181136985, 150.61790722953646, 17.99981221223597, -51.637482792891355],
         [-39.51608396051081, -52.76468119076219, 155.45251850793068, 29.353155264897325],
         [36.3194243018133, -38.65757041045178, -100.9193582324675, -28.940780033267743]]
    W_v = [[0.6366440575854821, -0.14692349746085745, 0.27315404903667667],
           [-0.14692349746085745, 0.25782904621749647, 0.04510382569142529],
           [0.27315404903667667, 0.045103825691425306, 0.16973369261181132]]
    u_min = np.array([-0.9786049231738261, -0.814951890811394, -0.7336225107467194,
                      -0.608716828410562])
    u_max = np.array([0.7587542190564591, 0.5813041595352455, 0.369631158859546,
                      0.4221816473931911])
    tau = [-43.7198335625822, 52.610137306923995, 39.375257681964456]
    for warm_start in (True, False):
        alloc = HybridAllocator(B=B, W_v=W_v, u_min=u_min, u_max=u_max, compiled=compiled,
                                warm_start=warm_start)
        alloc.allocate([-43.71988679558449, 52.61016756704702, 39.37522784695843])
        u = alloc.allocate(tau).u
        ref = exact_box(np.array(tau), np.array(B), u_min, u_max, np.ones(4), np.array(W_v))
        assert np.all(u <= u_max) and np.all(u >= u_min)
        assert _j1(B, W_v, u, tau) < 1e-11
        assert _j1(B, W_v, u, tau) <= _j1(B, W_v, ref, tau) + residual_tie(B, W_v, tau)


@pytest.mark.parametrize('compiled', [True, False])
def test_the_exhaustive_step_breaks_a_residual_tie_by_the_stage_1_signs(compiled):
    """A targeted fuzz (r8, case 5120): tau 1e-9 outside an edge, W_v cond 5e3, n = 6, cold.

    The chains cycle (20 iterations) and the exhaustive step decides. Two patterns' accurate
    residuals, 6e-13 and 4.9e-11, lie within each other's round-off bound (the free values'
    allowance, 1e-10 for the second), so cost decided, for the second: u 1.8e-6 of the bounds
    from the optimum. Its stage-1 signs are wrong (exact: rational arithmetic) and the
    first's right: a tied pattern with a wrong sign is no longer taken.
    """
    B = [[21.344536744861244, 171.8966280890565, -66.97356795355299, -34.37420797893793,
          30.180579872702513, 37.368382832664196],
         [-34.43297737300981, 64.2980042553685, -146.36295049836224, 69.03447483321754,
          -22.588788448492892, -73.51494321262707],
         [10.17289044633203, -64.13156441070645, -140.4580121682637, -13.303841768228251,
          -22.34495769206748, 48.191990012755205]]
    W_v = [[0.22387904421961066, -0.18143513555562266, -0.178749057682695],
           [-0.18143513555562268, 0.2346738469505206, 0.11243135283698724],
           [-0.178749057682695, 0.11243135283698724, 0.154966090780027]]
    s = np.array([0.7432958334967932, 1.0, 1.0, 0.9531144755947383, 1.0, 1.0])
    u_min = np.array([-0.3321316184341736, -0.9767592963165896, -0.48274892505136285,
                      -0.6694761786044275, -0.5724540326362411, -0.6422955618430306])
    u_max = np.array([0.6650782852830416, 0.9204230964384896, 0.6087164962093592,
                      0.9428235730034473, 0.7010528278857042, 0.8107437381391511])
    taus = [[218.4972144712514, 57.35370084133857, 67.36373142448485],
            [218.49215066272137, 57.36436676586843, 67.36175437862784],
            [218.48686857306038, 57.374975393441325, 67.35971003565813]]
    alloc = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, u_min=u_min, u_max=u_max,
                            warm_start=False, compiled=compiled)
    for tau in taus[:2]:
        alloc.allocate(tau)
    r = alloc.allocate(taus[2])
    ref = exact_box(np.array(taus[2]), np.array(B), s * u_min, s * u_max, s, np.array(W_v))
    np.testing.assert_allclose(r.u, ref, atol=1e-8 * float(np.max(s * (u_max - u_min))))


def _free_values_reference(st, key, tau, inner):
    """Return NumPy's answer to FaultState._free_values: lstsq for stage 1, pinv for stage 2."""
    cols = np.array(st._cols).T                    # 3 x na, the state's normalised columns
    w = np.array(st._w)
    lo, hi = np.array(st.lo), np.array(st.hi)
    k = np.array(key)
    fixed = np.where(k > 0, hi, lo) * (k != 0)
    c = np.asarray(tau) - cols @ fixed
    F = np.flatnonzero(k == 0)
    W = np.eye(3) if inner else np.array(st._W_rows)
    BF = cols[:, F]
    x = np.linalg.lstsq(W @ BF, W @ c, rcond=1e-12)[0]
    target = BF @ x                                # stage 1's fitted wrench
    sw = np.sqrt(w[F])
    v = np.linalg.pinv(BF / sw, rcond=1e-12) @ target
    return dict(zip(F.tolist(), (v / sw).tolist()))


@pytest.mark.parametrize('n', [4, 6])
@pytest.mark.parametrize('inner', [True, False])
def test_free_values_agree_with_numpy_within_their_allowance(n, inner):
    """_free_values (Gram-Schmidt, math.fsum) against NumPy's lstsq and pinv, every pattern.

    Random layouts, fault weights and a full W_v (cond ~30); each value within the
    allowance it returns (plus NumPy's own round-off), and the allowance no wider than
    1e-6 (it is REL times the factorisations' conditions: ~1e-12 to 1.5e-8 here).
    """
    rng = np.random.default_rng(83 + n + 2 * inner)
    B, u_min = layout(n, rng)
    A = rng.normal(size=(3, 3))
    W_v = A @ A.T + 0.5 * np.eye(3)
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v, fault_bounds=rng.uniform(0.3, 1.0, n))
    st = alloc._state
    checked = 0
    for _ in range(6):
        tau = tuple((rng.uniform(-1.5, 1.5, 3) * np.abs(st.B_alive).sum(axis=1)).tolist())
        for key in st._keys:
            if key.count(0) == 0 or st.layout.rank[st._independent(key)[1]] == 0:
                continue
            got = st._free_values(key, *tau, inner)
            ref = _free_values_reference(st, key, tau, inner)
            assert got.keys() == ref.keys()
            for j, (x, e) in got.items():
                assert e <= 1e-6
                assert abs(x - ref[j]) <= e + 1e-12 * (1.0 + abs(ref[j])), (key, j)
                checked += 1
    assert checked > 100


@pytest.mark.parametrize('compiled', [True, False])
def test_inside_phi_a_clip_within_the_free_values_allowance_keeps_no_residual(compiled):
    """A review fuzz (r8-review): tau at dPhi, a column 1e-3 of the others, diagonal W_v.

    Cold start. The pattern (0, 0, 0, 1, -1) frees a set of condition 7e4; its closed form
    puts thruster 1 past its lower bound by 3.4e-10 (rationals), within the allowance
    ``_free_values`` gives it (8.6e-10, ~100 times its actual error), so the settled step
    clipped it and certified: thruster 0 stayed where 1's overshoot put it, 4e-8 from the
    optimum, and tau was left a residual |W_v (B u - tau)| of 9.2e-8 (the reference's:
    9.6e-11). Now the pattern with thruster 1 saturated is judged by its residual too
    (``FaultState._unclipped``): 1.0e-10. u is then 6e-9 from the reference: tau is ~1e-10
    outside dPhi, in the gauge's band, where the W_v = I rows serve it (README, "The band of
    dPhi").
    """
    B = [[-0.14999106337471405, 52.680854316368425, -43.34344664893377, -101.81636299074901,
          -46.47117227065244],
         [0.07202474974471192, 113.8583545981237, -68.55742880615274, -85.31842629509708,
          -75.95555955959964],
         [0.05736024489762404, -1.9460805747337941, 4.800730172320472, 64.07604235929676,
          -30.29328134859531]]
    W_v = np.diag([1.8676554027585197, 2.1919620385364063, 2.2480784199730177])
    u_min = np.array([-0.3024185357945488, -0.5944859619772564, -0.543687328481757,
                      -0.8247622782790072, -0.8329420007754125])
    u_max = np.array([0.891929618850166, 0.43852830370703927, 0.7699160747051486,
                      0.9598892147498684, 0.5440437854034562])
    s = np.array([0.5040668397534923, 0.4106111683256991, 0.5783916713962093,
                  0.5156586025880938, 0.8495288791659144])
    tau = np.array([-48.98667350915095, -45.71475013204681, 55.68911491011694])
    alloc = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, u_min=u_min, u_max=u_max,
                            warm_start=False, compiled=compiled)
    u = alloc.allocate(tau).u
    ref = exact_box(tau, np.array(B), s * u_min, s * u_max, s, W_v)
    assert _j1(B, W_v, ref, tau) < 1e-9
    assert _j1(B, W_v, u, tau) < 1e-9
    np.testing.assert_allclose(u, ref, atol=2e-8)


@pytest.mark.parametrize('compiled', [True, False])
@pytest.mark.parametrize('seed', [2579, 39110, 42150, 50648])
def test_make_fuzz_cases_warm_and_cold_reach_the_least_residual(seed, compiled):
    """Four ``make fuzz`` cases: tau at dPhi, warm from a call 1e-4 away or cold. Fail before.

    2579 (n = 4, a vertex, outside): the warm search settled (0, 1, 0, 0), thruster 2's
    accurate value past its lower bound within its round-off; the certificate clipped it,
    leaving J1 = |W_v (B u - tau)| = 1.2e-7 and u 1.2e-5 of the span from the optimum
    (1, 0, -1, 0), J1 4.5e-8 (every pattern enumerated by NumPy). Now the pattern with it
    saturated does better by its u's residual and the step goes there (``_unclipped``).
    39110 (n = 4, outside): the same, but saturating the clipped thruster puts another
    past its bound, so the clip stood: J1 9.7e-8 against 1.4e-9. Now the step goes there
    all the same. 42150 (n = 5, one dead, tau 1e-8 inside dPhi): the W_v = I rows and the
    settled signs counted a gradient within its round-off as zero although the u left a
    residual (J1 2.0e-7; the optimum's 1e-13). Now such a sign is decided exactly.
    50648 (n = 6, tau in Phi at a vertex, cold): the search cycled and the exhaustive step
    took a u of J1 8.7e-8, tied with the optimum by its round-off bound and cheaper. Now in
    Phi only the candidates that reproduce tau are tied.
    """
    from fuzz_exactness import draw
    c = draw(seed)
    kw = {'B': c['B'], 'W_v': c['W_v'], 'fault_bounds': c['s'], 'u_min': c['lo'],
          'u_max': c['hi'], 'compiled': compiled}
    cold = HybridAllocator(warm_start=False, **kw).allocate(c['tau']).u
    warm = HybridAllocator(**kw)
    warm.allocate(c['before'])
    u = warm.allocate(c['tau']).u
    ref = exact_box(c['tau'], c['B'], c['s'] * c['lo'], c['s'] * c['hi'], c['s'], c['W_v'])
    for got in (u, cold):
        assert _j1(c['B'], c['W_v'], got, c['tau']) <= \
            _j1(c['B'], c['W_v'], ref, c['tau']) + residual_tie(c['B'], c['W_v'], c['tau'])
    np.testing.assert_allclose(u, cold, atol=1e-9)


def test_the_exhaustive_step_counts_no_clip_of_the_last_bits():
    """A review's case (r9): three thrusters alive, two of them parallel (B of rank 2).

    The exhaustive step's ties prefer a u that needed no clip. Here the optimum's own pattern
    (all free) puts thruster 4 5e-16 past its bound, the last bits: counted as a clip, it
    lost the tie to a pattern of the same residual (exactly: parallel columns) and 24 % more
    cost, 0.40 of the span off in u. Now a clip that moves the residual less than the
    round-off of one of tau's size is none.
    """
    B = [[50.44259842438971, 90.70566851214441, -239.03493052659806, -4.517225159475056,
          46.54224172479528, 97.1044880051014],
         [-57.53674599383552, -144.5084576440104, 380.8204018563297, -2.4285512261587683,
          -79.24340703257019, 182.6427818258495],
         [-197.09591107217986, 148.58377225725613, -391.5600012819245, 83.34940231745365,
          -27.39407020310201, -32.101677412451345]]
    W_v = np.diag([0.0027875068130715527, 0.000321834621062321, 0.23748790883461435])
    s = np.array([0.0, 0.3798912491515455, 1.0, 0.0, 0.6274792371294846, 0.0])
    lo = np.array([-0.7532477691693984, -0.4346413404369504, -0.5125677665660913,
                   -0.8917761633846053, -0.6736719160464479, -0.343324457488125])
    hi = np.array([0.4273216612229759, 0.5358023633052694, 0.4846613260887014,
                   0.6541698108624214, 0.6525269190306773, 0.5540730473924385])
    tau = np.array([-28.849017569066163, 43.875210242091384, -89.68996598990881])
    alloc = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, u_min=lo, u_max=hi,
                            warm_start=False)
    st = alloc._state
    t = tau * np.array(alloc._row_scale)
    u, _ = st.exhaustive(*t, float(np.max(np.abs(t))), False)
    ref = exact_box(tau, np.array(B), s * lo, s * hi, s, W_v)
    alive = s > 0
    np.testing.assert_allclose(u, ref[alive], atol=1e-9)
    np.testing.assert_allclose(alloc.allocate(tau).u, ref, atol=1e-9)


@pytest.mark.parametrize('n', [4, 6])
def test_the_scaling_mode_on_dphi_settles_nothing(n):
    """The scaling mode puts tau on dPhi, and a u that reproduces tau is taken unsettled.

    There every stage-1 gradient is round-off's: the rows leave their signs unresolved, and
    _step_inner takes a u that reproduces tau without settling (~0.1 ms a call). Random far
    commands: u the reference's, and no settling.
    """
    rng = np.random.default_rng(89 + n)
    B, u_min = layout(n, rng)
    alloc = HybridAllocator(B=B, u_min=u_min, mode='scaling')
    settled = []
    for state in [alloc._state]:
        real = state._settle
        state._settle = lambda *a, _real=real: settled.append(a) or _real(*a)
    lo, hi = np.asarray(u_min, dtype=float), np.ones(n)
    for _ in range(200):
        tau = rng.normal(size=3) * 4.0 * np.abs(np.asarray(B)).sum(axis=1)
        r = alloc.allocate(tau)
        t = tau * max_scaling_box(tau, np.asarray(B), lo, hi)
        ref = exact_box(t, np.asarray(B), lo, hi, np.ones(n))
        np.testing.assert_allclose(r.u, ref, atol=1e-7)
    assert not settled


DEFECT_B = [[25.23219557708897, -26.6048701553039, -67.73660126458049, 53.126417569380976],
            [-11.560529353313996, -78.27365499683226, -93.76336265456416, 27.076783428508325],
            [13.604130397005417, -42.933467283581024, -3.3912014488447175, -41.76281849340913]]
DEFECT_W_V = [[0.19744533809487358, 0.5510066554068657, -0.3091812357793945],
              [0.5510066554068657, 3.626685783563119, -2.7079331095012087],
              [-0.3091812357793945, -2.7079331095012087, 5.766460956860958]]


@pytest.mark.parametrize('compiled', [True, False])
@pytest.mark.parametrize('settle', [True, False])
def test_a_sign_the_rows_leave_unresolved_outside_is_settled_from_the_residual(compiled, settle):
    """The review's case: the wrong pattern's sign is within its rows' allowance, _settle frees it.

    Its gradient, 5.2e-10, lies within its rows' round-off allowance, 2.5e-9: step_out leaves
    the sign unresolved, and _settle's gradient from the residual (round-off ~1e-12) frees
    the thruster. With _settle taking the rows' word (``settle`` False) the warm call is
    3e-3 off: this is what the test tells apart.
    """
    s = np.array([0.0, 1.0, 1.0, 1.0])
    alloc = HybridAllocator(B=DEFECT_B, W_v=DEFECT_W_V, fault_bounds=s, compiled=compiled)
    st = alloc._state
    if not settle:
        st._settle = lambda t0, t1, t2, tn, key, c: st._step_fn(t0, t1, t2, tn, key, c)
    alloc.allocate([129.44969783265216, 146.8294739863334, -23.785556165302424])
    tau = [131.1020008686869, 151.29889857493305, -21.512411445262163]
    ref = exact_box(np.array(tau), np.array(DEFECT_B), -s, s, s, np.array(DEFECT_W_V))
    err = np.abs(alloc.allocate(tau).u - ref).max()
    assert (err < 1e-9) if settle else (err > 1e-3)


TARGETED = {
    # r7's targeted fuzz, case 4246: tau 1e-7 outside an edge, W_v of condition 1e3. The
    # optimum's gradients are right-signed within their allowance, and its multiplier failed
    # it; the chains cycled and the exhaustive step took a pattern whose gradient had the
    # wrong sign within its allowance (2.140e-9 against 2.142e-9): 3.3e-2 off, 4 steps.
    4246: ([[-65.20801059012375, -94.04973636144162, 27.769988233306027, 90.45930096482944],
            [-166.10706590347513, 128.62305896988366, -197.82700531791562, 74.64908030378471],
            [153.16495450485442, -7.255865448671474, 142.2192037424315, -86.41305366110429]],
           [[0.5428182814098708, -0.35105392951039993, -0.8408181171914638],
            [-0.35105392951039993, 0.2385361972308839, 0.5631200161342677],
            [-0.8408181171914638, 0.5631200161342677, 1.3424949802540758]],
           [1.0, 1.0, 1.0, 1.0],
           [-2.812028785280688, -57.940311889315495, 107.80099002096014]),
    # Case 79: tau 1e-8 outside a vertex, W_v of condition 9.9e3, a thruster out. Gradients
    # of ~1e-16 of tau, which the rationals settle; the chains still ran out, and the
    # exhaustive step's certificate filter left out the optimum: 1.6e-2 off, 2 steps.
    79: ([[-115.67883769936338, -10.713819405248001, 48.09574852734527, 39.37421755188735,
           3.2819085898237486, -26.64251992634287],
          [-108.28767314613431, 83.05236583964847, -110.64576261100858, 36.20921730905231,
           29.91177833642788, 151.4269463820825],
          [15.043917443756637, 6.908251268341428, -47.61986907379001, 29.153537919916005,
           -11.609320564489277, -107.66962380228064]],
         [[0.5471384492352935, 0.13765976770441102, -0.2517418188311457],
          [0.13765976770441102, 0.05571297593573937, -0.047463738418704056],
          [-0.2517418188311457, -0.047463738418704056, 0.1279217320494288]],
         [1.0, 0.0, 1.0, 1.0, 1.0, 1.0],
         [-4.778853028780543, -363.99797420269294, 115.84750546466132]),
}


@pytest.mark.parametrize('compiled', [True, False])
@pytest.mark.parametrize('case', sorted(TARGETED))
def test_the_exhaustive_step_outside_takes_the_least_residual_among_feasible_patterns(case,
                                                                                      compiled):
    """Two cases of r7's targeted fuzz (tau just outside an edge or vertex), one cold call.

    Both went wrong by setpoint steps on the code before: see TARGETED. Now every sign the
    rows leave unresolved is settled (FaultState._settle), and outside Phi the exhaustive
    step takes the feasible pattern of least W_v residual, then cost, whatever its signs.
    """
    B, W_v, s, tau = TARGETED[case]
    alloc = HybridAllocator(B=B, W_v=W_v, fault_bounds=s, compiled=compiled)
    s = np.array(s)
    ref = exact_box(np.array(tau), np.array(B), -s, s, s, np.array(W_v))
    r = alloc.allocate(tau)
    np.testing.assert_allclose(r.u, ref, atol=1e-9)
    assert r.setpoints.tolist() == alloc.output.quantise(ref).tolist()


@pytest.mark.parametrize('cond', [10.0, 1e3, 9.9e3])
@pytest.mark.parametrize('seed', range(3))
def test_w_v_up_to_the_refusal_limit_no_worse_than_the_reference(cond, seed):
    """W_v of condition up to the refusal limit (after the rows' scaling), tau around dPhi.

    The reference loses accuracy there too (BVLS on W_v B), so u is judged against it
    lexicographically: a W_v residual no larger (to 1e-9 of the problem's scale) and, tied,
    a cost no larger; the same setpoints unless the residual is the smaller. Points on facets,
    edges and vertices of Phi, moved in by 1e-3 and out by 0 and 2e-9 to 0.3 (relative;
    within 1e-9 outside the W_v = I rows decide: README, the near band), along a path with
    the warm start and each on its own cold.
    """
    from hybrid_allocator_ros.allocation.allocator import WV_COND_MAX
    rng = np.random.default_rng(2100 + seed)
    n = 3 + seed % 4
    B, u_min = layout(n, rng)
    lo, hi = u_min, np.ones(n)
    U = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    M = (U * cond ** -np.array([0.0, rng.uniform(0.2, 0.8), 1.0])) @ U.T
    W_v = M / np.abs(B).max(axis=1)[None, :]            # after the row scaling: M itself
    assert cond <= WV_COND_MAX
    points = boundary_points(B, lo, hi, rng, 6)
    for d in rng.normal(size=(12, 3)):
        u = np.where(d @ B > 0.0, hi, lo)               # a vertex: the support point along d
        if len(points) % 2:
            i = rng.integers(n)                         # an edge: one thruster freed
            u[i] = rng.uniform(lo[i], hi[i])
        points.append(B @ u)
    scale = np.abs(W_v).max() * (np.abs(B).sum(axis=1).max())
    warm = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
    w = weights(np.ones(n))
    for p in points:
        for d in (-1e-3, 0.0, 2e-9, 1e-8, 1e-7, 1e-6, 1e-3, 0.3):
            tau = p * (1.0 + d)
            ref = exact_box(tau, B, lo, hi, None, W_v)
            J1r, J2r = np.linalg.norm(W_v @ (B @ ref - tau)), w @ ref ** 2
            cold = HybridAllocator(B=B, u_min=u_min, W_v=W_v, warm_start=False)
            for alloc in (warm, cold):
                r = alloc.allocate(tau)
                J1, J2 = np.linalg.norm(W_v @ (B @ r.u - tau)), w @ r.u ** 2
                tol = 1e-9 * scale * max(1.0, np.abs(tau).max())
                assert J1 <= J1r + tol, (d, J1, J1r)
                if J1 >= J1r - tol:
                    assert J2 <= J2r + 1e-7, (d, J2, J2r)
                    assert r.setpoints.tolist() == alloc.output.quantise(ref).tolist(), d


def _exact_gradients(st, key, t):
    """Signed stage-1 gradients k_i b_i^T Q (B u - tau) of ``key``'s saturated thrusters.

    Rational arithmetic (fractions) on the state's own normalised columns, W_v and bounds:
    the least squares of its one or two free columns in Q = W_v^T W_v by the normal
    equations, solved exactly.
    """
    from fractions import Fraction as Fr
    cols = [[Fr(x) for x in col] for col in st._cols]
    W = [[Fr(x) for x in row] for row in st._W_rows]
    Q = [[sum(W[k][r] * W[k][c] for k in range(3)) for c in range(3)] for r in range(3)]

    def qd(x, y):
        return sum(x[r] * Q[r][c] * y[c] for r in range(3) for c in range(3))
    fixed = [(i, Fr(st.hi[i] if k > 0 else st.lo[i])) for i, k in enumerate(key) if k]
    free = [j for j, k in enumerate(key) if k == 0]
    c = [Fr(t[r]) - sum(cols[i][r] * v for i, v in fixed) for r in range(3)]
    G = [[qd(cols[a], cols[b]) for b in free] for a in free]
    h = [qd(cols[a], c) for a in free]
    if len(free) == 2:
        det = G[0][0] * G[1][1] - G[0][1] * G[1][0]
        x = [(h[0] * G[1][1] - h[1] * G[0][1]) / det, (G[0][0] * h[1] - G[1][0] * h[0]) / det]
    else:
        x = [h[0] / G[0][0]] if free else []
    res = [sum(cols[j][r] * xj for j, xj in zip(free, x)) - c[r] for r in range(3)]
    return {i: (1 if key[i] > 0 else -1) * qd(cols[i], res) for i, _ in fixed}


@pytest.mark.parametrize('seed', range(4))
def test_settled_signs_agree_with_rational_arithmetic(seed):
    """FaultState._signs against exact gradients, on patterns of one and two free thrusters.

    Random layouts and W_v of condition up to ~1e3, tau on and near dPhi (where gradients
    are of the residual's size, down to 1e-15 of tau) and outside: every gradient is judged
    by its exact sign (the floats' where they resolve it, else the rationals').
    """
    from hybrid_allocator_ros.allocation.allocator import WV_COND_MAX
    rng = np.random.default_rng(1960 + seed)
    checked = exact_calls = 0
    while checked < 300:
        n = int(rng.integers(3, 7))
        B, u_min = layout(n, rng)
        A = rng.normal(size=(3, 3))
        W_v = A @ A.T + 10.0 ** -rng.uniform(0, 3) * np.eye(3)
        try:
            alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
        except ValueError:
            continue
        assert np.linalg.cond(alloc._Wn) <= WV_COND_MAX
        st = alloc._state
        own = st._exact_gradients

        def counted(*args, own=own):
            nonlocal exact_calls
            exact_calls += 1
            return own(*args)
        st._exact_gradients = counted
        lo, hi = np.array(st.lo), np.array(st.hi)
        Bn = np.array(st.B_rows)
        for _ in range(10):
            key = tuple(int(k) for k in rng.choice([-1, 0, 1], n))
            if sum(k == 0 for k in key) > 2:
                continue
            # tau from a point of key's face of the box (its saturated thrusters at their
            # bounds) moved a little or far along a random direction: gradients of that size.
            k = np.array(key)
            u = np.where(k > 0, hi, np.where(k < 0, lo, rng.uniform(lo, hi)))
            d = 10.0 ** -rng.uniform(0, 15) * rng.normal(size=3) * np.abs(Bn).sum(axis=1)
            t = tuple((Bn @ u + d).tolist())
            exact = _exact_gradients(st, key, t)
            signs = st._signs(key, *t)
            assert set(signs) == set(exact)
            for i, g in exact.items():
                assert signs[i] == (g > 0) - (g < 0), (key, t, i, float(g))
                checked += 1
    assert 0 < exact_calls < checked / 3


def test_a_jump_of_tau_skips_the_search_around_the_warm_pattern():
    """A step command (rest, then far outside, and back) goes to solve, not around the old pattern.

    warm_step searches near the warm pattern only when tau moved less than JUMP times Phi's
    extent (a smooth command); after a jump the search would build and certify patterns in
    vain. Every call gives the full path's u; the search runs on no jump, and on the smooth
    trajectory after them it does run.
    """
    rng = np.random.default_rng(233)
    B, u_min = layout(6, rng)
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    full = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    full._state.warm_step = lambda *args: (None,) * 5
    st = alloc._state
    searched = [0]
    search = st._search

    def counted(*args):
        searched[0] += 1
        return search(*args)
    st._search = counted
    ext = np.abs(B).sum(axis=1)
    for k in range(400):
        tau = rng.uniform(-1.5, 1.5, 3) * ext if k % 2 else rng.uniform(-0.1, 0.1, 3) * ext
        np.testing.assert_allclose(alloc.allocate(tau).u, full.allocate(tau).u, atol=1e-9)
    assert searched[0] == 0
    for tau in smooth_trajectory(B, 3000, 0.01, (0.7, 0.5, 0.3)):
        np.testing.assert_allclose(alloc.allocate(tau).u, full.allocate(tau).u, atol=1e-9)
    assert searched[0] > 0


@pytest.mark.parametrize('seed', range(20))
def test_warm_start_from_a_vertex_just_outside_phi_does_not_call_a_tau_further_out_inside(seed):
    """The warm pattern certified within 1e-9 outside dPhi (W_v = I rows) has no free thruster.

    Beyond a vertex of Phi (every thruster at a bound: the support point in direction d), tau
    first just outside (the near band: certified with the W_v = I rows, a free set that spans
    nothing), then 3e-3 further out along d. That pattern still passes the W_v = I
    certificate there, but tau is clearly outside, where W_v's least squares decides: warm
    start and full path must agree, and the region is 'outside'.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    B, u_min = layout(n, rng)
    A = rng.normal(size=(3, 3))
    W_v = A @ A.T + 0.05 * np.eye(3)
    try:
        fast = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
    except ValueError:
        pytest.skip('a W_v the core refuses (its conditioning)')
    full = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
    full._state.warm_step = lambda *args: (None,) * 5
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    vertex = B @ np.where(B.T @ d > 0, 1.0, u_min)
    scale = np.abs(B).sum(axis=1).max()
    for step in (1e-11, 1e-10, 3e-3):
        tau = vertex + step * scale * d
        a, b = fast.allocate(tau), full.allocate(tau)
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
    assert a.region == b.region == 'outside'


def test_with_options_builds_no_fault_state_and_leaves_the_original():
    """A solver or output change on a copy: same answers as a fresh allocator, nothing rebuilt."""
    rng = np.random.default_rng(229)
    B, u_min = layout(5, rng)
    s = [1.0, 0.5, 1.0, 0.7, 1.0]
    alloc = HybridAllocator(B=B, u_min=u_min, fault_bounds=s)
    builds = alloc.fault_state_builds
    new = alloc.with_options(1e-6, 5, 'scaling', False, directions=[1, -1, 1, 1, -1],
                             thrust_exponent=2.0, full_scale=1000)
    fresh = HybridAllocator(B=B, u_min=u_min, fault_bounds=s, tol=1e-6, max_iterations=5,
                            mode='scaling', warm_start=False, directions=[1, -1, 1, 1, -1],
                            thrust_exponent=2.0, full_scale=1000)
    assert new.fault_state_builds == builds
    for tau in rng.uniform(-1.5, 1.5, (100, 3)) * np.abs(B).sum(axis=1):
        a, b = new.allocate(tau), fresh.allocate(tau)
        assert a.setpoints.tolist() == b.setpoints.tolist() and a.region == b.region
        np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    assert alloc.mode == 'least_squares' and alloc.output.full_scale == 100
    with pytest.raises(ValueError, match='mode'):
        alloc.with_options(1e-9, 20, 'fast', True)
    with pytest.raises(ValueError, match='max_iterations'):
        alloc.with_options(1e-9, 2.5, 'scaling', True)
    with pytest.raises(ValueError, match='reverse_ratio'):
        alloc.with_options(1e-9, 20, 'scaling', True, reverse_ratio=[0.5] * 5)


def test_with_fault_bounds_tries_a_state_without_touching_the_original():
    rng = np.random.default_rng(233)
    B, u_min = layout(4, rng)
    alloc = HybridAllocator(B=B, u_min=u_min)
    tau = (0.3 * np.abs(B).sum(axis=1)).tolist()
    before = alloc.allocate(tau).u.tolist()
    trial = alloc.with_fault_bounds([1.0, 0.0, 1.0, 1.0])
    assert trial.fault_bounds.tolist() == [1.0, 0.0, 1.0, 1.0] and trial.allocate(tau).u[1] == 0
    assert alloc.fault_bounds.tolist() == [1.0] * 4 and alloc.allocate(tau).u.tolist() == before
    assert len(alloc._states) == 1 and len(trial._states) == 2
    with pytest.raises(ValueError, match=r'\[0, 1\]'):
        alloc.with_fault_bounds([1.0, 1.5, 1.0, 1.0])
    assert alloc.fault_bounds.tolist() == [1.0] * 4


@pytest.mark.parametrize('p', [1.0, 2.0, 0.5])
def test_generated_setpoints_equal_their_plain_form(p):
    """The output stage's generated rule against codegen.setpoints_plain, over many u."""
    rng = np.random.default_rng(239)
    for asymmetric in (False, True):
        n = 5
        kwargs = {'directions': rng.choice([-1.0, 1.0], n), 'thrust_exponent': p,
                  'full_scale': int(rng.integers(1, 2000))}
        if asymmetric:
            kwargs.update(u_min=-rng.uniform(0.2, 1.0, n), u_max=rng.uniform(0.5, 1.0, n))
        else:
            kwargs['reverse_ratio'] = rng.uniform(0.3, 1.5, n)
        out = OutputStage(n, **kwargs)
        assert out.source.startswith('# step 4 output rule')
        us = rng.uniform(-1.2, 1.2, (2000, n))
        us[:50] = rng.choice([0.0, -0.0], (50, n))
        us[50:100] = rng.choice([-1.0, 1.0, 0.5, -0.5], (50, n))
        us[100:150] = rng.choice([-1.0, 1.0], (50, n)) * rng.choice([1e-300, 5e-3, 4.9999e-3,
                                                                     0.995, 1.2], (50, n))
        for u in us.tolist():
            assert out.setpoints(u) == codegen.setpoints_plain(u, *out.rule), u


@pytest.mark.parametrize('warm', [False, True])
def test_weak_thrusters_do_not_widen_a_weight_free_certificate(warm):
    """Regression: tau 1e-9 inside Phi, two thrusters at s = 0.002 (w = 999), W_v = I.

    The pattern (-1, 1, -1, 0, 0) has a stage-1 gradient of 3.7e-11 on thruster 1 (freeing it
    lowers the residual): its certificate allowed 9e-11, REL times the free pair's condition
    times sqrt(w_max / w_min) over all thrusters, squared, though the pair's closed form and
    gradient do not depend on the weights. It certified, 1.5e-3 from the optimum with a
    residual of 1.5e-5 N, labelled inside.
    """
    B = np.array([[117.99287243193743, 23.826295038527302, -170.6498110886948,
                   89.10616129599072, 3.9034181029999764],
                  [25.827060274699726, -188.1338870738793, 54.80035338254309,
                   -47.57779194646181, -57.046134964965574],
                  [59.963461452533494, -106.91419037603131, -121.23487396647228,
                   18.407949070715876, -34.21809613038064]])
    u_min = np.array([-0.6687511024344086, -0.30605096949446264, -0.7780824195634306,
                      -0.364245614473947, -0.4132897179444356])
    s = np.array([1.0, 0.002, 0.002, 1.0, 0.02])
    tau = np.array([-19.928421894681758, -50.075411184484174, -28.65460901818639])
    lo, hi = bounds(s, u_min, np.ones(5))
    assert in_phi(tau, B, lo, hi) < 1e-12
    alloc = HybridAllocator(B=B, fault_bounds=s, u_min=u_min, warm_start=warm)
    for _ in range(2):
        r = alloc.allocate(tau)
        np.testing.assert_allclose(r.u, exact_box(tau, B, lo, hi, s), rtol=0, atol=1e-9)
        assert r.region == 'fixed_point'


def test_warm_step_does_not_call_inside_a_tau_its_bound_slack_let_through():
    """Regression: tau 1e-9 (relative) outside Phi after one just outside, full W_v, s to 0.005.

    warm_step certified the previous pattern (free set {1, 2, 3}, rank 3) with the W_v = I
    rows and called tau inside ('fixed_point'): but thruster 1's x was past its bound within
    the certificate's round-off allowance (that set's condition is 7e4), clipped, so B u !=
    tau. The gauge is 1 + 1.00000008e-9 > 1 + TOL_NEAR: the full path from the same warm
    state says 'outside' (W_v rows).
    """
    B = np.array([[-191.90154681221932, 25.88079663032553, -56.57990951929369,
                   68.582587974768],
                  [51.506315036825434, 51.57835482434097, -164.22114597941635,
                   128.66708179340404],
                  [63.301807502213386, -11.174957365825868, -62.060032534797145,
                   -42.05948473395541]])
    u_min = np.array([-0.4551725193037496, -0.4293402125786828, -0.9679099225263592,
                      -0.5383062693228036])
    s = np.array([1.0, 0.02, 1.0, 0.005])
    W_v = np.array([[0.0018893503842926564, -0.0021729144880130694, 0.004163507354818882],
                    [-0.0018594873947835283, 0.002781161991806174, -0.003922974151113233],
                    [0.0013733997744514923, -0.001512176480494509, 0.006868908583892171]])
    before = [-207.28672625296005, 6.56355380633111, 45.940073026738375]
    tau = [-207.28672643951813, 6.563553812238308, 45.940073068084445]
    fast = HybridAllocator(B=B, fault_bounds=s, W_v=W_v, u_min=u_min)
    full = HybridAllocator(B=B, fault_bounds=s, W_v=W_v, u_min=u_min)
    full._state.warm_step = lambda *args: (None,) * 5
    for alloc in (fast, full):
        alloc.allocate(before)
    a, b = fast.allocate(tau), full.allocate(tau)
    assert b.region == 'outside'
    assert a.region == b.region and a.u.tolist() == b.u.tolist()


@pytest.mark.parametrize('n', [4, 6])
def test_gauge_offsets_are_the_general_formula_s_bits(n):
    """The gauge rows (facet offsets about the centre of Phi) against their definition.

    h = sum |p_k| (hi_k - lo_k) / 2 and shift = sum p_k (lo_k + hi_k) / 2 over the alive
    thrusters in order; with symmetric bounds the build skips the shift (all +0.0): the same
    bits as the general formula, and asymmetric bounds take it.
    """
    from hybrid_allocator_ros.allocation.solver import _facets
    rng = np.random.default_rng(233 + n)
    B, u_min = layout(n, rng)
    for box in (None, u_min):
        alloc = HybridAllocator(B=B, u_min=box)
        for s in (np.ones(n), rng.uniform(0.2, 1.0, n), np.r_[0.0, rng.uniform(0.2, 1.0, n - 1)]):
            alloc.set_fault_bounds(s)
            st = alloc._state
            st.gauge(0.0, 0.0, 0.0)             # built when a call first needs it
            want = []
            for nrm, pa, _, _ in _facets(st.layout, st.alive)[0]:
                h = shift = 0.0
                for p, lo, hi in zip(pa, st.lo, st.hi):
                    h += abs(p) * ((hi - lo) * 0.5)
                    shift += p * ((lo + hi) * 0.5)
                want += [*nrm, 1.0 / (h + shift), 1.0 / (h - shift)]
            assert np.array_equal(_bits(st._gauge_c[:len(want)]), _bits(want))
            # Asymmetric bounds: Phi's centre is off the origin, the offsets differ.
            assert (box is None) == all(a == b for a, b in zip(want[3::5], want[4::5]))
            # warm_step's facet rows, the same offsets, each facet +f and -f.
            fr = st._facet_rows
            for f in range(1, len(want) // 5 + 1):
                row = want[5 * f - 5:5 * f]
                assert np.array_equal(_bits(fr[f]), _bits(row[:4]))
                assert np.array_equal(_bits(fr[-f]), _bits(row[:3] + [-row[4]]))
            # Asked for one at a time before the gauge (a warm call outside Phi tests its
            # own facet): the same bits, and the gauge built after them too.
            again = solver.FaultState(st._B, st._s_all, alloc.u_min, alloc.u_max,
                                      alloc._weighting, alloc.epsilon, layout=alloc._layout)
            m = len(want) // 5
            for f in (-m, 1):
                assert np.array_equal(_bits(again._facet_rows[f]), _bits(fr[f]))
            assert len(again._facet_rows) == 4 and again._gauge_c is None
            again.gauge(0.0, 0.0, 0.0)
            assert np.array_equal(_bits(again._gauge_c), _bits(st._gauge_c))
            for f in (0, m + 1, -m - 1):
                with pytest.raises(KeyError):
                    again._facet_rows[f]


def test_a_state_replaced_before_a_call_builds_no_pseudoinverse_and_no_gauge():
    """A fault estimate: each state certifies the warm pattern, and is gone before more.

    Only what a call needs is built (``FaultState._pinv_fn``, ``_gauge_fn``): a warm call
    outside Phi its own facet's rows. A state of rank < 3 has no gauge at all (None, never built).
    """
    rng = np.random.default_rng(4862)
    B, u_min = layout(6, rng)
    alloc = HybridAllocator(B=B, u_min=u_min)
    alloc.prepare()
    tau = 1.3 * np.abs(B).sum(axis=1) * np.array([0.6, -0.3, 0.4])
    first = alloc.allocate(tau)
    assert first.region == 'outside'
    alloc.prepare()
    s = np.ones(6)
    for _ in range(5):
        s = np.clip(s - rng.uniform(0.0, 0.01, 6), 0.3, 1.0)
        alloc.set_fault_bounds(s)
        alloc.prepare()
        r = alloc.allocate(tau)
        alloc.prepare()
        st = alloc._state
        assert st._pinv_c is None and st._gauge_c is None
        assert len(st._facet_rows) == 2
        # The exact optimum all the same (the independent reference, the mode's).
        ref = exact_box(tau, B, s * u_min, s, s)
        np.testing.assert_allclose(r.u, ref, atol=1e-7)
    # Two thrusters out of three lateral ones: rank 2, no gauge to build.
    B2 = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [0.3, -0.3, 0.2, -0.2]])
    alloc2 = HybridAllocator(B=B2, fault_bounds=[1.0, 1.0, 0.0, 0.0])
    st2 = alloc2._state
    assert st2.rank == 2 and not st2.has_gauge and st2.gauge is None and st2._gauge_fn is None
    with pytest.raises(AttributeError):
        st2._facet_rows
    alloc2.allocate([0.5, 0.0, 0.1])


def _distance(a, b):
    return sum(x != y for x, y in zip(a, b))


@pytest.mark.parametrize('compiled', [True, False])
def test_leaving_phi_through_a_candidate_certified_clipped_inside(compiled):
    """Regression: warm inside, tau leaves Phi (gauge > 1 + TOL_NEAR), W_v != I.

    The warm pattern (all free, n = 3) fails; its update (thruster 0 to its upper bound)
    certifies with the W_v = I rows but with free thruster 1 past its bound within its
    round-off allowance (step_in: None). The search outside was handed that None as a
    pattern (KeyError). The call must give the reference's u and the cold call's setpoints.
    """
    rng = np.random.default_rng(0)
    B = rng.normal(size=(3, 3))
    A = rng.normal(size=(3, 3))
    W_v = A @ A.T + 0.1 * np.eye(3)
    probe = HybridAllocator(B=B, W_v=W_v, compiled=compiled)
    st = probe._state
    D = np.array(probe._row_scale)
    Bn = B * D[:, None]
    hi = np.array(st.hi)
    cand = (1, 0, 0)
    c = st.coefficients(cand, True)

    def tau_n(mu):
        return Bn @ np.array([hi[0] + 1e-4, mu, 0.1])

    def x1(mu):
        t = tau_n(mu)
        r = codegen.ROW
        return c[r] * t[0] + c[r + 1] * t[1] + c[r + 2] * t[2] + c[r + 3]

    # Where cand's free thruster 1 reaches its bound (x1 is affine in mu), then just past it.
    mu = (hi[1] - x1(0.0)) / (x1(1.0) - x1(0.0))
    for _ in range(4000):
        t = tau_n(mu).tolist()
        if st._step_in_fn(*t, max(map(abs, t)), cand, c) is None:
            break
        mu = np.nextafter(mu, np.inf)
    else:
        pytest.fail('no tau where the candidate certifies clipped')
    assert st.gauge(*t)[0] > 1.0 + 1e-9
    tau = np.array(t) / D
    fast = HybridAllocator(B=B, W_v=W_v, compiled=compiled)
    cold = HybridAllocator(B=B, W_v=W_v, warm_start=False)
    assert fast.allocate(0.999 * tau).region == 'pseudoinverse'
    assert fast._warm[1] == (0, 0, 0)
    r = fast.allocate(tau)
    assert r.region == 'outside'
    np.testing.assert_allclose(r.u, exact_box(tau, B, -np.ones(3), np.ones(3), W_v=W_v),
                               rtol=0, atol=1e-7)
    assert r.setpoints.tolist() == cold.allocate(tau).setpoints.tolist()


@pytest.mark.parametrize('compiled', [True, False])
def test_the_search_inside_takes_no_pattern_whose_free_thruster_it_clipped(compiled):
    """Regression: along a facet 3e-9 inside dPhi the search took a clipped certificate.

    Thrusters 2 and 3 are both within 5e-10 of a bound. From the warm pattern (-1, 0, 0, 0)
    the search inside certified (0, 0, -1, 0) with free thruster 3 past its bound within
    its round-off allowance, clipped: u 9.5e-10 from the optimum (residual 6e-8 N), and a
    warm start the next call's step_in refuses. The optimum's own pattern (0, 0, 0, 1) is
    exact; the reference gives it to ~3e-13.
    """
    B = np.array([[160.63376154838008, 69.69648102943032, 98.56999119570658,
                   -115.48280203011895, -71.33392871149393],
                  [87.39535863958466, -12.002388741177821, 11.370970138508016,
                   -9.60204488765075, 51.03924569181931],
                  [-42.03304644793776, -8.434456219496795, -43.19893813449907,
                   -2.9707544086938724, 77.96110743495477]])
    u_min = np.array([-0.9640841362598136, -0.5952440120292586, -0.8482628109510655,
                      -0.6962766225345124, -0.7580961294689654])
    u_max = np.array([0.8447090187461821, 0.8484601068393625, 0.7509983774714455,
                      0.785261850321612, 0.9323313276850107])
    s = np.array([0.9886321829413414, 0.028367495129907695, 1.0, 1.0, 0.0])
    before = [-327.9817867841217, -100.38442369359986, 74.44418935697598]
    tau = [-328.01691977508204, -100.37837346252769, 74.44844104471888]
    alloc = HybridAllocator(B=B, u_min=u_min, u_max=u_max, fault_bounds=s, compiled=compiled)
    alloc.allocate(before)
    r = alloc.allocate(tau)
    np.testing.assert_allclose(r.u, exact_box(tau, B, s * u_min, s * u_max, s), rtol=0,
                               atol=1e-11)
    assert r.region == 'fixed_point'


@pytest.mark.parametrize('n', [4, 6])
def test_prepare_builds_the_neighbours_ahead_and_changes_no_result(n):
    """prepare(): the patterns around the warm one built ahead, results unchanged.

    The same smooth trajectory (in and out of Phi, fault changes) with and without prepare()
    after every call and every fault change gives the same u bit for bit and the same
    regions; with it, far fewer calls build rows themselves. A call of prepare() with a warm
    start builds at most its budget, only patterns within two thrusters of the warm one (on
    either rows side), never the SVD batch; after a fault change it allocates the last tau
    again, so that the next call starts warm.
    """
    rng = np.random.default_rng(241 + n)
    B, u_min = layout(n, rng)
    taus = smooth_trajectory(B, 3000, 0.02, (0.31, 0.23, 0.17))
    faults = [np.ones(n), rng.uniform(0.3, 1.0, n), np.r_[0.0, rng.uniform(0.3, 1.0, n - 1)]]
    runs = {}
    for ahead in (False, True):
        alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
        out, in_call = [], 0
        for j, tau in enumerate(taus):
            if j % 1000 == 0:
                alloc.set_fault_bounds(faults[j // 1000])
                assert alloc._warm is None
                if ahead:
                    alloc.prepare()
                    assert alloc._warm is not None      # the next call starts warm
            st = alloc._state
            before = st.rows_built()
            r = alloc.allocate(tau)
            in_call += st.rows_built() > before
            out.append((r.u.tolist(), r.region))
            if ahead:
                warm = alloc._warm
                had = {(True, k) for k in st._patterns_in} | \
                    {(False, k) for k in st._patterns_out}
                built = alloc.prepare(max_patterns=3)
                new = ({(True, k) for k in st._patterns_in} |
                       {(False, k) for k in st._patterns_out}) - had
                assert built == len(new) <= 3
                assert all(_distance(key, warm[1]) <= 2 for _, key in new)
                assert not st._batch
        runs[ahead] = out, in_call
    assert runs[True][0] == runs[False][0]
    assert runs[True][1] < runs[False][1] / 4, (runs[True][1], runs[False][1])


def _log_hints(monkeypatch):
    """Return the list FaultState._hinted appends to: True for a hint taken, else False."""
    tried = []
    hinted = solver.FaultState._hinted

    def logged(self, *args):
        got = hinted(self, *args)
        tried.append(got is not None)
        return got
    monkeypatch.setattr(solver.FaultState, '_hinted', logged)
    return tried


@pytest.mark.parametrize('n', [4, 5, 6])
def test_prepare_certifies_the_next_pattern_ahead_and_changes_no_result(n, monkeypatch):
    """prepare()'s hint: the next call's pattern, certified ahead, taken once the warm fails.

    The smooth trajectory of the test above (W_v other than I, fault changes): with prepare()
    after every call, most calls that change pattern are certified by the hint (speculate's
    pattern, tau's motion extrapolated once), and every result is the one without prepare(),
    bit for bit. speculate builds no rows: prepare() returns what it built, within budget.
    """
    rng = np.random.default_rng(241 + n)
    B, u_min = layout(n, rng)
    taus = smooth_trajectory(B, 3000, 0.02, (0.31, 0.23, 0.17))
    faults = [np.ones(n), rng.uniform(0.3, 1.0, n), np.r_[0.0, rng.uniform(0.3, 1.0, n - 1)]]
    taken = _log_hints(monkeypatch)
    runs = {}
    for ahead in (False, True):
        alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
        out, changes, by_hint = [], 0, 0
        for j, tau in enumerate(taus):
            if j % 1000 == 0:
                alloc.set_fault_bounds(faults[j // 1000])
                assert alloc._hint is None
            before, n_taken = alloc._warm, len(taken)
            r = alloc.allocate(tau)
            out.append((r.u.tolist(), r.region))
            if before is not None and alloc._warm[1] != before[1]:
                changes += 1
                by_hint += len(taken) > n_taken and taken[-1]
            if ahead:
                st = alloc._state
                rows = st.rows_built()
                assert alloc.prepare(max_patterns=3) == st.rows_built() - rows <= 3
        runs[ahead] = out
        if not ahead:
            assert not taken                    # no prepare(), no hint
        else:
            assert by_hint >= 0.8 * changes > 20, (by_hint, changes)
    assert runs[True] == runs[False]


def test_a_hint_that_does_not_hold_or_is_stale_changes_nothing(monkeypatch):
    """A hint is only an order of trying: one whose certificate fails leaves the call as it was.

    At a call where the warm pattern fails, a hint set by hand to a pattern that does not
    certify there (inside: every thruster saturated; outside: with a facet that does not
    prove tau outside) is tried, refused, and the call gives what it gives with no hint; the
    right pattern's hint left from another warm start is not tried at all.
    """
    rng = np.random.default_rng(77)
    B, u_min = layout(5, rng)
    taus = smooth_trajectory(B, 600, 0.02, (0.31, 0.23, 0.17))
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    alloc.allocate(taus[0])
    for k in range(1, len(taus)):
        warm = alloc._warm
        expect = alloc.allocate(taus[k])
        if alloc._warm[1] != warm[1]:
            break
    assert k < 500
    st, right = alloc._state, alloc._warm
    tried = _log_hints(monkeypatch)
    t0, t1, t2 = (taus[k] * np.array(alloc._row_scale)).tolist()
    g, f = st._gauge_fn(t0, t1, t2, st._gauge_c)
    sat = (1,) * len(st.alive)
    wrong = [(sat, True, st.coefficients(sat, True), None),
             (sat, False, st.coefficients(sat, False), -f if g > 1.0 else f)]
    stale = (right[1], not right[2], right[4] or st.coefficients(right[1], not right[2]),
             right[3])
    for hint, owner in [(wrong[0], warm), (wrong[1], warm), (stale, right)]:
        alloc._warm, alloc._hint = warm, (owner, hint)
        got = alloc.allocate(taus[k])
        assert got.u.tolist() == expect.u.tolist() and got.region == expect.region
    assert tried == [False, False]


def test_search_steps_a_built_candidate_before_one_whose_rows_it_would_build():
    """_search: a candidate with no rows yet waits until the built ones listed are spent.

    From (1, 1, 0, 0), whose update frees both, the candidates are (0, 1, 0, 0), (1, 0, 0, 0)
    and the update (0, 0, 0, 0). Only the latter two have rows; tau is in Phi_p, so the
    all-free pattern is the optimum: (1, 0, 0, 0) is stepped, then (0, 0, 0, 0) certifies,
    and (0, 1, 0, 0) is neither built nor stepped.
    """
    rng = np.random.default_rng(1900)
    B, u_min = layout(4, rng)
    alloc = HybridAllocator(B=B, u_min=u_min)
    st = alloc._state
    t0, t1, t2 = (0.05 * np.abs(B).sum(axis=1) * np.array(alloc._row_scale)).tolist()
    tn = max(abs(t0), abs(t1), abs(t2))
    # The all-free pattern's rows come with the pseudoinverse's, built when first needed.
    assert (0, 0, 0, 0) not in st._patterns_in
    st.pseudoinverse(t0, t1, t2, tn)
    st.coefficients((1, 0, 0, 0), True)
    assert (0, 1, 0, 0) not in st._patterns_in and (0, 0, 0, 0) in st._patterns_in
    stepped = []
    step_in = st._step_in_fn

    def logged(*args):
        stepped.append(args[4])
        return step_in(*args)
    st._step_in_fn = logged
    g, f = st._gauge_fn(t0, t1, t2, st._gauge_c)
    got = st._search(t0, t1, t2, tn, {(1, 1, 0, 0): (0, 0, 0, 0)}, None, True, g, f)
    assert stepped == [(1, 0, 0, 0), (0, 0, 0, 0)] and got[1] == (0, 0, 0, 0)
    assert (0, 1, 0, 0) not in st._patterns_in
    np.testing.assert_allclose(st.expand(got[0]), pinv_w(B, np.ones(4)) @ (
        np.array([t0, t1, t2]) / np.array(alloc._row_scale)), atol=1e-12)


@pytest.mark.parametrize('seed', range(4))
def test_prepare_builds_first_the_pattern_tau_s_motion_leads_to(seed):
    """prepare() extrapolates tau's motion: the thruster about to saturate is built first.

    tau moves along a line from rest; the pseudoinverse saturates the last thruster (the
    columns reordered so) at the fifth call after it. With one pattern built per prepare(),
    the plain order (thruster by thruster) has not reached it by then and the call builds its
    rows; with the motion extrapolated (``FaultState._predict``) it was built at the first
    prepare() that knew the motion. Both give the same u, the exact reference's.
    """
    rng = np.random.default_rng(1800 + seed)
    B, u_min = layout(6, rng)
    while True:
        # Along alpha d, thruster i reaches its bound at alpha_i; the first to do so (well
        # before the second) goes last.
        d = rng.normal(size=3)
        x = pinv_w(B, np.ones(6)) @ d
        alpha = np.where(x > 0, 1.0, -u_min) / np.abs(x)
        if np.sort(alpha)[1] > 1.2 * alpha.min():
            break
    order = np.argsort(alpha)
    order = np.r_[order[1:], order[0]]
    B, u_min, a_star = B[:, order], u_min[order], alpha.min()
    # Four steps to 0.95 of the way, the fifth just past it (the others stay free).
    taus = [k * 0.95 / 4 * a_star * d for k in range(5)] + [1.002 * a_star * d]
    built = {}
    for plain in (False, True):
        alloc = HybridAllocator(B=B, u_min=u_min)
        st = alloc._state
        if plain:
            st._predict = lambda *args: solver._MISSING
        calls = []
        for tau in taus:
            before = st.rows_built()
            r = alloc.allocate(tau)
            calls.append(st.rows_built() - before)
            alloc.prepare(max_patterns=1)
        assert r.region == 'fixed_point' and alloc._warm[1] == (0,) * 5 + (1 if x[order[-1]] > 0
                                                                           else -1,)
        np.testing.assert_allclose(r.u, exact_box(taus[-1], B, u_min, np.ones(6)), atol=1e-9)
        built[plain] = calls
    assert built[True][5] == 1 and built[False][5] == 0, built


@pytest.mark.parametrize('W_v', [None, [1.0, 0.3, 2.0]])
def test_prepare_of_a_fresh_allocator_starts_at_rest_and_completes(W_v):
    """A fresh allocator's prepare() allocates tau = 0, then builds around its pattern.

    Called until it returns 0, it has built every pattern within two thrusters of the
    all-free one that the scalar closed forms solve, on each rows side (one with W_v = I),
    and nothing else; reset() forgets the warm start and the tau to start from.
    """
    from hybrid_allocator_ros.allocation.solver import _around
    n = 4
    rng = np.random.default_rng(251)
    B, u_min = layout(n, rng)
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
    st = alloc._state
    before = st.rows_built()
    total = alloc.prepare(max_patterns=2)
    assert alloc._warm is not None and alloc._warm[1] == st.free_key
    while True:
        built = alloc.prepare(max_patterns=2)
        assert built <= 2
        if built == 0:
            break
        total += built
    both = not st._identity_W
    want = {(side or not both, k) for k, side in _around(st.free_key, True, both)
            if st.python_rows(k, side) is not None} | {(True, st.free_key)}
    have = {(True, k) for k in st._patterns_in} | {(not both, k) for k in st._patterns_out}
    assert have == want and total == st.rows_built() - before
    alloc.reset()
    assert alloc._warm is None and alloc.prepare() == 0


@pytest.mark.parametrize('seed', range(8))
def test_a_free_sets_maps_by_the_scalar_closed_form_are_the_batchs_bits(seed):
    """FaultState._scalar_set (a set first met before build_sets) gives batch_sets' own bits.

    Every free set, both rows sides, random layouts n = 3..6 in physical units, weak and dead
    thrusters, W_v I or full: the same flat row (bit for bit, signs of zero included) and
    round-off factor, and None exactly where the batch does not serve the set (its SVD's).
    """
    from hybrid_allocator_ros.allocation.solver import FaultState
    rng = np.random.default_rng(5200 + seed)
    B, u_min, s, W_v = random_state(rng, 3 + seed % 4, seed, 0.5, 0.05)
    try:
        alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
        st = FaultState(alloc._Bn, s, alloc.u_min, alloc.u_max, alloc._weighting, alloc.epsilon,
                        layout=alloc._layout)
    except ValueError:
        pytest.skip('a state the core refuses (its conditioning)')
    assert not st.sets_built
    na = len(st.alive)
    sides = {True, st._identity_W}
    lazy = {(side, f): st._scalar_set(side, f) for side in sides for f in range(1 << na)}
    assert st.build_sets() and st.sets_built and not st.build_sets()
    served = 0
    for (side, f), got in lazy.items():
        flat, ok, rel = st._sets[side]
        if not ok[f]:
            assert got is None, (side, f)
            continue
        served += 1
        assert _bits(got[0]).tolist() == _bits(flat[f].tolist()).tolist(), (side, f)
        assert got[1] == float(rel[f])
    assert served >= 2 ** na - 2 * na


def test_a_fault_estimate_never_computes_every_set_a_fault_that_stays_does():
    """A new state every cycle is allocated from the sets its calls meet; one that stays gets all.

    Cycles of set_fault_bounds, prepare, allocate, prepare (the node's, a fault estimate at the
    wrench rate): after the first state (taken to stay) no state computes every free set's
    maps. Held for SETS_AFTER prepare() calls a state computes them, and the next state is
    computed whole at once. Every answer equals a fresh allocator's in that state.
    """
    from hybrid_allocator_ros.allocation.allocator import SETS_AFTER
    rng = np.random.default_rng(257)
    B, u_min = layout(6, rng)
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    taus = smooth_trajectory(B, 200, 0.02, (0.7, 0.5, 0.3))
    lazy = []
    for k, tau in enumerate(taus):
        s = rng.uniform(0.3, 1.0, 6)
        alloc.set_fault_bounds(s)
        lazy.append(not alloc._state.sets_built)
        alloc.prepare()
        got = alloc.allocate(tau)
        alloc.prepare()
        want = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0], fault_bounds=s,
                               warm_start=False).allocate(tau)
        np.testing.assert_allclose(got.u, want.u, atol=1e-9)
        assert got.setpoints.tolist() == want.setpoints.tolist()
    assert not lazy[0] and all(lazy[1:])
    st = alloc._state
    for _ in range(SETS_AFTER - 2):
        alloc.prepare()
    assert st.sets_built
    alloc.set_fault_bounds(rng.uniform(0.3, 1.0, 6))
    assert alloc._state.sets_built
    # Never prepared: nothing computes a state's sets ahead, so each is computed whole at once.
    plain = HybridAllocator(B=B, u_min=u_min)
    for tau in taus[:20]:
        plain.set_fault_bounds(rng.uniform(0.3, 1.0, 6))
        assert plain._state.sets_built
        plain.allocate(tau)


def test_prepare_allocates_no_tau_but_the_last_one():
    """prepare() with no warm start allocates the tau before a fault change, never an older one.

    In truncation mode a call outside Phi leaves no warm start. prepare() then has no tau to
    carry (no fault change since a warm start): fails if the construction's tau = 0 (or a tau
    carried earlier) is allocated instead, a full solve of a tau the vehicle left long ago.
    """
    rng = np.random.default_rng(263)
    B, u_min = layout(4, rng)
    inside, outside = B @ (-0.3 * u_min), 3.0 * np.abs(B).sum(axis=1)
    s = [1.0, 0.5, 1.0, 1.0]
    alloc = HybridAllocator(B=B, u_min=u_min, mode='truncation')
    alloc.allocate(inside)
    alloc.prepare()
    assert alloc.allocate(outside).region == 'outside' and alloc._warm is None
    assert alloc.prepare() == 0 and alloc._warm is None
    # A fault change carries the last warm start's tau: allocated again, in the new state.
    alloc.allocate(inside)
    alloc.set_fault_bounds(s)
    assert alloc._warm is None
    alloc.prepare()
    assert alloc._warm is not None
    np.testing.assert_array_equal(alloc._warm[0],
                                  HybridAllocator(B=B, u_min=u_min, fault_bounds=s,
                                                  mode='truncation').allocate(inside).u)


@pytest.mark.parametrize('n', [4, 6])
def test_prepare_after_a_fault_change_certifies_the_last_pattern_in_the_new_state(n, monkeypatch):
    """A fault estimate's small change of s_i: prepare() re-warms with the last call's pattern.

    The tau of the last call is allocated again in the new state starting from its pattern (the
    same thrusters alive), which mostly still holds: one certificate, no full solve. Where it
    fails (a large change) the full path at once, no search around it; a thruster lost or
    back: the full path. Every warm start prepare() leaves, and every next call, is a fresh
    allocator's answer in that state. Fails if prepare() solves from scratch after every
    change (no pattern carried), or searches around a carried pattern that failed.
    """
    from hybrid_allocator_ros.allocation.geometry import DEAD_BOUND
    from hybrid_allocator_ros.allocation.solver import FaultState
    rng = np.random.default_rng(269 + n)
    B, u_min = layout(n, rng)
    W_v = [1.0, 0.3, 2.0]
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v)
    calls = {'solve': 0, '_search': 0}
    for name in calls:
        def counted(self, *args, _name=name, _f=getattr(FaultState, name)):
            calls[_name] += 1
            return _f(self, *args)
        monkeypatch.setattr(FaultState, name, counted)
    taus = smooth_trajectory(B, 240, 0.02, (0.7, 0.5, 0.3))
    s = np.full(n, 0.8)
    kinds = {'drift': [0, 0], 'jump': [0, 0], 'lost': [0, 0]}
    for k, tau in enumerate(taus):
        kind = 'lost' if k % 40 == 39 else 'jump' if k % 10 == 9 else 'drift'
        if kind == 'lost':
            s = np.full(n, 0.8)
            s[k % n] = 0.0 if s.min() > 0 else 0.8
        elif kind == 'jump':
            s = rng.uniform(0.3, 1.0, n)
        else:
            s = np.clip(np.where(s > 0, s + rng.normal(0.0, 0.005, n), 0.0), 0.0, 1.0)
        alloc.set_fault_bounds(s)
        calls['solve'] = calls['_search'] = 0
        alloc.prepare()
        kinds[kind][0] += 1
        kinds[kind][1] += calls['solve'] == 0
        if kind != 'drift' and calls['solve']:
            assert calls['_search'] == 0, (k, kind)
        if kind == 'lost':
            assert calls['solve'] == 1, k
        fresh = HybridAllocator(B=B, u_min=u_min, W_v=W_v, fault_bounds=s, warm_start=False)
        want = fresh.allocate(taus[k - 1] if k else np.zeros(3))
        np.testing.assert_allclose(alloc._warm[0], want.u[s > DEAD_BOUND], atol=1e-9)
        got = alloc.allocate(tau)
        want = fresh.allocate(tau)
        np.testing.assert_allclose(got.u, want.u, atol=1e-9)
        assert got.setpoints.tolist() == want.setpoints.tolist()
        alloc.prepare()
    # Nearly every small change keeps the pattern (solve never called).
    assert kinds['drift'][1] >= 0.9 * kinds['drift'][0], kinds


@pytest.mark.parametrize('mode', MODES)
def test_a_carried_pattern_that_fails_hands_solve_a_usable_warm_start(mode, monkeypatch):
    """The pattern carried into a new state brings its u: solve's eq. 16 iteration starts there.

    With no active-set steps (PDAS_STEPS = 0) every solve goes on to the fixed-point
    iteration, from the warm start's u where there is one (the approximate modes pass it
    whatever the side). Fails if the carried warm start has no u (TypeError in prepare()).
    Every answer is a fresh allocator's in its state.
    """
    from hybrid_allocator_ros.allocation.solver import FaultState
    monkeypatch.setattr(FaultState, 'PDAS_STEPS', 0)
    rng = np.random.default_rng(271)
    B, u_min = layout(5, rng)
    W_v = [1.0, 0.3, 2.0]
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=W_v, mode=mode)
    ext = np.abs(B).sum(axis=1)
    for _ in range(30):
        s = rng.uniform(0.3, 1.0, 5)
        alloc.set_fault_bounds(s)
        alloc.prepare()
        tau = rng.uniform(-1.5, 1.5, 3) * ext
        got = alloc.allocate(tau)
        alloc.prepare()
        want = HybridAllocator(B=B, u_min=u_min, W_v=W_v, mode=mode, fault_bounds=s,
                               warm_start=False).allocate(tau)
        np.testing.assert_allclose(got.u, want.u, atol=1e-9)
        assert got.setpoints.tolist() == want.setpoints.tolist()


def test_prepare_with_no_budget_builds_nothing():
    """prepare(max_patterns=0) builds no rows (at most its budget), and leaves the rest to later.

    Fails if the budget is tested only after a pattern was built: then 0 is never reached and
    the whole neighbourhood (145 patterns for n = 6) is built in the one call.
    """
    rng = np.random.default_rng(257)
    B, u_min = layout(6, rng)
    alloc = HybridAllocator(B=B, u_min=u_min, W_v=[1.0, 0.3, 2.0])
    alloc.allocate(0.3 * np.abs(B).sum(axis=1))
    st = alloc._state
    before = st.rows_built()
    assert alloc.prepare(max_patterns=0) == 0 and alloc.prepare(max_patterns=-1) == 0
    assert st.rows_built() == before
    assert alloc.prepare(max_patterns=1) == 1 and st.rows_built() == before + 1


@pytest.mark.parametrize('n', [3, 4, 6])
def test_around_lists_each_pattern_within_two_moves_once_nearest_first(n):
    """_around: (both sides) the key on the other; one-thruster moves, own side first; two.

    A move is what the step rule does to a thruster: saturated to free, free to either
    bound; never from one bound to the other (no smooth command goes there without free).
    """
    from hybrid_allocator_ros.allocation.solver import _around
    key = tuple(itertools.islice(itertools.cycle((1, 0, -1)), n))
    ways = [2 if k == 0 else 1 for k in key]
    for both in (False, True):
        got = list(_around(key, True, both))
        assert len(got) == len(set(got))
        dist = [(_distance(k, key), side) for k, side in got]
        want = ([(0, False)] if both else []) + [(1, True)] * sum(ways)
        if both:
            want += [(1, False)] * sum(ways)
        pairs = sum(a * b for a, b in itertools.combinations(ways, 2))
        want += [(2, True)] * pairs + ([(2, False)] * pairs if both else [])
        assert dist == want
        assert {k for k, side in got if side} == {
            k for k in itertools.product((-1, 0, 1), repeat=n) if 1 <= _distance(k, key) <= 2
            and all(a * b != -1 for a, b in zip(k, key))}
        # A predicted update of two thrusters: its single changes, then itself, each side.
        ahead = (0, 1) + key[2:]
        lead = [(0,) + key[1:], key[:1] + (1,) + key[2:], ahead]
        sides = (True, False) if both else (True,)
        first = [(k, side) for k in lead for side in sides]
        got_ahead = list(_around(key, True, both, ahead))
        assert got_ahead[:len(first)] == first and got_ahead[len(first):] == got


@pytest.mark.parametrize('W_v', [None, [1.0, 10.0, 1.0]])
@pytest.mark.parametrize('mode', MODES)
def test_rank_deficient_fault_state_takes_w_v_and_the_units(W_v, mode):
    """Regression: B short of rank (a thruster out of three), tau off range(B), u unclipped.

    The columns left, (100, 100, 0) N and (0, 0, 10) N m, span a plane; tau = (100, 0, 0)
    is off it. The dead thruster's 1000 sets row 2's scale. Least squares in tau's units
    (W_v = I): min (100 u - 100)^2 + (100 u)^2, u_0 = 1/2; with W_v = diag(1, 10, 1):
    min (100 u - 100)^2 + 100 (100 u)^2, u_0 = 1/101. The all-free solution took the W_v = I
    rows of the normalised B (rows scaled to 1), whatever W_v: u_0 = 100/101 in both.
    """
    B = np.array([[100.0, 0.0, 0.0], [100.0, 1000.0, 0.0], [0.0, 0.0, 10.0]])
    s = [1.0, 0.0, 1.0]
    tau = [100.0, 0.0, 0.0]
    want = [0.5 if W_v is None else 1.0 / 101.0, 0.0, 0.0]
    for warm in (False, True):
        alloc = HybridAllocator(B=B, fault_bounds=s, W_v=W_v, mode=mode, warm_start=warm)
        assert alloc.rank == 2
        for _ in range(2):
            r = alloc.allocate(tau)
            np.testing.assert_allclose(r.u, want, rtol=0, atol=1e-12)
            ref = exact_box(tau, B, -np.array(s), np.array(s), s,
                            np.eye(3) if W_v is None else np.diag(W_v))
            np.testing.assert_allclose(r.u, ref, rtol=0, atol=1e-9)
            assert r.region == 'outside'


# r7-review fuzz, seed 147: thrusters 0 and 1 parallel (column 1 = 1.84 column 0), asymmetric
# bounds, a diagonal W_v; tau outside Phi, along a smooth path (two calls, the warm start).
PARALLEL_B = [[-17.52151073043387, -32.2634778930104, -135.76388826456548, -29.742293407384185],
              [-10.081903662991891, -18.564453770839023, -135.72653121241302,
               -0.8597494781772324],
              [-10.641193178725542, -19.59430931265156, 31.501855159188377, -5.112229699617682]]
PARALLEL_BOX = ([-0.33400267516163434, -0.9430007018359827, -0.7797489427488531,
                 -0.5551614745599646],
                [0.9361347023234197, 0.6414259922390335, 0.7603373385682612, 0.710473344577115])
PARALLEL_W_V = [6.742351374107079, 9.404304457748717, 0.27273587746459294]


@pytest.mark.parametrize('compiled', [True, False])
def test_a_saturated_thruster_parallel_to_a_free_one_is_settled_by_its_multiplier(compiled):
    """Outside Phi, thruster 0 at its bound, thruster 1 (parallel to it) free: stage 2 decides.

    The problem's stage-1 gradient of thruster 0 is exactly zero there (its column lies in the
    free set's span: Layout counts the pair as rank 1), so which of the two carries the shared
    direction is the cost's choice (the stage-2 multiplier). The normalised columns are
    parallel only to round-off, and rational arithmetic on them (FaultState._exact_gradients)
    gave that zero a sign (-2.4e-18: keep), which certified the dearer split: u 9.8e-2 off,
    at the same residual (main at a092ebb; 2093c0c was exact).
    """
    lo, hi = (np.array(x) for x in PARALLEL_BOX)
    alloc = HybridAllocator(B=PARALLEL_B, W_v=PARALLEL_W_V, u_min=lo, u_max=hi,
                            compiled=compiled)
    alloc.allocate([2.2828744742241334, 122.7734313716446, -13.924982561182938])
    tau = np.array([5.941027887000871, 123.6094942825984, -14.726350568176752])
    r = alloc.allocate(tau)
    ref = exact_box(tau, np.array(PARALLEL_B), lo, hi, None, np.diag(PARALLEL_W_V))
    assert r.region == 'outside'
    np.testing.assert_allclose(r.u, ref, atol=1e-9)


def test_signs_of_thrusters_dependent_on_the_free_set_are_zero():
    """A saturated column in the free columns' span has a stage-1 gradient of exactly zero.

    Whatever the pattern (one, two or three free thrusters, the pair 0, 1 parallel), and
    tau: the residual of the free set's least squares is W_v-orthogonal to its span.
    """
    lo, hi = (np.array(x) for x in PARALLEL_BOX)
    alloc = HybridAllocator(B=PARALLEL_B, W_v=PARALLEL_W_V, u_min=lo, u_max=hi)
    st = alloc._state
    rng = np.random.default_rng(5)
    checked = 0
    for key in itertools.product((0, 1, -1), repeat=4):
        free = [j for j, k in enumerate(key) if k == 0]
        Bf = np.array(PARALLEL_B)[:, free]
        for i in (j for j, k in enumerate(key) if k):
            col = np.array(PARALLEL_B)[:, i]
            dependent = len(free) and np.linalg.matrix_rank(
                np.column_stack([Bf, col]), tol=1e-9 * np.abs(col).max()) == \
                np.linalg.matrix_rank(Bf, tol=1e-9 * np.abs(col).max())
            if not dependent:
                continue
            for t in rng.normal(size=(3, 3)):
                assert st._signs(key, *t)[i] == 0, (key, i)
                checked += 1
    assert checked > 50


# r7-review exhaustive fuzz, seed 58: a thruster out, W_v of condition ~1e3 (rows scaled), tau
# 1.7e-9 outside Phi by the gauge at a vertex; the free set (0, 2, 3) of condition ~1.7e4.
CLIP_B = [[23.826295038527302, -170.6498110886948, 89.10616129599072, 3.9034181029999764,
           106.77857867443153],
          [-188.1338870738793, 54.80035338254309, -47.57779194646181, -57.046134964965574,
           42.218013873334186],
          [-106.91419037603131, -121.23487396647228, 18.407949070715876, -34.21809613038064,
           -30.138195816597143]]
CLIP_BOX = ([-0.30605096949446264, -0.7780824195634306, -0.364245614473947, -0.4132897179444356,
             -0.8903474255480175],
            [0.7315625801445154, 0.5181999025193814, 0.6956974952445772, 0.6830793414020591,
             0.5687600985223626])
CLIP_W_V = [[0.0004003695470644022, 0.00014957444942933435, 0.0013047271255308118],
            [0.00016489923076123627, 0.0014705051036724213, 0.0029708609949464435],
            [0.0009269182755916019, 0.001914444887607104, 0.006506385604090668]]


@pytest.mark.parametrize('compiled', [True, False])
def test_the_exhaustive_step_outside_judges_a_pattern_by_the_u_it_returns(monkeypatch,
                                                                          compiled):
    """The exhaustive step (no seeds, no iteration): a pattern's residual is its clipped u's.

    Pattern (0, 0, 0, -1) (free set of rank 3: residual 0) has thruster 0's closed form 1.5e-6
    past its bound, within its allowance (2.3e-6), so it counts as feasible; its u is clipped
    there, and misses tau by 1.8e-6 (in W_v's terms) where the optimum's, (1, 0, 1, 0), misses
    it by 2.6e-10. Judged by the unclipped closed form's residual (0) it won: u 4.9e-6 off.
    """
    monkeypatch.setattr(solver.FaultState, 'PDAS_STEPS', 0)
    s = np.array([1.0, 0.0, 1.0, 1.0, 1.0])
    u_min, u_max = (np.array(x) for x in CLIP_BOX)
    alloc = HybridAllocator(B=CLIP_B, W_v=CLIP_W_V, fault_bounds=s, u_min=u_min, u_max=u_max,
                            max_iterations=0, warm_start=False, compiled=compiled)
    tau = np.array([-12.98232905749465, -247.28719893216035, -61.948266479184426])
    r = alloc.allocate(tau)
    assert r.region == 'outside' and r.iterations == 0
    ref = exact_box(tau, np.array(CLIP_B), s * u_min, s * u_max, s, np.array(CLIP_W_V))
    np.testing.assert_allclose(r.u, ref, atol=1e-9)
