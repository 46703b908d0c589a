"""prepare()'s hint (FaultState.speculate): cases a review of it found (session 10).

1. prepare() raised in every fault state of rank < 3 (two or more thrusters out): speculate
   ran warm_step, which needs the gauge's facets, its rules and rows that such a state never
   builds. prepare() now speculates only where allocate() takes the warm step.
2. A hint changed a result's region at the boundary of Phi_p, where the pseudoinverse's u lies
   past a bound by round-off (step_in's clipped case): the hint is not tried there.
3. With a hint u can differ from the call without it by round-off of the certificates (fuzz
   seed 8799: 6.6e-11 of the span, the hinted u the nearer to the reference; now the same u,
   the warm u there being clipped).
"""

import itertools

from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.allocation import solver
from hybrid_allocator_ros.allocation.allocator import MODES
import numpy as np
import pytest


def _smooth(B, calls=300):
    k = np.arange(calls) * 0.03
    return 1.3 * np.abs(B).sum(axis=1) * np.stack(
        [np.sin(0.7 * k), np.sin(0.5 * k + 1.0), np.sin(0.3 * k + 2.0)], axis=1)


@pytest.mark.parametrize('mode', MODES)
@pytest.mark.parametrize('n', [3, 4, 5, 6])
def test_prepare_raises_nothing_in_a_rank_deficient_fault_state(n, mode):
    """Two or more thrusters out (B loses rank): a supported fault state, prepare() as always.

    On 8566453 e.g. the paper layout with thrusters 3 and 4 out: AttributeError: 'FaultState'
    object has no attribute '_facet_rows' (speculate -> warm_step, outside branch).
    """
    rng = np.random.default_rng(5 + n)
    B = rng.normal(size=(3, n))
    raised = []
    for out in itertools.combinations(range(n), n - 2):
        s = np.ones(n)
        s[list(out)] = 0.0
        alloc = HybridAllocator(B=B, fault_bounds=s, mode=mode)
        assert alloc.rank < 3
        for tau in _smooth(B):
            alloc.allocate(tau)
            try:
                alloc.prepare()
            except Exception as e:      # noqa: B902 - any exception is the finding
                raised.append((out, repr(e)))
                break
    assert not raised, raised


def test_prepare_raises_nothing_with_two_of_the_paper_thrusters_out():
    """The smallest case: default layout, s = (1, 1, 0, 0), two calls outside range(B)."""
    alloc = HybridAllocator(fault_bounds=[1.0, 1.0, 0.0, 0.0])
    for _ in range(16):
        alloc.prepare()                 # the state stays: its sets are built
    for tau in ([0.30, 0.20, 0.10], [0.35, 0.21, 0.14]):
        alloc.allocate(tau)
        alloc.prepare()


# A 5-thruster layout (asymmetric bounds, one partial fault): along ts the pseudoinverse's u_0
# reaches lo_0 at ts exactly; 6e-16 of ts further it is past lo_0 within its round-off.
B5 = [[0.9079779107107238, -0.6922591838680748, -1.6979398304606041, 0.030887319354812974,
       -1.7622009972405384],
      [-0.3199296129548269, 0.6081170867893684, -1.4200694881000024, 0.03229538393163682,
       1.2400181153090652],
      [0.36151247402096365, 0.5223217007496789, 0.906740413816745, 1.73296307213118,
       0.1514230817231868]]
LO5 = [-0.35286332489276834, -0.3065732587348276, -0.5049270809736746, -0.580521337433095,
       -0.9793145847239548]
HI5 = [0.34998601793743794, 0.846913685659811, 0.6327974675114101, 0.3909114673411942,
       0.556256216069461]
S5 = [1.0, 1.0, 1.0, 1.0, 0.3194711343380885]
TS5 = np.array([-0.5925284434729907, 0.5226195151639713, -0.5244855306605135])


def _at_the_pinv_boundary(hint, compiled):
    speculate = solver.FaultState.speculate
    if not hint:
        solver.FaultState.speculate = lambda self, warm, last: None
    try:
        alloc = HybridAllocator(B=B5, u_min=LO5, u_max=HI5, fault_bounds=S5, compiled=compiled)
        for _ in range(16):
            alloc.prepare()
        # tau's motion 0.96 ts -> 0.99 ts extrapolates to 1.02 ts: the hint is the pattern
        # with thruster 0 at lo_0; the call lands at ts (1 + 6e-16).
        for k, tau in enumerate([TS5 * 0.96, TS5 * 0.99, TS5 * (1 + 6e-16)]):
            r = alloc.allocate(tau)
            for _ in range(24 if k == 0 else 1 if k == 1 else 0):
                alloc.prepare()         # k = 0: the neighbours' rows; k = 1: the hint
        return r
    finally:
        solver.FaultState.speculate = speculate


