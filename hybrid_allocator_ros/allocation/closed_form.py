"""A saturation pattern's closed form and certificate rows in plain Python floats.

The rows are the ones solver.py describes (codegen.py gives their layout). Here they are
defined for one free set and one pattern at a time, with 3 x 3 (or 2 x 2) algebra on Python
floats: no BLAS, so their values are the same bits on every CPU (the round-off tolerances
take each set's condition number from ``Layout``'s LAPACK SVD, see solver.py). ``batch_sets``
(end of the module) computes the
free sets' maps of a fault state all at once with NumPy element-wise operations in the same
order, which round alike: the same bits as the scalar code (tested), in a fraction of its time.
So a fault state that stays computes every free set's maps at once
(solver.FaultState.build_sets), and a pattern met for the first time then costs only
``pattern_rows``; a fault estimate's states compute the sets their calls meet, by the scalar
code. What depends on B alone (the rank and conditioning of every set of columns, the facet
normals of Phi, the weight-free part of the short sets) is in ``Layout``, computed once per
allocator.

Free sets that are rank-deficient (parallel thrusters) or whose normal matrix is not well
conditioned (``PY_COND_MAX``) are left to the NumPy batch in solver.py (an SVD per set).
"""

import itertools
import math

import numpy as np


_ROUNDOFF = 8 * 2.0 ** -52

#: W_v = I (inside Phi, or an identity weighting): products with it are skipped.
IDENTITY = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

#: Largest condition number of a free set (columns scaled by W^-1/2) solved here: the normal
#: matrix B_F W^-1 B_F^T squares it, so the rows' relative error is ~ cond^2 eps <= 1e-12.
PY_COND_MAX = 100.0


class Layout:
    """What depends on the normalised B only: every column set's rank and condition, facets."""

    def __init__(self, B, rank_cut):
        B = np.asarray(B, dtype=float)
        n = B.shape[1]
        self.n = n
        masks = ((np.arange(1 << n)[:, None] >> np.arange(n)) & 1).astype(float)
        sv = np.linalg.svd(B[None] * masks[:, None, :], compute_uv=False)
        smax = sv[:, :1]
        rank = (sv > rank_cut * np.where(smax > 0.0, smax, np.inf)).sum(axis=1)
        kept = np.where(np.arange(sv.shape[1])[None, :] < rank[:, None], sv, np.inf)
        cond = smax[:, 0] / np.where(rank > 0, kept.min(axis=1), 1.0)
        self.rank = rank.tolist()
        self.cond = cond.tolist()
        self.max_cond = float(cond.max())
        self.members = [tuple(i for i in range(n) if m >> i & 1) for m in range(1 << n)]
        self.cols = [tuple(c) for c in B.T.tolist()]
        #: ls_set_maps per (free set mask, W_v = I): shared by every fault state.
        self.ls_cache = {}
        #: _ls_arrays per W_v side: the same, stacked for the batch.
        self.ls_arrays = {}
        #: batch_sets' _tables per alive set (for the allocator's one W_v).
        self.set_tables = {}
        #: solver._facets and solver._alive_set per alive set.
        self.facets = {}
        self.alive_sets = {}
        # Facet normals in Python floats (no BLAS): the gauge, and so the scaling mode's
        # alpha, round alike on every CPU.
        self.pairs, self.normals, self.proj = [], [], []
        cols = self.cols
        for i, j in itertools.combinations(range(n), 2):
            (a0, a1, a2), (b0, b1, b2) = cols[i], cols[j]
            c = (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)
            length = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
            scale = math.sqrt(_dot(cols[i], cols[i]) * _dot(cols[j], cols[j]))
            if not length > 1e-12 * scale:
                continue
            nrm = (c[0] / length, c[1] / length, c[2] / length)
            self.pairs.append((i, j))
            self.normals.append(nrm)
            self.proj.append(tuple(_dot(nrm, b) for b in cols))


