"""Independent exact references for the allocation tests (scipy and quadprog, no package code).

The problem is the paper's eq. 9-10 with p = 2: minimise ||W_v (B u - tau)|| over the box
|u_i| <= s_i, then u^T W u among the minimisers, W = diag(1 + 2 (1/s_i - 1)) (eq. 22-23), dead
thrusters (s_i = 0) removed.
"""

import numpy as np
import quadprog
from scipy.optimize import linprog, lsq_linear

B_PAPER = 0.25 * np.array([[1.0, 1.0, 1.0, 1.0],
                           [1.0, -1.0, 1.0, -1.0],
                           [1.0, -1.0, -1.0, 1.0]])


def weights(s):
    """Eq. 22-23, written out again here."""
    s = np.asarray(s, float)
    return 1.0 + 2.0 * (1.0 / s - 1.0)


def eq14(w):
    """Return the paper's printed closed form of the weighted pseudoinverse (eq. 14)."""
    w1, w2, w3, w4 = w
    return 2.0 / sum(w) * np.array([
        [w3 + w4, w2 + w3, w2 + w4],
        [w3 + w4, -(w1 + w4), -(w1 + w3)],
        [w1 + w2, w1 + w4, -(w2 + w4)],
        [w1 + w2, -(w2 + w3), w1 + w3],
    ])


def exact(tau, s, B=B_PAPER, W_v=np.eye(3)):
    """Return (u*, inside): the exact lexicographic optimum and whether tau is in Phi.

    Stage 1 by bounded-variable least squares; inside Phi (zero residual) stage 2 by quadprog's
    equality-constrained QP. Outside Phi the stage-1 minimiser must be unique (its free columns
    independent), which the caller's fault states guarantee; this is asserted.
    """
    s = np.asarray(s, float)
    alive = s > 1e-9
    Ba, sa = B[:, alive], s[alive]
    u = np.zeros(B.shape[1])
    if not alive.any():
        return u, bool(np.allclose(tau, 0.0))
    r = lsq_linear(W_v @ Ba, W_v @ np.asarray(tau, float), bounds=(-sa, sa), method='bvls',
                   tol=1e-14, lsq_solver='exact')
    x = r.x
    if np.linalg.norm(Ba @ x - tau) > 1e-9:
        free = np.abs(np.abs(x) - sa) > 1e-9
        assert np.linalg.matrix_rank(Ba[:, free]) == free.sum(), 'stage-1 minimiser not unique'
        u[alive] = x
        return u, False
    n = len(sa)
    C = np.hstack([Ba.T, np.eye(n), -np.eye(n)])
    b = np.concatenate([tau, -sa, -sa])
    u[alive] = quadprog.solve_qp(np.diag(weights(sa)), np.zeros(n), C, b, Ba.shape[0])[0]
    return u, True


def exact_general(tau, s, B, W_v=np.eye(3)):
    """Return u*: stage 1 by BVLS, stage 2 on the range of B (for any B, even if not unique).

    Stage 1 fixes the attained wrench B u1 (unique even when u1 is not); stage 2 minimises
    u^T W u subject to the same wrench and the bounds, with the equality written on an
    orthonormal basis of range(B) so that a rank-deficient B gives independent constraints.
    """
    s = np.asarray(s, float)
    alive = s > 1e-9
    Ba, sa = B[:, alive], s[alive]
    r = lsq_linear(W_v @ Ba, W_v @ np.asarray(tau, float), bounds=(-sa, sa), method='bvls',
                   tol=1e-15, lsq_solver='exact')
    U, S, _ = np.linalg.svd(Ba)
    rank = int((S > 1e-10 * S[0]).sum())
    A = U[:, :rank].T @ Ba
    n = len(sa)
    C = np.hstack([A.T, np.eye(n), -np.eye(n)])
    b = np.concatenate([A @ r.x, -sa - 1e-12, -sa - 1e-12])
    u = np.zeros(B.shape[1])
    u[alive] = quadprog.solve_qp(np.diag(weights(sa)), np.zeros(n), C, b, rank)[0]
    return u


def pseudoinverse_feasible(tau, s, B=B_PAPER):
    """Return True when the eq. 13 solution respects the bounds (tau in Phi_p)."""
    s = np.asarray(s, float)
    alive = s > 1e-9
    Ba = B[:, alive]
    # W-minimum-norm (least-squares when B lost rank) solution: W^-1/2 pinv(B W^-1/2) tau.
    w_isqrt = np.diag(1.0 / np.sqrt(weights(s[alive])))
    P = w_isqrt @ np.linalg.pinv(Ba @ w_isqrt)
    return bool(np.all(np.abs(P @ tau) <= s[alive]))