@pytest.mark.parametrize('compiled', [False, True])
def test_a_hint_changes_no_region_at_the_boundary_of_phi_p(compiled):
    """'A hint is only an order of trying': the call gives what it gives without it.

    On 8566453: 'fixed_point' with the hint, 'pseudoinverse' without it (u within ~1e-16).
    """
    with_hint = _at_the_pinv_boundary(True, compiled)
    without = _at_the_pinv_boundary(False, compiled)
    span = np.array(S5) * (np.array(HI5) - np.array(LO5))
    assert np.max(np.abs(with_hint.u - without.u) / span) < 1e-12
    assert with_hint.region == without.region, (with_hint.region, without.region)


def _fuzz_ahead(seed, hint, compiled):
    """fuzz_exactness's 'ahead' start, the hint speculated 3e-7 of |tau| away from tau."""
    from fuzz_exactness import draw
    from hybrid_allocator_ros.allocation.allocator import SETS_AFTER
    c = draw(seed)
    rng = np.random.default_rng(10 ** 6 + seed)
    tau, before = c['tau'], c['before']
    tau2 = tau + rng.normal(size=3) * 10 ** rng.uniform(-12, -5) * np.linalg.norm(tau)
    speculate = solver.FaultState.speculate
    if not hint:
        solver.FaultState.speculate = lambda self, warm, last: None
    try:
        alloc = HybridAllocator(B=c['B'], W_v=c['W_v'], fault_bounds=c['s'], u_min=c['lo'],
                                u_max=c['hi'], compiled=compiled)
        alloc.allocate(2 * before - tau2)
        for _ in range(SETS_AFTER):
            alloc.prepare()
        alloc.allocate(before)
        alloc.prepare()
        return c, alloc.allocate(tau)
    finally:
        solver.FaultState.speculate = speculate


def test_a_hint_changes_u_by_round_off_at_most_and_toward_the_reference():
    """Fuzz seed 8799, the hint speculated 3e-7 of |tau| away: u within round-off either way.

    Without the hint, solve certifies the warm pattern with thruster 1 clipped 5e-12 past its
    bound (its accurate free value), which reproduces tau to CUT: 6.4e-11 of the span from
    exact_box. When the hint was tried there (8566453) it gave the cold path's pattern, 2e-12
    from it; a clipped warm u now takes no hint, and the two agree. Either way the hinted u
    must be no farther from the reference.
    """
    from allocation_reference import exact_box
    c, with_hint = _fuzz_ahead(8799, True, False)
    _, without = _fuzz_ahead(8799, False, False)
    span = c['s'] * (c['hi'] - c['lo'])
    ref = exact_box(c['tau'], c['B'], c['s'] * c['lo'], c['s'] * c['hi'], c['s'], c['W_v'])
    assert np.max(np.abs(with_hint.u - without.u) / span) < 1e-9
    assert np.max(np.abs(with_hint.u - ref) / span) <= \
        np.max(np.abs(without.u - ref) / span) + 1e-12
    assert with_hint.region == without.region


def test_a_copy_sharing_the_state_allocates_while_the_other_speculates(monkeypatch):
    """with_options' copy shares the fault states: speculation declines only in its thread.

    While one allocator speculates (prepare()), its copy allocates in another thread a tau
    that needs rows not built yet: it builds them and answers, as with no speculation (the
    second thread is started and joined from inside speculate, so the overlap is certain).
    On 14077de the copy raised the private _Declined (review of that commit).
    """
    import threading
    rng = np.random.default_rng(1)
    B = rng.normal(size=(3, 5))
    a1 = HybridAllocator(B=B)
    for _ in range(16):
        a1.prepare()
    a2 = a1.with_options(tol=1e-9, max_iterations=20, mode='least_squares', warm_start=True)
    assert a2._state is a1._state
    far = -3.0 * np.abs(B).sum(axis=1)
    expect = HybridAllocator(B=B).allocate(far)
    got = []
    warm_step = solver.FaultState.warm_step

    def meanwhile(self, *args, **kwargs):
        if self._speculating and not got:
            def other():
                try:
                    a2.reset()
                    got.append(a2.allocate(far))
                except Exception as e:      # noqa: B902 - the finding is any exception
                    got.append(e)
            thread = threading.Thread(target=other)
            thread.start()
            thread.join()
        return warm_step(self, *args, **kwargs)
    monkeypatch.setattr(solver.FaultState, 'warm_step', meanwhile)
    k = np.arange(40) * 0.03
    for tau in 1.3 * np.abs(B).sum(axis=1) * np.stack(
            [np.sin(0.7 * k), np.sin(0.5 * k + 1.0), np.sin(0.3 * k + 2.0)], axis=1):
        a1.allocate(tau)
        a1.prepare()
    assert got, 'speculate never ran'
    assert not isinstance(got[0], Exception), repr(got[0])
    assert got[0].u.tolist() == expect.u.tolist()