def inv3(M):
    """Inverse of a 3 x 3 matrix (lists) by its adjugate."""
    (a, b, c), (d, e, f), (g, h, i) = M
    A, B_, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B_ + c * C
    k = 1.0 / det
    return [[A * k, (c * h - b * i) * k, (b * f - c * e) * k],
            [B_ * k, (a * i - c * g) * k, (c * d - a * f) * k],
            [C * k, (b * g - a * h) * k, (a * e - b * d) * k]]


def _inv_small(G):
    if len(G) == 1:
        return [[1.0 / G[0][0]]]
    (a, b), (c, d) = G
    k = 1.0 / (a * d - b * c)
    return [[d * k, -b * k], [-c * k, a * k]]


def _dot(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _matvec(M, x):
    return [M[0][0] * x[0] + M[0][1] * x[1] + M[0][2] * x[2],
            M[1][0] * x[0] + M[1][1] * x[1] + M[1][2] * x[2],
            M[2][0] * x[0] + M[2][1] * x[1] + M[2][2] * x[2]]


def _vecmat(x, M):
    # Unrolled (a fault state's build calls it per thruster): x0 M0c + x1 M1c + x2 M2c.
    x0, x1, x2 = x
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = M
    return [x0 * a0 + x1 * b0 + x2 * c0, x0 * a1 + x1 * b1 + x2 * c1,
            x0 * a2 + x1 * b2 + x2 * c2]


def free_set_maps(free, cols, w, absQ):
    """Return what a free set of rank 3 contributes to every pattern that has it.

    (K, Ka, G, Ga, M, Ma) as ``pattern_rows`` takes them: per free thruster j its closed-form
    row K_j (uf = K t', t' = tau minus the saturated thrusters' wrench) and |K_j|; per other
    thruster i the unsigned stage-1 gradient row b_i^T Q R (zero: no residual) and the stage-2
    multiplier row b_i^T E K (nu = E K t'), each with its magnitude row (absolute values
    through the same products). Sets short of R^3: ``ls_set_maps`` and ``ls_state_maps``.
    """
    n = len(cols)
    # Rank 3: uf = W_F^-1 B_F^T M^-1 t', M = B_F W_F^-1 B_F^T (eq. 13); zero residual;
    # nu = -M^-1 t' (the stage-2 multiplier of B u = tau).
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    for j in free:
        b0, b1, b2 = cols[j]
        iw = 1.0 / w[j]
        m00 += b0 * b0 * iw
        m01 += b0 * b1 * iw
        m02 += b0 * b2 * iw
        m11 += b1 * b1 * iw
        m12 += b1 * b2 * iw
        m22 += b2 * b2 * iw
    Mi = inv3([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
    K, Ka = {}, {}
    for j in free:
        k0, k1, k2 = _vecmat(cols[j], Mi)
        wj = w[j]
        k0, k1, k2 = k0 / wj, k1 / wj, k2 / wj
        K[j] = [k0, k1, k2]
        Ka[j] = [abs(k0), abs(k1), abs(k2)]
    G, Ga, M, Ma = {}, {}, {}, {}
    # With every thruster free (the pseudoinverse's set: each new fault state's first) there
    # is no other row to fill.
    if len(K) < n:
        EK = [[-x for x in row] for row in Mi]
        EKa = [[abs(x) for x in row] for row in Mi]
        QBKa = _residual_magnitude(free, cols, Ka, absQ)
        for i in range(n):
            if i in K:
                continue
            b = cols[i]
            ab = [abs(x) for x in b]
            Ga[i] = _vecmat(ab, QBKa)
            G[i] = [0.0, 0.0, 0.0]
            Ma[i] = ma = _vecmat(ab, EKa)
            M[i] = _clean(_vecmat(b, EK), ma)
    for j in free:
        K[j] = _clean(K[j], Ka[j])
    return K, Ka, G, Ga, M, Ma


def _residual_magnitude(free, cols, Ka, absQ):
    """Return |Q| (|B_F| |K| + I): the magnitude of the residual map's terms, row by row."""
    BKa = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    for j in free:
        kj, b = Ka[j], cols[j]
        for r in range(3):
            ab, row = abs(b[r]), BKa[r]
            row[0] += ab * kj[0]
            row[1] += ab * kj[1]
            row[2] += ab * kj[2]
    return BKa if absQ is IDENTITY else _matmul(absQ, BKa)


def _clean(row, mag):
    """Drop round-off coefficients: entries below 8 eps of their row's term magnitude.

    (The paper's B gives exact zeros that come out as 1e-17; kept, they would only carry noise
    into the sign tests.)
    """
    m0, m1, m2 = mag
    cut = _ROUNDOFF * max(m0, m1, m2)
    x0, x1, x2 = row
    return [0.0 if abs(x0) <= cut else x0, 0.0 if abs(x1) <= cut else x1,
            0.0 if abs(x2) <= cut else x2]


def ls_set_maps(free, cols, Q, absQ):
    """Return the weight-free part of an independent free set of at most two columns.

    Short of R^3 the closed form uf = (B_F^T Q B_F)^-1 B_F^T Q t' does not depend on the fault
    weights, nor does the gradient row b_i^T Q R; the multiplier nu = -B_F (B_F^T B_F)^-1 W_F uf
    is linear in them: b_i^T nu = -sum_j w_j (b_i . e_j) K_j t' with e_j the columns of
    B_F (B_F^T B_F)^-1. So this is computed once per allocator (``cols`` all n columns, indices
    in ``free`` and the result are column numbers) and ``ls_state_maps`` finishes it per state.
    """
    n = len(cols)
    K, Ka = {}, {}
    R = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    E = {}
    if free:
        QB = [cols[j] if Q is IDENTITY else _matvec(Q, cols[j]) for j in free]
        Gi = _inv_small([[_dot(cols[j], qb) for qb in QB] for j in free])
        Hi = _inv_small([[_dot(cols[j], cols[k]) for k in free] for j in free])
        for a, j in enumerate(free):
            row = [sum(Gi[a][b] * QB[b][c] for b in range(len(free))) for c in range(3)]
            K[j] = row
            Ka[j] = [abs(x) for x in row]
            E[j] = [sum(Hi[c][a] * cols[k][r] for c, k in enumerate(free)) for r in range(3)]
            b = cols[j]
            for r in range(3):
                Rr, br = R[r], b[r]
                Rr[0] += br * row[0]
                Rr[1] += br * row[1]
                Rr[2] += br * row[2]
    QR = R if Q is IDENTITY else _matmul(Q, R)
    QBKa = _residual_magnitude(free, cols, Ka, absQ)
    G, Ga, Cm, Dm = {}, {}, {}, {}
    for i in range(n):
        if i in K:
            continue
        b = cols[i]
        ab = [abs(x) for x in b]
        Ga[i] = _vecmat(ab, QBKa)
        G[i] = _clean(_vecmat(b, QR), Ga[i])
        Cm[i] = [_dot(b, E[j]) for j in free]
        Dm[i] = [_dot(ab, [abs(x) for x in E[j]]) for j in free]
    for j in free:
        K[j] = _clean(K[j], Ka[j])
    return tuple(free), K, Ka, G, Ga, Cm, Dm


def ls_state_maps(ls, w_of, alive):
    """Return ``free_set_maps``'s result for a state from ``ls_set_maps`` (local indices)."""
    free, K, Ka, G, Ga, Cm, Dm = ls
    pos = {i: j for j, i in enumerate(alive)}
    ws = [w_of[j] for j in free]
    Kl = {pos[j]: K[j] for j in free}
    Kal = {pos[j]: Ka[j] for j in free}
    Gl, Gal, Ml, Mal = {}, {}, {}, {}
    for i in alive:
        if i in K:
            continue
        li = pos[i]
        Gl[li], Gal[li] = G[i], Ga[i]
        m = [0.0, 0.0, 0.0]
        ma = [0.0, 0.0, 0.0]
        for j, wj, cij, dij in zip(free, ws, Cm[i], Dm[i]):
            kj, kaj = K[j], Ka[j]
            f, fa = -wj * cij, wj * dij
            m[0] += f * kj[0]
            m[1] += f * kj[1]
            m[2] += f * kj[2]
            ma[0] += fa * kaj[0]
            ma[1] += fa * kaj[1]
            ma[2] += fa * kaj[2]
        Ml[li] = _clean(m, ma) if free else m
        Mal[li] = ma
    return Kl, Kal, Gl, Gal, Ml, Mal


def pattern_rows(key, cols, w, lo, hi, maps, rel):
    """Return the flat coefficient list of pattern ``key`` (codegen layout, ROW per thruster).

    ``cols`` are the alive columns b_i, ``w`` the weights, ``lo``/``hi`` the bounds, ``maps``
    the free set's ``free_set_maps``, ``rel`` the round-off factor.
    """
    K, Ka, G, Ga, M, Ma = maps
    t0 = t1 = t2 = a0 = a1 = a2 = 0.0
    for i, k in enumerate(key):
        if k:
            v = hi[i] if k > 0 else lo[i]
            b = cols[i]
            t0 += b[0] * v
            t1 += b[1] * v
            t2 += b[2] * v
            av = abs(v)
            a0 += abs(b[0]) * av
            a1 += abs(b[1]) * av
            a2 += abs(b[2]) * av
    out = []
    for i, k in enumerate(key):
        if k == 0:
            x, xa = K[i], Ka[i]
            out += [x[0], x[1], x[2], -(x[0] * t0 + x[1] * t1 + x[2] * t2),
                    rel * (xa[0] + xa[1] + xa[2]), rel * (xa[0] * a0 + xa[1] * a1 + xa[2] * a2),
                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, lo[i], hi[i]]
            continue
        g, ga, m, ma = G[i], Ga[i], M[i], Ma[i]
        g0, g1, g2 = k * g[0], k * g[1], k * g[2]
        m0, m1, m2 = k * m[0], k * m[1], k * m[2]
        wb = w[i] * abs(hi[i] if k > 0 else lo[i])
        out += [g0, g1, g2, -(g0 * t0 + g1 * t1 + g2 * t2), rel * (ga[0] + ga[1] + ga[2]),
                rel * (ga[0] * a0 + ga[1] * a1 + ga[2] * a2),
                m0, m1, m2, wb - (m0 * t0 + m1 * t1 + m2 * t2), rel * (ma[0] + ma[1] + ma[2]),
                rel * (ma[0] * a0 + ma[1] * a1 + ma[2] * a2 + wb), lo[i], hi[i]]
    return out


def _matmul(A, B):
    return [[A[r][0] * B[0][c] + A[r][1] * B[1][c] + A[r][2] * B[2][c] for c in range(3)]
            for r in range(3)]


def cond_bound(layout, mask, w_of):
    """Upper bound on the condition number of the set ``mask`` with columns scaled by w^-1/2."""
    members = layout.members[mask]
    if not members:
        return 1.0
    ws = [w_of[i] for i in members]
    return layout.cond[mask] * math.sqrt(max(ws) / min(ws))


# -- every pattern at once -------------------------------------------------------------------
# ``batch_sets`` computes ``free_set_maps`` / ``ls_state_maps`` for every free set of a fault
# state with NumPy element-wise operations (no reductions, no matmul), written in the same order
# as the scalar code above: IEEE arithmetic rounds each operation alike wherever it runs, so
# the maps are the same bits as the scalar code gives one set at a time (tested), on every CPU.
# A fault estimate's cost is the number of NumPy calls (~1 us each at these sizes), so arrays
# hold the free sets on their last, contiguous axis (one long inner loop per call), operations
# of the same kind are stacked into one call, results are written in place (``out=``) and
# selected once with np.where (a masked ufunc, ``where=``, costs ~7 times as much per
# element), and what depends only on the alive set and W_v is in ``_tables``.

def _ls_arrays(layout, plain, Q, absQ):
    """``ls_set_maps`` of every independent set of at most two columns, as arrays (cached).

    Returns (row of each mask or -1, slots (Sg, 2) of the free columns or -1, K, Ka, G, Ga
    (Sg, n, 3), Cm, Dm (Sg, n, 2)); computed once per allocator and W_v side.
    """
    cache = layout.ls_arrays
    out = cache.get(plain)
    if out is not None:
        return out
    n = layout.n
    masks = [m for m in range(1 << n)
             if bin(m).count('1') <= 2 and layout.rank[m] == bin(m).count('1')]
    row = np.full(1 << n, -1, dtype=np.intp)
    Sg = len(masks)
    slots = np.full((Sg, 2), -1, dtype=np.intp)
    K, Ka, G, Ga = (np.zeros((Sg, n, 3)) for _ in range(4))
    Cm, Dm = np.zeros((Sg, n, 2)), np.zeros((Sg, n, 2))
    for g, m in enumerate(masks):
        row[m] = g
        ls = layout.ls_cache.get((m, plain))
        if ls is None:
            ls = layout.ls_cache[(m, plain)] = ls_set_maps(layout.members[m], layout.cols, Q,
                                                           absQ)
        free, Kd, Kad, Gd, Gad, Cd, Dd = ls
        slots[g, :len(free)] = free
        for j in free:
            K[g, j], Ka[g, j] = Kd[j], Kad[j]
        for i in Gd:
            G[g, i], Ga[g, i] = Gd[i], Gad[i]
            Cm[g, i, :len(free)] = Cd[i]
            Dm[g, i, :len(free)] = Dd[i]
    out = cache[plain] = (row, slots, K, Ka, G, Ga, Cm, Dm)
    return out


# inv3's adjugate, entry by entry, as index pairs into M's nine entries a..i (row-major).
_A, _B, _C, _D, _E, _F, _G, _H, _I = range(9)
_ADJ = (np.array([_E, _C, _B, _F, _A, _C, _D, _B, _A]),
        np.array([_I, _H, _F, _G, _I, _D, _H, _G, _E]),
        np.array([_F, _B, _C, _D, _C, _A, _E, _A, _B]),
        np.array([_H, _I, _E, _I, _G, _F, _G, _H, _D]))
_SYM = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])          # the normal matrix's 6 entries as a..i
#: The adjugate's factors (p1, q1, p2, q2) as indices into the normal matrix's 6 entries.
_ADJ6 = _SYM[np.array(_ADJ)]
_PAIRS = (np.array([0, 0, 0, 1, 1, 2]), np.array([0, 1, 2, 1, 2, 2]))
_EYE3 = np.eye(3)[:, :, None]


class _Tables:
    """What ``batch_sets`` needs of an alive set and W_v, apart from the weights (``_tables``).

    Free sets (S of them) are on the last axis of every array, thrusters (na) and rows of 3
    before it.
    """

    __slots__ = ('sides', 'na', 'S', 'F', 'FT', 'short', 'rank_ok', 'cond1', 'condx', 'kx',
                 'extra', 'fills', 'BBF', 'X3', 'aBF', 'aBg', 'absQ', 'LS', 'slot', 'CD', 'KK',
                 'LS0')


def _tables(layout, alive, sides, masks):
    """Return the ``_Tables`` of an alive set (a tuple) and ``sides`` (cached per layout)."""
    t = layout.set_tables.get(alive)
    if t is not None and t.sides is sides:
        return t
    t = _Tables()
    t.sides = sides
    na, S = len(alive), masks.shape[0]
    t.na, t.S = na, S
    F = masks.astype(bool)                                            # (S, na)
    nfree = F.sum(axis=1)
    gmask = (F * np.array([1 << i for i in alive])).sum(axis=1)
    short = nfree < 3
    rank_ok = np.array(layout.rank)[gmask] == np.minimum(nfree, 3)
    cond = np.array(layout.cond)[gmask]
    empty = nfree == 0
    t.F, t.FT, t.short, t.rank_ok = F, np.ascontiguousarray(F.T), short, rank_ok
    FTf = t.FT.astype(float)
    # cond_bound is 1 for the empty set: its weights' max and min taken as 1, its cond as 1.
    t.fills = np.array([np.where(empty, 1.0, 0.0), np.where(empty, 1.0, np.inf)])[:, :, None]
    t.cond1 = np.where(empty, 1.0, cond)
    t.kx = np.array([side[3] for side in sides])[:, None]              # (sides, 1)
    t.extra = bool((t.kx != 1.0).any())
    t.condx = cond * t.kx
    Bc = np.array([layout.cols[i] for i in alive])                    # (na, 3)
    aB = np.abs(Bc)
    # b_jr b_jc, times 1 (j free) or 0: the same product, or +-0.0. (na, 6, S)
    t.BBF = (Bc[:, _PAIRS[0]] * Bc[:, _PAIRS[1]])[:, :, None] * FTf[:, None, :]
    # _vecmat's x of b^T Mi, b^T (-Mi) and |b|^T |Mi|, by row r: (3, na, 3, 1, 1).
    t.X3 = np.stack([Bc.T, Bc.T, aB.T], axis=2)[:, :, :, None, None]
    t.aBF = aB[:, :, None, None] * FTf[:, None, None, :]              # (na, 3, 1, S)
    t.aBg = aB.T[:, :, None, None]                                    # (3, na, 1, 1)
    t.absQ = [(k, np.array(side[2])[:, :, None, None]) for k, side in enumerate(sides)
              if side[2] is not IDENTITY]
    # The sets that take the short sets' maps.
    t.LS = ls = short & rank_ok
    ns = len(sides)
    # The short sets' weight-free rows (LS0: K or G, magnitude; 0, 0 for the multipliers)
    # and their multipliers' coefficients.
    t.LS0 = LS0 = np.zeros((ns, na, 2, 2, 3, S))
    t.CD = np.zeros((ns, 2, na, 2, S))
    t.KK = np.zeros((ns, 2, 1, 2, 3, S))
    for k, (plain, Q, absQ, _) in enumerate(sides):
        lrow, slots, Kg, Kag, Gg, Gag, Cg, Dg = _ls_arrays(layout, plain, Q, absQ)
        al = np.array(alive)
        g = np.where(ls, lrow[gmask], 0)
        lsm = ls[:, None, None]
        Fe = F[..., None]
        LS0[k, :, 0, 0] = np.where(lsm, np.where(Fe, Kg[g][:, al], Gg[g][:, al]), 0.0).transpose(
            1, 2, 0)
        LS0[k, :, 0, 1] = np.where(lsm, np.where(Fe, Kag[g][:, al], Gag[g][:, al]), 0.0).transpose(
            1, 2, 0)
        # m = 0.0 + f_0 K_0 (+ f_1 K_1), f = -w_j C (= w_j (-C), the same bits) and
        # w_j D for the magnitude: a missing slot has w = 0 and adds +-0.0, which changes no
        # sum that starts at 0.0 (ls_state_maps adds existing slots only).
        t.CD[k, :, :, 0] = -np.where(lsm, Cg[g][:, al], 0.0).transpose(2, 1, 0)
        t.CD[k, :, :, 1] = np.where(lsm, Dg[g][:, al], 0.0).transpose(2, 1, 0)
        gslot = slots[g]                                              # (S, 2) global or -1
        has = ls[:, None] & (gslot >= 0)
        local = np.full(layout.n, -1, dtype=np.intp)
        local[al] = np.arange(na)
        gs = np.where(has, gslot, 0)
        t.KK[k, :, 0, 0] = Kg[g[:, None], gs].transpose(1, 2, 0)      # (2, 3, S)
        t.KK[k, :, 0, 1] = Kag[g[:, None], gs].transpose(1, 2, 0)
        # Each slot's weight: its thruster's, or w = 0 (index na) when missing (every side's
        # sets and slots are the same).
        t.slot = np.where(has, local[np.where(gslot >= 0, gslot, 0)], na).T.copy()
    layout.set_tables[alive] = t
    return t


def batch_sets(layout, alive, w, sides, masks, rel_factor):
    """Return the maps of every free set of a fault state at once, as ``pattern_rows`` takes them.

    ``alive`` the alive thrusters (a tuple of columns of ``layout``), ``w`` their weights,
    ``sides`` a tuple of (plain, Q, absQ, kappa_extra) (the same object for every
    state of ``layout``: what is derived from it is cached): whether the stage-1 weighting is
    the identity, the weighting and its magnitude (``IDENTITY`` inside Phi), and the factor
    the conditioning of a set short of R^3 takes from W_v (1 inside Phi); ``masks`` the free
    sets (solver._layout), ``rel_factor`` REL.

    Returns {plain: (flat (S, 12 na), ok (S,), rel (S,))}: per set and thruster i,
    flat[set, 12 i:12 i + 12] is the closed-form row (free) or stage-1 gradient row
    (saturated) and its magnitude row, the stage-2 multiplier row and its magnitude (+0.0 on
    free thrusters); ``ok`` whether ``pattern_rows`` serves the set (False: rank-deficient or
    too ill-conditioned, the SVD batch's; its rows are then meaningless) and ``rel`` its
    round-off factor. That is ``free_set_maps`` / ``ls_state_maps`` and ``_rel`` of every
    set, the same bits (tested), element-wise.
    """
    t = _tables(layout, alive, sides, masks)
    na, S = t.na, t.S
    wv0 = np.array([*w, 0.0])                           # index na: a missing slot, w = 0
    wv = wv0[:na]
    # cond_bound of every set: its own weights enter through sqrt(w_max / w_min).
    ws = np.where(t.F, wv, t.fills)                                   # (2, S, na)
    kappa0 = t.cond1 * np.sqrt(ws[0].max(axis=1) / ws[1].min(axis=1))
    kappa = np.where(t.short, kappa0 * t.kx, kappa0) if t.extra else kappa0
    ok = t.rank_ok & (kappa <= PY_COND_MAX)
    kr = np.maximum(1.0, np.where(t.short, t.condx, kappa0))
    rel = rel_factor * (kr * kr)
    # free_set_maps' rank-3 branch for every set (rows of sets short of it or singular are
    # junk and not taken). m00, m01, m02, m11, m12, m22: sum over the free j of
    # b_jr b_jc / w_j, in j's order, from 0.0 (no -0.0 survives).
    # (A term of a thruster not in the set is +-0.0, which changes no sum from 0.0.)
    terms = t.BBF * (1.0 / wv)[:, None, None]                         # (na, 6, S)
    m = terms[0] + 0.0                                                # (6, S)
    for j in range(1, na):
        m += terms[j]
    # inv3: the adjugate's products p1 q1 and p2 q2 in one call, det along the first row.
    f = m[_ADJ6]                                                      # (4, 9, S)
    pq = f[0::2] * f[1::2]
    adj = pq[0] - pq[1]
    d = m[:3] * adj[0::3]
    Mi = np.empty((3, 9, S))                                          # Mi, -Mi, |Mi|
    ns = len(sides)
    # Three candidates for every (side, thruster, set), laid out as the flat maps are (group
    # KG or M, row or magnitude, 3): a rank-3 set's free thruster (RF: K, |K|; 0, 0), its
    # saturated one (RS: 0, Ga; M, Ma) and a short set's (SR: ls_set_maps' K or G and its
    # magnitude; the multiplier rows m, ma).
    RF = np.zeros((na, 2, 2, 3, S))
    RS = np.zeros((ns, na, 2, 2, 3, S))
    SR = t.LS0.copy()
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        np.multiply(adj, 1.0 / (d[0] + d[1] + d[2]), out=Mi[0])
        np.negative(Mi[0], out=Mi[1])
        np.abs(Mi[0], out=Mi[2])
        # _vecmat rows b_j^T Mi (K_j before / w_j), b_i^T (-Mi) (M_i) and |b_i|^T |Mi| (Ma_i).
        p = t.X3 * Mi.reshape(3, 3, 3, S).transpose(1, 0, 2, 3)[:, None]  # (3, na, 3, 3, S)
        # Summed in place: b_j^T Mi into RS's Ga slot (K_j is taken from it before Ga is
        # written there), M_i and Ma_i into theirs.
        V = RS[0].reshape(na, 4, 3, S)[:, 1:]
        np.add(p[0] + p[1], p[2], out=V)
        np.divide(V[:, 0], wv[:, None, None], out=RF[:, 0, 0])
        np.abs(RF[:, 0, 0], out=RF[:, 0, 1])
        if ns > 1:
            RS[1:, :, 1] = RS[0, :, 1]
        # |Q| (|B_F| |K| + I) (_residual_magnitude): |K_j| of the free j added to I in j's
        # order (+0.0 for the others, which changes no sum of magnitudes from I).
        parts = t.aBF * RF[:, 0, 1][:, None]                          # (na, 3, 3, S)
        QB = np.empty((ns, 3, 3, S))
        np.add(_EYE3, parts[0], out=QB[0])
        for j in range(1, na):
            np.add(QB[0], parts[j], out=QB[0])
        for k, absQ in t.absQ:
            q = absQ * QB[0][None]                                    # _matmul's terms
            np.add(q[:, 0], q[:, 1], out=QB[k])
            QB[k] += q[:, 2]
        # Ga_i = |b_i|^T that, per side.
        g = t.aBg * QB[:, :, None]                                    # (sides, 3, na, 3, S)
        np.add(g[:, 0] + g[:, 1], g[:, 2], out=RS[:, :, 0, 1])
        # ls_state_maps' multipliers of the short sets: m (and its magnitude) = 0.0 + f_0 K_0
        # (+ f_1 K_1) with f = w_j (-C, D) of each slot's weight (0.0 on other sets).
        f = wv0[t.slot][None, :, None, None, :] * t.CD                # (sides, 2, na, 2, S)
        p = f[:, :, :, :, None] * t.KK                                # (sides, 2, na, 2, 3, S)
        np.add(p[:, 0], 0.0, out=SR[:, :, 1])
        SR[:, :, 1] += p[:, 1]
        Z = np.where(t.LS, SR, np.where(t.FT[:, None, None, None, :], RF, RS))
        # _clean of every row: x (KG, M) to +0.0 within 8 eps of its magnitude row (KGa, Ma).
        # The short sets' K and G rows are clean already (ls_set_maps); cleaning is idempotent.
        x, mag = Z[:, :, :, 0], Z[:, :, :, 1]
        cut = _ROUNDOFF * np.maximum(np.maximum(mag[..., 0, :], mag[..., 1, :]), mag[..., 2, :])
        x[...] = np.where(np.abs(x) <= cut[..., None, :], 0.0, x)
    flat = Z.reshape(ns, na * 12, S)
    return {plain: (flat[k].T, ok if ok.ndim == 1 else ok[k], rel[k])
            for k, (plain, _, _, _) in enumerate(sides)}