def max_scaling(tau, s, B=B_PAPER):
    """Largest alpha in [0, 1] with alpha * tau in Phi, and a u attaining it (LP)."""
    s = np.asarray(s, float)
    n = B.shape[1]
    # variables (u, alpha): maximise alpha s.t. B u - alpha tau = 0, |u_i| <= s_i, 0 <= alpha <= 1
    c = np.zeros(n + 1)
    c[-1] = -1.0
    A_eq = np.hstack([B, -np.asarray(tau, float)[:, None]])
    bounds = [(-x, x) for x in s] + [(0.0, 1.0)]
    r = linprog(c, A_eq=A_eq, b_eq=np.zeros(3), bounds=bounds, method='highs')
    assert r.status == 0
    return r.x[-1], r.x[:n]


def quantise(u, full_scale=100):
    """round(full_scale * u), half away from zero, clamped: the default output stage."""
    x = np.asarray(u, float) * full_scale
    q = np.sign(x) * np.floor(np.abs(x) + 0.5)
    return np.clip(q, -full_scale, full_scale).astype(int)


def exact_box(tau, B, lo, hi, s=None, W_v=np.eye(3)):
    """Return u*: the lexicographic optimum over lo <= u <= hi (asymmetric bounds, eq. 2).

    Stage 1 by BVLS (scipy) on W_v B, W_v tau; stage 2 by quadprog: least sum w_i u_i^2
    (w_i from s_i, eq. 22-23) with the stage-1 wrench B u1 written on an orthonormal basis of
    range(B) and the bounds. Dead thrusters (s_i = 0, bounds 0) are removed.
    """
    B = np.asarray(B, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    s = np.ones(B.shape[1]) if s is None else np.asarray(s, float)
    alive = s > 1e-9
    u = np.zeros(B.shape[1])
    if not alive.any():
        return u
    Ba, la, ha = B[:, alive], lo[alive], hi[alive]
    W_v = np.asarray(W_v, float)
    # BVLS's default iteration cap (n) can stop it short of the optimum: give it room.
    r = lsq_linear(W_v @ Ba, W_v @ np.asarray(tau, float), bounds=(la, ha), method='bvls',
                   tol=1e-15, lsq_solver='exact', max_iter=100 * n_alive(s))
    U, S, Vt = np.linalg.svd(Ba)
    rank = int((S > 1e-10 * S[0]).sum())
    # The equality B u = B u1 on range(B), as orthonormal rows (V^T): quadprog wants rows of
    # one size, and B's rows may differ by 1e3 (N and N m).
    A = Vt[:rank]
    n = len(la)
    span = ha - la
    C = np.hstack([A.T, np.eye(n), -np.eye(n)])
    b = np.concatenate([A @ r.x, la - 1e-13 * span, -ha - 1e-13 * span])
    u[alive] = quadprog.solve_qp(np.diag(weights(s[alive])), np.zeros(n), C, b, rank)[0]
    return u


def residual_tie(B, W_v, tau):
    """Return the round-off of a residual |W_v (B u - tau)| of tau's size: below it two tie.

    1e-12 of |W_v| (|tau| + sum |B|): what a u in the box can carry in B u - tau in double
    precision, with margin (residuals that close are not told apart by the tests or the fuzz).
    """
    B = np.asarray(B, float)
    return 1e-12 * np.linalg.norm(np.asarray(W_v, float), 2) * (
        np.linalg.norm(np.asarray(tau, float)) + np.abs(B).sum())


def n_alive(s):
    """Return the number of thrusters with s_i > 1e-9."""
    return int(np.count_nonzero(np.asarray(s, float) > 1e-9))


def in_phi(tau, B, lo, hi):
    """Return the least max-residual max|B u - tau| over the box (LP): 0 inside Phi."""
    B = np.asarray(B, float)
    n = B.shape[1]
    # variables (u, t): minimise t subject to -t <= B u - tau <= t
    c = np.zeros(n + 1)
    c[-1] = 1.0
    A_ub = np.vstack([np.hstack([B, -np.ones((3, 1))]), np.hstack([-B, -np.ones((3, 1))])])
    b_ub = np.concatenate([tau, -np.asarray(tau, float)])
    bounds = [(a, b) for a, b in zip(lo, hi)] + [(0.0, None)]
    r = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method='highs')
    assert r.status == 0
    return r.x[-1]


def max_scaling_box(tau, B, lo, hi):
    """Largest alpha in [0, 1] with alpha * tau in {B u : lo <= u <= hi} (LP)."""
    B = np.asarray(B, float)
    n = B.shape[1]
    c = np.zeros(n + 1)
    c[-1] = -1.0
    A_eq = np.hstack([B, -np.asarray(tau, float)[:, None]])
    bounds = [(a, b) for a, b in zip(lo, hi)] + [(0.0, 1.0)]
    r = linprog(c, A_eq=A_eq, b_eq=np.zeros(3), bounds=bounds, method='highs')
    assert r.status == 0
    return r.x[-1]
