"""The exactness fuzz (``fuzz_exactness.py``, ``make fuzz``): it checks, and it can fail."""

import types

import pytest

pytest.importorskip('quadprog', reason='pip install quadprog==0.1.14 for the core tests')

import fuzz_exactness  # noqa: E402, I100
import numpy as np  # noqa: E402


def test_a_short_run_agrees_and_counts_what_it_checked():
    lines = []
    code, counts = fuzz_exactness.run(0, 40, out=lines.append)
    assert code == 0, lines
    assert counts['calls'] == 40 * len(fuzz_exactness.MODES) * len(fuzz_exactness.STARTS)
    # The 'ahead' start reaches tau's pattern through prepare()'s hint in some calls, the
    # 'carried' one re-warms from the pattern before a fault change.
    assert counts['hinted'] > 0
    assert counts['carried'] > 0
    assert counts['errors'] == 0 and counts['off'] == 0 and counts['setpoints_off'] == 0
    # Least squares always, the other modes where tau is in Phi: never a silent pass.
    assert counts['checked'] >= (counts['calls'] - counts['refused']) // 3
    assert counts['checked'] > 60


def test_the_draws_put_tau_where_they_say():
    """On a facet's interior moved inward tau is in Phi: the reference leaves no residual."""
    from allocation_reference import in_phi
    seen = 0
    for seed in range(60):
        c = fuzz_exactness.draw(seed)
        if c['inside']:
            seen += 1
            lo, hi = c['s'] * c['lo'], c['s'] * c['hi']
            assert in_phi(c['tau'], c['B'], lo, hi) < 1e-9 * np.linalg.norm(c['tau'])
    assert seen > 10


def _quantise(u):
    return np.rint(100 * np.asarray(u)).astype(int)


def _case_and_ref():
    from allocation_reference import exact_box
    c = fuzz_exactness.draw(3)
    ref = exact_box(c['tau'], c['B'], c['s'] * c['lo'], c['s'] * c['hi'], c['s'], c['W_v'])
    return c, ref


def test_a_wrong_u_is_counted_off_and_named():
    c, ref = _case_and_ref()
    lo, hi = c['s'] * c['lo'], c['s'] * c['hi']
    j = int(np.argmax(np.minimum(ref - lo, hi - ref)))      # a thruster off its bounds
    u = ref.copy()
    u[j] += 1e-3 * (hi[j] - lo[j])
    result = types.SimpleNamespace(u=u, setpoints=np.zeros(len(u), int))
    counts = {'off': 0, 'reference_worse': 0, 'tied': 0, 'setpoints_off': 0}
    lines = []
    fuzz_exactness._check(3, 'least_squares', True, c, result, ref, counts, lines.append,
                          _quantise)
    assert counts['off'] == 1 and counts['reference_worse'] == 0
    assert 'seed 3 least_squares' in lines[0]


def test_a_reference_that_stops_short_is_counted_apart():
    c, ref = _case_and_ref()
    # The reference moved off the optimum along a free thruster: its residual is the larger.
    lo, hi = c['s'] * c['lo'], c['s'] * c['hi']
    j = int(np.argmax(np.minimum(ref - lo, hi - ref)))
    worse = ref.copy()
    worse[j] += 1e-3 * (hi[j] - lo[j])
    result = types.SimpleNamespace(u=ref, setpoints=_quantise(worse))
    counts = {'off': 0, 'reference_worse': 0, 'tied': 0, 'setpoints_off': 0}
    lines = []
    fuzz_exactness._check(3, 'least_squares', True, c, result, worse, counts, lines.append,
                          _quantise)
    assert counts == {'off': 0, 'reference_worse': 1, 'tied': 0, 'setpoints_off': 0}
    # Listed, as every call off the reference is, to be looked at.
    assert len(lines) == 1 and 'seed 3 least_squares' in lines[0]
    assert 'the reference is worse' in lines[0]


def test_a_failed_reference_is_counted_and_checks_nothing(monkeypatch):
    """A reference that is not finite is no verdict: nothing checked is exit code 2."""
    monkeypatch.setattr(fuzz_exactness, 'exact_box', lambda tau, B, *a: np.full(B.shape[1],
                                                                                np.nan))
    lines = []
    code, counts = fuzz_exactness.run(0, 3, out=lines.append)
    assert code == 2
    assert counts['checked'] == 0 and counts['reference_failed'] > 0
    assert len(lines) == counts['reference_failed']
