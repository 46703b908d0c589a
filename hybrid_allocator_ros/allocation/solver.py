"""The hybrid method for one fault state: pseudoinverse, fixed-point iteration, exact certificate.

The problem (eq. 9-10 with p = 2, u_p = 0, W_u^T W_u = W = diag(w), eq. 22-23, bounds eq. 2)
is solved lexicographically::

    Psi = argmin_{lo <= u <= hi} ||W_v (B u - tau)||^2   (eq. 10: zero residual iff tau in Phi)
    u*  = argmin_{u in Psi}      u^T W u                  (eq. 9, the cost eq. 13/14 minimise)

with lo_i = s_i u_min_i < 0 < hi_i = s_i u_max_i. B and W_v arrive normalised (the allocator
scales each row of B to a largest entry of 1 and transforms W_v to match).

Design (why the plain fixed-point iteration is not the whole answer: the minimiser of eq. 15 is
biased by epsilon and slow to converge, see shared/notes/allocation-math.md, section 4):

1. Steps 1-2: u = B_W^+ tau (eq. 13). If it respects the bounds it is optimal: done.
2. Step 3: saturation patterns (each thruster at hi_i, at lo_i or free) are certified exactly:
   with the saturated thrusters fixed, the free ones have a closed form (the W-minimum-norm,
   W_v-least-squares solution of the reduced problem), and the pattern is optimal iff that
   solution satisfies the Karush-Kuhn-Tucker conditions of both stages (bounds of the free
   thrusters, sign of the stage-1 gradient and of the stage-2 multipliers on the saturated
   ones). A certified pattern gives the exact optimum, not an epsilon-approximation. Seeds are
   certified first: the previous call's pattern (warm start, Burken et al. 2001); outside Phi,
   the pattern of the facet of Phi that tau lies beyond and that of the clipped pseudoinverse
   solution; inside Phi the latter. Each gets up to PDAS_STEPS primal-dual active-set updates
   (chains share the proposals they have seen; a cycle is left by changing one thruster).
   Inside Phi the stage-1 test uses W_v = I: the optimum has zero residual whatever W_v.
   Outside, a stage-1 sign within its round-off allowance is settled from the residual
   itself (``FaultState._settle``), not left to the stage-2 multiplier.
   Only if none certifies does the fixed-point iteration (eq. 16-21) run, to reveal more.
3. If that stops (eq. 21 or the cap) first, every pattern is evaluated at once (3^n affine
   maps, NumPy): the feasible one of least residual (W_v outside Phi; inside, of those the
   rows certify too, one that reproduces tau), then of least cost (``exhaustive``): exact
   too, and bounded in time.

Tolerances are scale-invariant: every sign or bound test compares a value with a bound on its
own round-off, ``REL * (|a| . |tau| + |b|)`` propagated through the same products that built
it (a running error bound), never with an absolute number. The bounds grow with the free set's
condition number kappa (REL * kappa^2 for the closed form, REL * kappa for the SVD batch), so a
pattern certified within them is the optimum's to ~1e-12 for a well-conditioned set and to
~1e-6 (relative to the bounds) for one near COND_MAX, which the SVD batch serves: far below a
setpoint step (1e-2 of full scale at full_scale 100), not the last bits.

What is the same on every CPU: the values of every row the closed form serves (Python floats
and NumPy element-wise operations, no BLAS). What is not: each set's condition number
(``Layout``, from LAPACK's SVD) enters the tolerance columns, and the SVD batch's rows come
from LAPACK; their last bits follow the CPU's kernel. Decisions within those tolerances and
hence setpoints agreed under Prescott, SkylakeX and Haswell kernels (the golden tests run
under two of them).

A fault state costs the pseudoinverse and the gauge, and its free sets' maps: each set's
when a call first meets it (the scalar closed form), until ``FaultState.build_sets``
computes all of them at once (closed_form.batch_sets: NumPy element-wise, the same bits); a
pattern's rows are built from its free set's maps the first time it is met
(closed_form.pattern_rows, a few microseconds), or taken from an SVD batch over all 2^n free
sets and 3^n patterns (built once per fault state and side of Phi when first needed) for
rank-deficient or ill-conditioned free sets and the exhaustive step. Nothing is compiled per
fault state or pattern (see codegen.py).

Per call, a warm start goes first (``warm_step``): the previous pattern certified alone, its
side of Phi proven without the gauge; failing that, the patterns near it, on the side the
gauge names (``_search``, ``_entering``). Otherwise the gauge decides the side; inside Phi the
pseudoinverse (steps 1-2) comes next, with what the warm start saw fail not redone.
"""

from fractions import Fraction
import itertools
import math
import threading

import numpy as np

from . import codegen
from .closed_form import (batch_sets, cond_bound, free_set_maps, IDENTITY, Layout,
                          ls_set_maps, ls_state_maps, pattern_rows, PY_COND_MAX)
from .codegen import ROW
from .geometry import DEAD_BOUND

#: Round-off factor of the certificate: a pattern's tests allow REL * max(1, kappa) times the
#: magnitude of the terms summed, kappa the condition number of its free set's least-squares
#: matrix (the coefficients' own relative error is ~ kappa * eps); 64 eps is the margin.
REL = 64 * float(np.finfo(float).eps)

#: How many times tau's last motion prepare() extrapolates to find the next pattern
#: (FaultState._predict).
PREDICT = (1.0, 2.0, 4.0, 8.0)
#: A move of tau (|d tau|_1) since the warm call beyond JUMP times Phi's extent is a jump, where
#: warm_step leaves the search for solve (FaultState._jumped).
JUMP = 0.1
#: A residual |B u - tau|_inf up to CUT * (|tau|_inf + extent of Phi) is round-off: u
#: reproduces tau. Also the scale of residual ties in the exhaustive step and of range(B).
CUT = 1e3 * REL
#: Largest condition number sigma_max / sigma_min of any set of free columns (scaled by
#: W^-1/2) accepted as independent; past it a pattern's closed form loses more than REL.
COND_MAX = 1e5
#: Singular values below RANK_CUT * sigma_max of their set are exact dependencies (parallel
#: thrusters, two thrusters out): round-off of zero, not a direction.
RANK_CUT = 1e-12
#: At most this many patterns of least residual are evaluated again accurately in the
#: exhaustive step (FaultState.exhaustive): the rows' round-off cannot tell them apart.
EXHAUSTIVE_ACCURATE = 16
#: Gauge values within this of 1 count as on the boundary of Phi (the gauge is dimensionless).
TOL_GAUGE = 1e-12
#: Within this of 1 (relative distance outside Phi) the certificate still uses W_v = I: the
#: gauge's own band, no wider. Beyond it the W_v rows decide, every test they leave within
#: their round-off settled from the residual (FaultState._settle). At 1e-9 (until r8) the
#: W_v = I optimum served a band where it differs from W_v's by up to 5e-4 of the bounds
#: (W_v of condition 9.9e3 just outside a vertex: test_a_free_thruster_the_rows_would_...).
TOL_NEAR = TOL_GAUGE
_MISSING = object()


class _Declined(Exception):
    """Work ``FaultState.speculate`` leaves to the call: rows to build, a sign to settle."""


_LAYOUTS = {}


class Weighting:
    """W_v and what the certificate derives from it (shared by an allocator's fault states)."""

    __slots__ = ('W_v', 'Q', 'identity', 'cond', 'Q_lists', 'absQ_lists', 'sides', 'W_rows')


def weighting(W_v, cond=None):
    """Return the ``Weighting`` of W_v (Q = W_v^T W_v; inside Phi the certificate uses I)."""
    wt = Weighting()
    wt.W_v = np.asarray(W_v, dtype=float)
    # Q = W_v^T W_v in Python floats (no BLAS): the certificate rounds alike on every CPU.
    Wl = wt.W_v.tolist()
    wt.Q = np.array([[sum(Wl[k][r] * Wl[k][c] for k in range(3)) for c in range(3)]
                     for r in range(3)])
    wt.identity = bool(np.array_equal(wt.W_v, np.eye(3)))
    wt.cond = 1.0 if wt.identity else (
        float(np.linalg.cond(wt.W_v)) if cond is None else float(cond))
    eye = IDENTITY
    # W_v's rows as floats, for FaultState._signs (the outside certificate's settling).
    wt.W_rows = eye if wt.identity else Wl
    Ql = wt.Q.tolist()
    wt.Q_lists = {True: eye, False: Ql}
    wt.absQ_lists = {True: eye, False: [[abs(x) for x in r] for r in Ql]}
    # closed_form.batch_sets' sides: inside Phi (W_v = I), and outside with W_v unless I.
    wt.sides = tuple((plain, wt.Q_lists[plain], wt.absQ_lists[plain], 1.0 if plain else wt.cond)
                     for plain in ((True,) if wt.identity else (True, False)))
    return wt


def _layout(na):
    """Patterns and free sets of na thrusters (depend on na only, cached per process).

    (keys, index of each key, keys as an array, each key's free set, the free sets' masks, the
    free sets as a list.)
    """
    lay = _LAYOUTS.get(na)
    if lay is None:
        keys = list(itertools.product((0, 1, -1), repeat=na))
        K = np.array(keys, dtype=int).reshape(len(keys), na)
        free_id = ((K == 0) * (1 << np.arange(na))).sum(axis=1)
        masks = ((np.arange(1 << na)[:, None] >> np.arange(na)) & 1).astype(float)
        lay = (keys, {k: m for m, k in enumerate(keys)}, K, free_id, masks, free_id.tolist())
        _LAYOUTS[na] = lay
    return lay


class _AliveSet:
    """What a fault state takes from B for its alive thrusters (``_alive_set``)."""

    __slots__ = ('cols', 'B_rows', 'mask', 'row_sum', 'col_rows', 'spans')


def _alive_set(layout, alive):
    """Return the ``_AliveSet`` of the alive thrusters (cached per allocator)."""
    a = layout.alive_sets.get(alive)
    if a is None:
        a = layout.alive_sets[alive] = _AliveSet()
        a.cols = [layout.cols[i] for i in alive]
        a.B_rows = tuple(tuple(b[r] for b in a.cols) for r in range(3))
        a.mask = sum(1 << i for i in alive)
        # The max row sum of |B|: times the largest bound, the size of Phi.
        a.row_sum = max(sum(abs(x) for x in row) for row in a.B_rows) if alive else 0.0
        a.col_rows = [(b0, b1, b2, abs(b0), abs(b1), abs(b2)) for b0, b1, b2 in a.cols]
        # Per free set (bit j: the j-th alive thruster free), whether it spans R^3.
        bits = [1 << i for i in alive]
        a.spans = [layout.rank[sum(b for j, b in enumerate(bits) if f >> j & 1)] == 3
                   for f in range(1 << len(alive))]
    return a


def _facets(layout, alive):
    """Facet normals of Phi over the alive thrusters and their patterns (cached per allocator).

    Returns ([(normal, projections of the alive columns on it, their magnitudes, pair)],
    {+-(index + 1): the facet's pattern}): the generators of a facet free, the others toward
    its outward normal. The bounds do not enter, so a fault state only computes the facets'
    offsets.
    """
    out = layout.facets.get(alive)
    if out is None:
        pos = set(alive)
        rows, keys = [], {}
        for (i, j), nrm, proj in zip(layout.pairs, layout.normals, layout.proj):
            if i not in pos or j not in pos:
                continue
            pa = tuple(proj[k] for k in alive)
            rows.append((nrm, pa, tuple(abs(p) for p in pa), (i, j)))
            cut = 1e-12 * max(abs(p) for p in pa)
            key = tuple((1 if p > 0.0 else -1) if abs(p) > cut else 0 for p in pa)
            keys[len(rows)] = key
            keys[-len(rows)] = tuple(-k for k in key)
        out = layout.facets[alive] = (rows, keys)
    return out


class _FacetRows(dict):
    """Facet +-f's value n . tau / offset as (n, signed 1 / offset): warm_step's, per state.

    A row is computed when first asked for (``__missing__``), or all with the gauge
    (``FaultState._build_gauge``): outside Phi a warm call tests one facet, its own, and a
    fault estimate's state is mostly replaced before any call needs the gauge.
    """

    __slots__ = ('facets', 'mid', 'half')

    def __init__(self, facets, lo, hi):
        """Keep the alive set's facets (``_facets``) and the state's bounds about their middle."""
        super().__init__()
        self.facets = facets
        self.mid = [(a + b) * 0.5 for a, b in zip(lo, hi)]
        self.half = [(b - a) * 0.5 for a, b in zip(lo, hi)]

    def fill(self, which):
        """Compute the rows of facets ``which`` (indices f >= 1)."""
        facets, half, mid = self.facets, self.half, self.mid
        # Symmetric bounds (mid all 0.0): every shift is a sum of +-0.0 from 0.0, so +0.0.
        centred = not any(mid)
        for f in which:
            (n0, n1, n2), pa, apa, _ = facets[f - 1]
            h = shift = 0.0
            for a, r in zip(apa, half):
                h += a * r
            if not centred:
                for p, m in zip(pa, mid):
                    shift += p * m
            self[f] = (n0, n1, n2, 1.0 / (h + shift))
            self[-f] = (n0, n1, n2, -(1.0 / (h - shift)))

    def __missing__(self, f):
        if f == 0 or abs(f) > len(self.facets):
            raise KeyError(f)
        self.fill((abs(f),))
        return self[f]


def _pinv(U, sv, Vt, rank):
    """Batched pseudoinverse from an SVD, singular values past ``rank`` treated as zero."""
    k = sv.shape[1]
    keep = np.arange(k)[None, :] < rank[:, None]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    return np.transpose(Vt[:, :k, :], (0, 2, 1)) * inv[:, None, :] @ \
        np.transpose(U[:, :, :k], (0, 2, 1))


class FaultState:
    """Everything the hybrid method needs for one fault state, built once (eq. 13, 17-20, 22-23).

    ``B`` is 3 x n (rows normalised), ``fault_bounds`` the n bounds s_i (<= DEAD_BOUND means
    dead: the thruster and its column are removed, section 3.4), ``u_min``/``u_max`` the healthy
    bounds, ``W_v`` a 3 x 3 weighting (or its ``Weighting``), ``epsilon`` the eq. 15 weight.
    Raises ValueError when a set of free columns is too ill-conditioned for the certificate
    (see COND_MAX).
    """

    #: Primal-dual active-set updates tried from each seed pattern before the iteration.
    PDAS_STEPS = 8
    #: Patterns warm_step's local search certifies at most before it hands over to solve.
    LOCAL_STEPS = 6

    def __init__(self, B, fault_bounds, u_min, u_max, W_v, epsilon, compiled=True,
                 layout=None, wv_cond=None):
        B = np.asarray(B, dtype=float)
        s_all = fault_bounds.tolist() if hasattr(fault_bounds, 'tolist') else \
            [float(x) for x in fault_bounds]
        self.n = B.shape[1]
        self.layout = layout = layout or Layout(B, RANK_CUT)
        self.alive = tuple(i for i, x in enumerate(s_all) if x > DEAD_BOUND)
        al = list(self.alive)
        na = len(al)
        aset = _alive_set(layout, self.alive)
        self._B, self._s_all, self._u_box = B, s_all, (u_min, u_max)
        sa = [s_all[i] for i in al]
        u_min = u_min.tolist() if hasattr(u_min, 'tolist') else list(u_min)
        u_max = u_max.tolist() if hasattr(u_max, 'tolist') else list(u_max)
        self.lo = tuple(x * u_min[i] for x, i in zip(sa, al))
        self.hi = tuple(x * u_max[i] for x, i in zip(sa, al))
        self._w = [1.0 + 2.0 * (1.0 / x - 1.0) for x in sa]             # eq. 22-23
        self._cols = aset.cols
        w_shared = weighting(W_v, wv_cond) if not isinstance(W_v, Weighting) else W_v
        self.W_v, self.Q = w_shared.W_v, w_shared.Q
        self._identity_W, self._wv_cond = w_shared.identity, w_shared.cond
        self._Q, self._absQ = w_shared.Q_lists, w_shared.absQ_lists
        self.epsilon = float(epsilon)
        self.dead = na < self.n
        self.B_rows = aset.B_rows
        # Rank 3 (below): the gauge of Phi, built when a call first needs it (_gauge_fn).
        self.has_gauge = False
        self.free_key = (0,) * na
        self.compiled = bool(compiled)
        self._patterns_in = {}
        self._spans = aset.spans
        # With W_v = I the rows outside Phi are those inside (same maps, same rel): one cache.
        self._patterns_out = self._patterns_in if self._identity_W else {}
        # Patterns whose neighbourhood prepare() has built, per rows side (shared as above).
        self._prepared_in = set()
        self._prepared_out = self._prepared_in if self._identity_W else set()
        # (key, rows side) -> where prepare() goes on around key (a generator, _around).
        self._cursors = {}
        # The thread speculate() runs in, else None: allocators sharing this state
        # (with_options) may allocate in other threads meanwhile, and nothing declines there.
        self._speculating = None
        self._batch = {}
        self._sets = {}                 # none to compute with no thruster alive (see below)
        self._svd = None
        self._fp = None
        # Ascending: inserting each dead thruster's 0 at its index leaves the others in place.
        self._dead_idx = tuple(i for i in range(self.n) if i not in al)
        if na == 0:
            self.gauge = self._gauge_fn = None
            self.rank = 0
            self.extent = 0.0
            self.off_rows = tuple(tuple(r) for r in np.eye(3).tolist())
            return
        lay = _layout(na)
        self._keys, self._index, self._keys_arr = lay[:3]
        self.rank = layout.rank[aset.mask]
        # The size of Phi (max row sum of |B| times the largest bound): the scale of a residual.
        self.extent = aset.row_sum * max(max(-x for x in self.lo), max(self.hi))
        # Conditioning: the healthy B passed (Layout, at construction); the fault weights scale
        # columns by w_i^-1/2, which multiplies a set's condition by at most sqrt(w_max/w_min).
        # Only when that bound passes COND_MAX is the exact (SVD) check needed; it may refuse.
        self._w_ratio = math.sqrt(max(self._w) / min(self._w))
        if layout.max_cond * self._w_ratio > COND_MAX:
            self._batch_svd()
        self._w_of = dict(zip(al, self._w))
        # A free set's maps (pattern_rows takes them; outside Phi a W_v other than I has maps
        # of its own): by the scalar closed form when the set is first met, until build_sets()
        # has computed every set's at once (closed_form.batch_sets, NumPy element-wise: the
        # same bits). The state is in force at once for a fault estimate that changes every
        # cycle, where one call meets a few sets; a state that stays pays the batch once,
        # and a pattern met for the first time then costs only its own rows.
        self._free_id = lay[5]
        self._set_maps = {}
        # Per set one flat row of maps (codegen 'rows' layout), listed as Python floats when
        # the set is first met (listing all 2^n at build would cost a fault estimate more).
        self._sets = None
        self._sets_args = (layout, self.alive, self._w, w_shared.sides, lay[4], REL)
        rows = []
        for col, w, lo, hi in zip(aset.col_rows, self._w, self.lo, self.hi):
            rows += col
            rows += (w, lo, hi)
        self._state_rows = tuple(rows)
        self._rows_fn = codegen.compiled('rows', na) if compiled else _rows_plain
        # Steps 1-2 (eq. 13), the pseudoinverse: built when a call first needs it
        # (_pinv_fn) where no refusal can come of it (rank 3, the conditioning bound above
        # passed: the scalar closed form), else now.
        self._pinv_c = None
        if not (self.rank == 3 and layout.max_cond * self._w_ratio <= COND_MAX):
            self._build_pinv()
        self._step_fn = codegen.compiled('step', na) if compiled else codegen.step_plain
        self._step_in_fn = codegen.compiled('step_in', na) if compiled else codegen.step_in_plain
        # Outside Phi (the W_v rows): a sign left unresolved by the rows is settled (_settle).
        self._step_out_fn = codegen.compiled('step_out', na) if compiled else \
            codegen.step_out_plain
        self._W_rows = w_shared.W_rows
        # Outside range(B) means outside Phi: orthonormal normals of range(B) when B lost rank.
        if self.rank < 3:
            self.gauge = self._gauge_fn = None
            U_svd = np.linalg.svd(np.array(self.B_rows))[0]
            self.off_rows = tuple(tuple(U_svd[:, k].tolist()) for k in range(self.rank, 3))
        else:
            self.off_rows = ()
            self.has_gauge = True
            # The gauge when a call first needs it (_gauge_fn); the facets' patterns, and
            # each facet's row as warm_step reads it (_FacetRows), before that.
            facets = _facets(layout, self.alive)
            self._facet_rows = _FacetRows(facets[0], self.lo, self.hi)
            self.facet_keys = facets[1]
            self._gauge_c = None

    # What a state builds when a call first needs it, or never: a fault estimate's state is
    # mostly replaced before any call needs the pseudoinverse or the gauge (a warm pattern
    # certified, warm_step, needs neither). These methods stand in for the generated
    # functions until then (the instance attribute the build sets shadows each). A call
    # passes the rows (None until built), read after the function; a build sets the rows
    # before the function, so whoever finds the function finds its rows, and a stand-in
    # asks for the function too (another thread may be between the two: with_options).
    # Kept on the class, not bound on the instance: a bound method there would be a
    # reference cycle, and a replaced state would wait for the cyclic collector (tested);
    # nor __getattr__, which would stop CPython specializing every attribute read of the
    # class (4 times slower in 3.11).
    def _pinv_fn(self, t0, t1, t2, tn, c):
        """Stand in for the pseudoinverse function until its rows are built (``_build_pinv``)."""
        fn = self.__dict__.get('_pinv_fn')
        if fn is None:
            self._build_pinv()
            fn = self.__dict__['_pinv_fn']
        return fn(t0, t1, t2, tn, self._pinv_c)

    def _gauge_fn(self, t0, t1, t2, c):
        """Stand in for the gauge function until its rows are built (``_build_gauge``)."""
        fn = self.__dict__.get('_gauge_fn')
        if fn is None:
            self._build_gauge()
            fn = self.__dict__['_gauge_fn']
        return fn(t0, t1, t2, self._gauge_c)

    def gauge(self, t0, t1, t2):
        """Return (gauge of tau, its facet) (``codegen`` 'gauge'); a state of rank < 3 has None."""
        return self._gauge_fn(t0, t1, t2, self._gauge_c)

    def _build_pinv(self):
        """Compute the pseudoinverse step's rows (eq. 13): the all-free pattern's closed form."""
        na = len(self.alive)
        entry = self._maps_of(True, (1 << na) - 1) if self.rank == 3 else None
        if entry is not None:
            c = self.coefficients(self.free_key, True)
            P = [c[j * ROW:j * ROW + 3] for j in range(na)]
            rel = entry[1]                              # _rel of the set, from the batch
        else:
            C_in = self.batch_side(True)
            P = C_in[self._index[self.free_key], :, 0:3].tolist()
            rel = self._batch_rel_free
        self._P = P
        # B short of rank: tau off range(B) is never reached, so the all-free solution the
        # pseudoinverse step returns when feasible is a least-squares one, and it must be W_v's
        # (the W_v = I rows' is the optimum of another problem: the rows scaled to 1).
        Pu = P if self.rank == 3 or self._identity_W else \
            self.batch_side(False)[self._index[self.free_key], :, 0:3].tolist()
        pc = []
        for j in range(na):
            row = Pu[j]
            pc += [row[0], row[1], row[2], rel * (abs(row[0]) + abs(row[1]) + abs(row[2])),
                   self.lo[j], self.hi[j]]
        self._pinv_c = tuple(pc)
        self._pinv_fn = codegen.compiled('pseudoinverse', na) if self.compiled else \
            codegen.pseudoinverse_plain

    @property
    def P(self):
        """Return the weighted pseudoinverse (eq. 13) over the alive thrusters, normalised rows."""
        if '_pinv_fn' not in self.__dict__:
            self._build_pinv()
        return np.array(self._P, dtype=float).reshape(len(self.alive), 3)

    @property
    def B_alive(self):
        """Return the alive columns of B (normalised rows), 3 x n_alive."""
        return np.array(self.B_rows).reshape(3, len(self.alive))

    @property
    def w_alive(self):
        """Return the weights w_i of the alive thrusters (eq. 22-23)."""
        return np.array(self._w)

    def _rel(self, mask, nfree, inside):
        """Round-off factor of a free set solved by closed_form (normal equations: cond^2).

        Its own condition: with three or more free columns that of B_F W_F^-1/2 (bounded by
        ``cond_bound``: the set's weights only); short of R^3 the closed form and the gradient
        do not depend on the weights (``ls_set_maps``), so that of B_F, times W_v's outside
        Phi: its normal matrix B_F^T Q B_F is formed with Q = W_v^T W_v, whose entries carry
        cond(W_v)^2 eps of its least eigenvalue. Near dPhi a sign within this allowance is
        left unresolved and settled from the residual (``_settle``).
        """
        if nfree < 3:
            kappa = self.layout.cond[mask]
            if not inside:
                kappa *= self._wv_cond
        else:
            kappa = cond_bound(self.layout, mask, self._w_of)
        kappa = max(1.0, kappa)
        return REL * (kappa * kappa)

    def _python_ok(self, key, inside):
        """Return the free set's mask when closed_form may solve ``key``, else None."""
        al = self.alive
        mask = 0
        nfree = 0
        for j, k in enumerate(key):
            if k == 0:
                mask |= 1 << al[j]
                nfree += 1
        rank = self.layout.rank[mask]
        if rank != min(nfree, 3):
            return None
        kappa = cond_bound(self.layout, mask, self._w_of) if nfree else 1.0
        if nfree < 3 and not inside:
            kappa *= self._wv_cond
        return (mask, nfree) if kappa <= PY_COND_MAX else None

    def _build_fp(self):
        """Step 3's matrices (eq. 16-20) with Q2 = W: both steps minimise the same cost."""
        Ba, wa, eps = self.B_alive, self.w_alive, self.epsilon
        na = len(self.alive)
        H = (1.0 - eps) * Ba.T @ self.Q @ Ba + eps * np.diag(wa)
        eta = 1.0 / np.linalg.norm(H, 2)
        self._fp = (eta, tuple(tuple(r) for r in ((1.0 - eps) * eta * Ba.T @ self.Q).tolist()),
                    tuple(tuple(r) for r in (eta * H - np.eye(na)).tolist()))

    def batch(self):
        """Return (C_in, C_out): every pattern's rows at once (NumPy, cached)."""
        return self.batch_side(True), self.batch_side(False)

    def batch_side(self, inside):
        """Return C, the rows of every pattern for one side of Phi (NumPy, cached).

        Each side is built when first needed: the exhaustive step and a pattern closed_form
        cannot solve need one side, and outside Phi with a W_v other than I the two differ.
        """
        side = self._batch.get(inside)
        if side is None:
            svd = self._batch_svd()
            if inside or self._identity_W:
                # Inside Phi the optimum has zero residual whatever W_v, so the certificate
                # there uses W_v = I (its tests then cannot be fooled by a small weight).
                side, _, self._batch_rel_free = self._pattern_arrays(np.eye(3), svd)
                self._batch[True] = side
                if self._identity_W:
                    self._batch[False] = side
            else:
                self._batch[False] = side = self._pattern_arrays(self.W_v, svd)[0]
        return side

    # -- construction ------------------------------------------------------------------------
    def _batch_svd(self):
        """SVD of every free set (columns scaled by W^-1/2), cached; refuses ill-conditioning."""
        if self._svd is not None:
            return self._svd
        na = len(self.alive)
        Ba, w = self.B_alive, self.w_alive
        keys, index, Kk, free_id, masks = _layout(na)[:5]
        isw = 1.0 / np.sqrt(w)
        A = Ba[None, :, :] * (masks * isw)[:, None, :]              # (S, 3, na): B_F W^-1/2
        U, sv, Vt = np.linalg.svd(A)
        smax = sv[:, :1]
        rank = (sv > RANK_CUT * np.where(smax > 0.0, smax, np.inf)).sum(axis=1)
        kept = np.where(np.arange(sv.shape[1])[None, :] < rank[:, None], sv, np.inf)
        cond = smax[:, 0] / np.where(rank > 0, kept.min(axis=1), 1.0)
        bad = np.flatnonzero(cond > COND_MAX)
        if len(bad):
            j = int(bad[np.argmax(cond[bad])])
            cols = [self.alive[i] for i in range(na) if masks[j, i]]
            raise ValueError(
                f'thrusters {cols} (columns of B scaled by the fault weights) have condition '
                f'number {cond[j]:.3g} > {COND_MAX:g}: nearly but not exactly dependent, so no '
                'exact allocation is possible in double precision')
        pA = _pinv(U, sv, Vt, rank)                                  # (S, na, 3)
        full = rank == 3
        self._svd = (A, pA, rank, full, cond, isw)
        return self._svd

    def _pattern_arrays(self, W_v, svd):
        """Return (C, P, rel of the all-free set) for stage-1 weighting W_v."""
        Ba, w = self.B_alive, self.w_alive
        lo, hi = np.array(self.lo), np.array(self.hi)
        keys, index, Kk, free_id, masks = _layout(len(self.alive))[:5]
        A, pA, rank, full, cond, isw = svd
        Q = W_v.T @ W_v
        if not np.array_equal(W_v, np.eye(3)):  # noqa: SIM108
            # Short of full rank the free set only reaches a subspace: the W_v least-squares
            # solution; with full rank (tau reached exactly) W_v drops out, so it is not used.
            LA = W_v[None] @ A
            U2, sv2, Vt2 = np.linalg.svd(LA)
            pLA = _pinv(U2, sv2, Vt2, rank) @ W_v
            pA_ls = np.where(full[:, None, None], pA, pLA)
            kept2 = np.where(np.arange(sv2.shape[1])[None, :] < rank[:, None], sv2, np.inf)
            cond2 = sv2[:, 0] / np.where(rank > 0, kept2.min(axis=1), 1.0)
            cond = np.where(full, cond, np.maximum(cond, cond2))
        else:
            pA_ls = pA
        rel = REL * np.maximum(1.0, cond)                            # (S,) per free set
        K = isw[None, :, None] * pA_ls                               # (S, na, 3): uf = K t'
        R = Ba[None] @ K - np.eye(3)[None]                           # residual map
        R[full] = 0.0                                                # exact when rank 3
        # Stage-2 multiplier of the equality: A^T nu = -W^1/2 uf (consistent, see module doc).
        E = -np.transpose(pA, (0, 2, 1)) * np.sqrt(w)[None, None, :]  # (S, 3, na)
        aB, aK, aQ = np.abs(Ba), np.abs(K), np.abs(Q)
        GS = Ba.T[None] @ Q @ R                                      # (S, na, 3): b_i^T Q r
        GSa = aB.T[None] @ aQ @ (aB[None] @ aK + np.eye(3)[None])
        MS = Ba.T[None] @ E @ K                                      # b_i^T nu per unit t'
        MSa = aB.T[None] @ np.abs(E) @ aK
        sig = Kk.astype(float)                                       # (P, na)
        bnd = np.where(Kk > 0, hi, np.where(Kk < 0, lo, 0.0))
        t_fix = bnd @ Ba.T                                           # (P, 3)
        tfa = np.abs(bnd) @ aB.T
        Kp, Kpa = K[free_id], aK[free_id]
        Gp, Gpa = sig[:, :, None] * GS[free_id], GSa[free_id]
        Mp, Mpa = sig[:, :, None] * MS[free_id], MSa[free_id]
        free = (Kk == 0)[:, :, None]
        relp = rel[free_id][:, None]
        C = np.empty((len(keys), len(self.alive), ROW))
        C[..., 0:3] = np.where(free, Kp, Gp)
        C[..., 3] = -np.einsum('pij,pj->pi', C[..., 0:3], t_fix)
        r1a = np.where(free, Kpa, Gpa)
        C[..., 4] = relp * r1a.sum(axis=2)
        C[..., 5] = relp * np.einsum('pij,pj->pi', r1a, tfa)
        C[..., 6:9] = Mp
        wb = w * np.abs(bnd)
        C[..., 9] = wb - np.einsum('pij,pj->pi', Mp, t_fix)
        C[..., 10] = relp * Mpa.sum(axis=2)
        C[..., 11] = relp * (np.einsum('pij,pj->pi', Mpa, tfa) + wb)
        C[..., 12] = lo
        C[..., 13] = hi
        return C, K[-1], float(rel[-1])

    def _build_gauge(self):
        """Gauge rows of Phi about its centre c = B (lo + hi) / 2 (geometry.zonotope_facets)."""
        na = len(self.alive)
        facets = _facets(self.layout, self.alive)
        fr = self._facet_rows
        m = len(facets[0])
        fr.fill([f for f in range(1, m + 1) if f not in fr])
        rows = []
        for f in range(1, m + 1):
            # The facet's row as warm_step reads it, its opposite's offset unsigned (exact).
            n0, n1, n2, kp = fr[f]
            rows += (n0, n1, n2, kp, -fr[-f][3])
        nf = na * (na - 1) // 2
        rows += [0.0] * (5 * nf - len(rows))
        self._gauge_c = tuple(rows)
        self._gauge_fn = codegen.compiled('gauge', nf) if self.compiled else codegen.gauge_plain

    # -- per call ----------------------------------------------------------------------------
    def pseudoinverse(self, t0, t1, t2, tn):
        """Return (u clipped to the bounds, feasible, its pattern) of eq. 13 (alive thrusters)."""
        return self._pinv_fn(t0, t1, t2, tn, self._pinv_c)

    def coefficients(self, key, inside=True):
        """Return the flat coefficient tuple of pattern ``key`` (see codegen), cached.

        ``inside``: tau is in Phi (the stage-1 rows with W_v = I) or not (with W_v). The rows
        are ``closed_form.pattern_rows`` of the free set's maps (``_maps_of``: the scalar
        closed form, or the state's batch once built), or for a free set it does not solve the
        SVD batch's.
        """
        cache = self._patterns_in if inside else self._patterns_out
        c = cache.get(key)
        if c is None:
            if self._speculating is not None:
                self._decline()
            k = self._index[key]
            entry = self._maps_of(inside or self._identity_W, self._free_id[k])
            if entry is not None:
                c = self._rows_fn(key, entry[0], self._state_rows, entry[1])
            else:
                c = tuple(self.batch_side(inside)[k].ravel().tolist())
            cache[key] = c
        return c

    def _maps_of(self, side, f):
        """Return (flat maps, rel) of free set ``f`` (local mask), or None (the SVD's)."""
        entry = self._set_maps.get((side, f), _MISSING)
        if entry is _MISSING:
            if self._sets is None:
                entry = self._scalar_set(side, f)
            else:
                flat, ok, rel = self._sets[side]
                entry = (flat[f].tolist(), float(rel[f])) if ok[f] else None
            self._set_maps[(side, f)] = entry
        return entry

    def _scalar_set(self, side, f):
        """Return ``_maps_of``'s entry of free set ``f`` by the scalar closed form.

        The flat row ``batch_sets`` lists per thruster (12 floats: the closed-form or stage-1
        gradient row and its magnitude, the stage-2 multiplier row and its magnitude, +0.0 on
        a free thruster), from ``_scalar_maps``: the same bits (tested).
        """
        key = tuple(0 if f >> j & 1 else 1 for j in range(len(self.alive)))
        got = self._scalar_maps(key, side)
        if got is None:
            return None
        (K, Ka, G, Ga, M, Ma), rel = got
        flat = []
        for i in range(len(key)):
            if i in K:
                flat += K[i]
                flat += Ka[i]
                flat += _ZEROS6
            else:
                flat += G[i]
                flat += Ga[i]
                flat += M[i]
                flat += Ma[i]
        return flat, rel

    @property
    def sets_built(self):
        """Return whether every free set's maps are computed (``build_sets``)."""
        return self._sets is not None

    def build_sets(self):
        """Compute every free set's maps at once (closed_form.batch_sets); return True if new.

        Idle work (``HybridAllocator.prepare``, once the state has stayed in force): a free
        set first met after it costs a slice of the batch (about 1 us) instead of the scalar
        closed form (12-35 us at n = 4..6), for the same bits.
        """
        if self._sets is not None:
            return False
        self._sets = batch_sets(*self._sets_args)
        return True

    def _scalar_maps(self, key, inside):
        """Return (maps, rel) of ``key``'s free set by the scalar closed form, or None."""
        ok = self._python_ok(key, inside)
        if ok is None:
            return None
        mask, nfree = ok
        plain = inside or self._identity_W
        if nfree < 3:
            # Weight-free part shared by every fault state of the allocator.
            shared = self.layout.ls_cache
            ls = shared.get((mask, plain))
            if ls is None:
                ls = shared[(mask, plain)] = ls_set_maps(
                    self.layout.members[mask], self.layout.cols, self._Q[plain],
                    self._absQ[plain])
            maps = ls_state_maps(ls, self._w_of, self.alive)
        else:
            free = [j for j, k in enumerate(key) if k == 0]
            maps = free_set_maps(free, self._cols, self._w, self._absQ[plain])
        return maps, self._rel(mask, nfree, inside)

    def python_rows(self, key, inside=True):
        """Return pattern ``key``'s rows by the scalar closed form alone, or None (SVD's).

        The maps from ``free_set_maps`` / ``ls_state_maps`` for this one set: the definition
        of what ``batch_sets`` computes for every set at once (the same bits: tested).
        """
        entry = self._scalar_maps(key, inside)
        if entry is None:
            return None
        return tuple(pattern_rows(key, self._cols, self._w, self.lo, self.hi, *entry))

    def rows_built(self):
        """Return how many patterns' rows this state holds (one cache when W_v = I)."""
        return len(self._patterns_in) + (0 if self._patterns_out is self._patterns_in
                                         else len(self._patterns_out))

    def prepare(self, key, inside, budget, warm=None, last=None):
        """Build the rows of the patterns around ``key`` not built yet; return how many.

        Idle work (``HybridAllocator.prepare``): a pattern met for the first time pays its
        rows inside the call (3-10 us each). A smooth command leaves ``key`` for a pattern
        that differs in one thruster; one that crosses the boundary of Phi needs ``key``'s
        patterns on the other rows side (``inside``: the W_v = I rows, else the W_v ones),
        and the full update it then takes goes through patterns that differ in two. So they
        are built in that order (see ``_around``), at most ``budget`` per call, resumed where
        the last call for ``key`` stopped; ``key`` is marked done once none is left. Patterns
        whose free set only the SVD batch solves are left alone (that batch is built when a
        call needs it, not ahead). What a call returns does not change, only when the rows
        are computed. Given the warm start with key (``warm``, as warm_step takes it) and the
        tau of an earlier one (``last``), the patterns ``_predict`` names go first.
        """
        side = inside or self._identity_W
        done = self._prepared_in if inside else self._prepared_out
        # The budget is tested after each build (a candidate taken from the cursor is built):
        # none at all is refused here, or the loop below would never stop short.
        if not key or key in done or budget < 1:
            return 0
        cursors = self._cursors
        around = cursors.get((key, side))
        if around is None:
            ahead = self._predict(warm, last)
            if ahead is _MISSING:
                # No motion of tau to go by (a first call, a fault change's re-warm): this
                # call builds in the plain order, the next starts the cursor with a motion.
                around = _around(key, inside, not self._identity_W)
            else:
                around = cursors[(key, side)] = _around(key, inside, not self._identity_W,
                                                        ahead)
        caches = (self._patterns_out, self._patterns_in)
        maps_of, free_id, index = self._maps_of, self._free_id, self._index
        identity = self._identity_W
        built = 0
        for cand, cand_inside in around:
            if cand in caches[cand_inside] or \
                    maps_of(cand_inside or identity, free_id[index[cand]]) is None:
                continue
            self.coefficients(cand, cand_inside)
            built += 1
            if built == budget:
                return built
        done.add(key)
        cursors.pop((key, side), None)
        return built

    def _predict(self, warm, last):
        """Return the update the warm pattern's step proposes a few calls ahead, or None.

        tau's motion from ``last`` to the warm call's, extrapolated PREDICT times: the first
        proposal met names the thrusters a smooth command changes next, a crossing of dPhi
        included (the patterns prepare then builds first, on both rows sides). None: the
        pattern holds that far, or its rows are not at hand; ``_MISSING``: no motion known.
        """
        if warm is None or last is None:
            return _MISSING
        c = warm[4]
        t0, t1, t2 = warm[6], warm[7], warm[8]
        d0, d1, d2 = t0 - last[0], t1 - last[1], t2 - last[2]
        if not (d0 or d1 or d2):
            return _MISSING
        if c is None:
            return None
        step = self._step_fn if warm[2] else self._step_in_fn
        for k in PREDICT:
            a0, a1, a2 = t0 + k * d0, t1 + k * d1, t2 + k * d2
            out = step(a0, a1, a2, max(abs(a0), abs(a1), abs(a2)), warm[1], c)
            if out.__class__ is not list:
                return out
        return None

    def speculate(self, warm, last):
        """Certify one call ahead: the pattern the next call moves to, or None (a hint).

        Idle work (``HybridAllocator.prepare``). tau's last motion, from ``last`` to the warm
        call's, extrapolated once: where the warm pattern fails there, ``warm_step``'s
        certificate (a pattern other than the warm one) is the hint, (key, inside, c, f)
        as warm_step returns it. The next call tries it as soon as the warm pattern fails
        (``_hinted``), before any search: along a smooth command it is the next call's
        optimum (577 of the 581 pattern changes of bench_allocation's long trajectory at
        n = 6), so such a call costs two steps, not a search and the gauge. A hint is only
        an order of trying: it holds only if its own certificate holds for the next tau.
        No rows are built here (``prepare``'s budget builds them) and no sign is settled
        (``_settle``: exact arithmetic, up to milliseconds near dPhi): a certificate that
        needs either gives no hint.
        """
        if warm is None or last is None:
            return None
        t0, t1, t2 = warm[6], warm[7], warm[8]
        a0, a1, a2 = 2.0 * t0 - last[0], 2.0 * t1 - last[1], 2.0 * t2 - last[2]
        if a0 == t0 and a1 == t1 and a2 == t2:
            return None
        self._speculating = threading.get_ident()
        try:
            got = self.warm_step(a0, a1, a2, max(abs(a0), abs(a1), abs(a2)), warm)
        except _Declined:
            return None
        finally:
            self._speculating = None
        if got[0] is None or got[1] == warm[1]:
            return None
        return got[1:]

    def _decline(self):
        """Raise _Declined in the thread ``speculate`` runs in (its work, see there)."""
        if self._speculating == threading.get_ident():
            raise _Declined

    def _hinted(self, t0, t1, t2, tn, hint):
        """Certify ``speculate``'s pattern for this tau: warm_step's 5-tuple, or None.

        The certificates are warm_step's own: inside, step_in's (the hint's free set spans
        R^3: warm_step certified it so), which puts tau in Phi; outside, the hint's facet
        proving tau clearly outside, then step_out's, a sign left unresolved settled.
        """
        key, inside, c, f = hint
        if inside:
            out = self._step_in_fn(t0, t1, t2, tn, key, c)
            return (out, key, True, c, None) if out.__class__ is list else None
        n0, n1, n2, k = self._facet_rows[f]
        if (n0 * t0 + n1 * t1 + n2 * t2) * k > 1.0 + TOL_NEAR:
            out = self._step_out(t0, t1, t2, tn, key, c)
            if out.__class__ is list:
                return out, key, False, c, f
        return None

    def _step_out(self, t0, t1, t2, tn, key, c):
        """step_out on the W_v rows, a test left unresolved settled (``_settle``)."""
        out = self._step_out_fn(t0, t1, t2, tn, key, c)
        return self._settle(t0, t1, t2, tn, key, c) if out is None else out

    def _step_inner(self, t0, t1, t2, tn, key, c):
        """step_out on the W_v = I rows (inside Phi or on dPhi), settled as ``_step_out``.

        Unless step's u reproduces tau (``reproduces``): inside Phi the optimum leaves no
        residual, so a pattern whose u leaves none either (to round-off) passed its stage-1
        test, and what the rows left unresolved cost u no more than round-off. That is the
        common case on dPhi (the scaling mode puts tau there), where every gradient is
        round-off's, and costs ~2 us where settling costs ~0.1 ms. step's update (the
        multipliers deciding the signs) is taken as it is: only a certificate is answered
        for, and an update that the residual would not have made costs steps, not the u.
        """
        out = self._step_out_fn(t0, t1, t2, tn, key, c)
        if out is not None:
            return out
        out = self._step_fn(t0, t1, t2, tn, key, c)
        if out.__class__ is tuple or self.reproduces(out, t0, t1, t2, tn):
            return out
        return self._settle(t0, t1, t2, tn, key, c, True)

    def _settle(self, t0, t1, t2, tn, key, c, inner=False):
        """Step ``key`` with the tests its rows left unresolved settled from the residual.

        step_out's None: a test lay within the rows' round-off allowance (REL kappa^2 of the
        terms, for the closed form). Two kinds, each far from round-off in the answer:
        - A saturated thruster's gradient g, not zero: the stage-2 multiplier would decide.
          Near dPhi every gradient is of the residual's size, and with an ill-conditioned W_v
          or B a pattern whose gradient has the wrong sign passed there, far from the optimum
          in u, and the optimum's own failed (test_just_beyond_the_near_band_...,
          test_a_sign_the_rows_leave_...). ``_signs`` recomputes every saturated thruster's
          sign accurately.
        - A free thruster past its bound by no more than its allowance, which the rows would
          clip: the others then stay where that thruster's overshoot put them, and u misses
          the optimum's residual (test_a_free_thruster_the_rows_would_clip_...).
          ``_free_values`` recomputes the free thrusters accurately.
        The step rule (``step``) then runs on rows whose gradients are those signs (+1 wrong,
        -1 right, 0 tied: the multiplier decides) and whose free thrusters are those values,
        each with its own allowance: u (a list) or the update (a tuple). A u it certifies
        with a free thruster those values put past its bound goes to ``_unclipped``, which
        may answer with the pattern that saturates it instead. ``inner``: the W_v = I rows
        (inside Phi), else those of W_v. Declined while ``speculate`` runs.
        """
        if self._speculating is not None:
            self._decline()
        rows = list(c)
        # Inside Phi settling follows a u that does not reproduce tau (_step_inner): decide.
        for i, sign in self._signs(key, t0, t1, t2, inner, inner).items():
            rows[ROW * i:ROW * i + 6] = (0.0, 0.0, 0.0, float(sign), 0.0, 0.0)
        lo, hi = self.lo, self.hi
        values = {}
        for j, k in enumerate(key):
            if k == 0:
                o = ROW * j
                v = c[o] * t0 + c[o + 1] * t1 + c[o + 2] * t2 + c[o + 3]
                if v > hi[j] or v < lo[j]:
                    values = self._free_values(key, t0, t1, t2, inner)
                    for f, (x, e) in values.items():
                        rows[ROW * f:ROW * f + 6] = (0.0, 0.0, 0.0, x, 0.0, e)
                    break
        out = self._step_fn(t0, t1, t2, tn, key, tuple(rows))
        if out.__class__ is list and values:
            return self._unclipped(key, values, out, t0, t1, t2, tn, inner)
        return out

    def _unclipped(self, key, values, u, t0, t1, t2, tn, inner):
        """Return u, or the pattern with ``key``'s clipped thrusters saturated if it does better.

        ``values`` (``_free_values``) certified ``key``'s u with a free thruster past its bound
        within its round-off e_j, clipped. Its allowance can be far above its actual error
        (~100 times, r8 review: a free set of condition 7e4): the thruster may truly be past
        its bound, and clipping it leaves the others where its overshoot put them, a residual
        of |b_j| times the overshoot (test_inside_phi_a_clip_within_...). The pattern with it
        saturated (``_accurate_u``) is then judged by the residual each u has (``_residual``,
        accurate for the u it returns): when it does better beyond the round-off of a
        residual of tau's size (not of the closed forms, whose bound e_j is the one in
        doubt; a win by round-off only costs a step), the step goes to it (the update, a
        tuple: its own certificate follows, and other thrusters may change after it,
        test_make_fuzz_cases_warm_and_cold_...); a tie is left to the certified u (stage
        2's optimum). Should the two alternate, the search's cycle exit and the exhaustive
        step decide (its ties prefer a u that needed no clip).
        """
        lo, hi = self.lo, self.hi
        alt = list(key)
        for j, (x, _) in values.items():
            if x > hi[j] or x < lo[j]:
                alt[j] = 1 if x > hi[j] else -1
        if alt == list(key):
            return u
        got = self._accurate_u(tuple(alt), t0, t1, t2, tn, inner)
        if got is None:
            # Saturating it puts another free thruster past its bound: u has not been shown
            # to do as well, and the search goes on from there (make fuzz seed 39110).
            return tuple(alt)
        W = IDENTITY if inner else self._W_rows
        tie = REL * (tn + self.extent) * math.sqrt(sum(x * x for row in W for x in row))
        if self._residual(got[0], t0, t1, t2, inner) + tie < self._residual(u, t0, t1, t2, inner):
            return tuple(alt)
        return u

    def _residual_parts(self, key, t0, t1, t2, inner):
        """Return what _signs and _free_values share: (free, mask, c, mag, W, kappa).

        c = tau less the saturated columns at their bounds (math.fsum), mag its terms' size,
        W the rows' metric (I inside Phi, else W_v), kappa its condition times that of the
        independent free columns ``free`` (``_independent``; their global ``mask``).
        """
        cols, lo, hi = self._cols, self.lo, self.hi
        free, mask = self._independent(key)
        fixed = [(i, hi[i] if k > 0 else lo[i]) for i, k in enumerate(key) if k]
        tau = (t0, t1, t2)
        c = [math.fsum([tau[r]] + [-cols[i][r] * v for i, v in fixed]) for r in range(3)]
        mag = math.sqrt(sum((abs(tau[r]) + sum(abs(cols[i][r] * v) for i, v in fixed)) ** 2
                            for r in range(3)))
        W = IDENTITY if inner else self._W_rows
        kappa = (self.layout.cond[mask] if free else 1.0) * (1.0 if inner else self._wv_cond)
        return free, mask, c, mag, W, max(1.0, kappa)

    def _signs(self, key, t0, t1, t2, inner=False, decide=False):
        """Return {i: sign} of the signed stage-1 gradient of ``key``'s saturated thrusters.

        +1 the wrong sign (thruster i is to be freed), -1 the right one, 0 exactly zero.

        Not from the pattern's rows (a linear map whose coefficients carry REL kappa^2 of
        their terms) but from the residual itself: r = W c less its projection on W B_F
        (``_residual_parts``) by modified Gram-Schmidt, twice; the gradient of thruster i is
        -(W b_i) . r, signed k_i, and exactly zero for a b_i in B_F's span (Layout's rank,
        the rows' own judgement of dependence). Its round-off is ~ eps kappa |W b_i| |W| |c|,
        so a sign counts beyond REL kappa times that. One within it: outside Phi decided by
        ``_exact_gradients``; inside (``inner``) it is zero, since there the optimum leaves
        no residual and one of round-off's size is none, unless ``decide``: the pattern's u
        leaves one beyond round-off (``reproduces``), so it is not the optimum, and the
        exact sign names the thruster to free (make fuzz seed 42150). A free set of rank 3
        leaves no residual: all zero.
        """
        al = self.alive
        rank = self.layout.rank
        free, mask, c, mag, W, kappa = self._residual_parts(key, t0, t1, t2, inner)
        if len(free) == 3:
            return {i: 0 for i, k in enumerate(key) if k}
        cols = self._cols
        Wc = [math.fsum([W[r][k] * c[k] for k in range(3)]) for r in range(3)]
        A = [[math.fsum([W[r][k] * col[k] for k in range(3)]) for r in range(3)]
             for col in cols]
        basis = _gram_schmidt([A[j] for j in free])[0]
        r = Wc
        for _ in range(2):
            for q in basis:
                d = q[0] * r[0] + q[1] * r[1] + q[2] * r[2]
                r = [r[0] - d * q[0], r[1] - d * q[1], r[2] - d * q[2]]
        scale = REL * kappa * math.sqrt(sum(x * x for row in W for x in row)) * mag
        signs, unresolved = {}, False
        for i, k in enumerate(key):
            if k:
                if rank[mask | 1 << al[i]] == len(free):
                    # b_i in the free columns' span (to RANK_CUT, as Layout counts ranks): the
                    # residual is W-orthogonal to it, so g is exactly zero; the rationals on
                    # columns parallel only to round-off would give it a sign of ~1e-18.
                    signs[i] = 0
                    continue
                a = A[i]
                g = -k * math.fsum([a[0] * r[0], a[1] * r[1], a[2] * r[2]])
                e = scale * math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
                signs[i] = 1 if g > e else -1 if g < -e else 0
                unresolved |= not signs[i]
        if unresolved and (decide or not inner):
            exact = self._exact_gradients(key, t0, t1, t2, inner)
            for i, sign in signs.items():
                if not sign and i in exact:
                    signs[i] = (exact[i] > 0) - (exact[i] < 0)
        return signs

    def _free_values(self, key, t0, t1, t2, inner=False):
        """Return {j: (u_j, e_j)}: ``key``'s free thrusters, accurately, and their round-off.

        The pattern's closed form, not from its rows (REL kappa^2) but by Gram-Schmidt
        (twice) on the residual's parts (``_residual_parts``): stage 1 the W least squares of
        c on the independent free columns B_I (x = R^-1 Q^T W c, Q R = W B_I), stage 2 the
        least sum w_j u_j^2 among the free u that give B_I x: with v = w^1/2 u, the
        projection of that particular u (x on B_I, zero elsewhere) onto the row space of
        B_F w^-1/2. The round-off e_j ~ REL kappa |v| / w_j^1/2 (kappa also counting the
        weights' spread), within which the step rule takes a value past its bound as at it.
        """
        free, mask, c, mag, W, kappa = self._residual_parts(key, t0, t1, t2, inner)
        F = [j for j, k in enumerate(key) if k == 0]
        if not free:
            return {j: (0.0, 0.0) for j in F}
        cols, w = self._cols, self._w
        if len(free) == 3:
            W = IDENTITY                # B_I x = c exactly: no least squares, W plays no part
        Wc = [math.fsum([W[r][k] * c[k] for k in range(3)]) for r in range(3)]
        A = [[math.fsum([W[r][k] * cols[j][k] for k in range(3)]) for r in range(3)]
             for j in free]
        Q, R = _gram_schmidt(A)
        y = [math.fsum([q[0] * Wc[0], q[1] * Wc[1], q[2] * Wc[2]]) for q in Q]
        x = [0.0] * len(free)
        for a in reversed(range(len(free))):
            x[a] = (y[a] - math.fsum([R[a][b] * x[b] for b in range(a + 1, len(free))])) \
                / R[a][a]
        sw = {j: math.sqrt(w[j]) for j in F}
        vp = dict.fromkeys(F, 0.0)
        for j, xj in zip(free, x):
            vp[j] = sw[j] * xj
        rows = [[cols[j][r] / sw[j] for j in F] for r in range(3)]
        Z, R2 = _gram_schmidt(rows, len(free), pivot=True)
        v = [0.0] * len(F)
        for z in Z:
            d = math.fsum([z[a] * vp[j] for a, j in enumerate(F)])
            v = [v[a] + d * z[a] for a in range(len(F))]
        vn = math.sqrt(sum(x * x for x in vp.values()))
        # The two factorisations' own conditions (of W B_I and of B_F w^-1/2, from R), each
        # bounding its relative error: sharper than the product bound the rows carry.
        spread = math.sqrt(max(w[j] for j in F) / min(w[j] for j in F))
        e = REL * (_cond_tri(R) * spread + _cond_tri(R2)) * vn
        return {j: (v[a] / sw[j], e / sw[j]) for a, j in enumerate(F)}

    def _independent(self, key):
        """Return (free thrusters of ``key`` with independent columns, their global mask).

        Chosen in thruster order by ``Layout``'s ranks (RANK_CUT), so that a column parallel
        to an earlier one to round-off counts as dependent here as it does in the rows.
        """
        al, rank = self.alive, self.layout.rank
        free, mask = [], 0
        for j, k in enumerate(key):
            if k == 0 and rank[mask | 1 << al[j]] > len(free):
                free.append(j)
                mask |= 1 << al[j]
        return free, mask

    def _exact_gradients(self, key, t0, t1, t2, inner=False):
        """Return {i: k_i b_i^T Q (B u - tau)} of ``key``'s saturated thrusters, exactly.

        Rational arithmetic (fractions) on the state's normalised columns, W_v and bounds as
        floats hold them: the least squares of the free columns in Q = W_v^T W_v (Q = I,
        ``inner``) by the normal equations (a column dependent on those before it dropped).
        Its sign is the problem's own; it costs ~1-2 ms, so only a sign the floats leave
        within their round-off comes here.
        """
        cols = [[Fraction(x) for x in col] for col in self._cols]
        metric = IDENTITY if inner else self._W_rows
        W = [[Fraction(x) for x in row] for row in metric]
        Q = [[sum(W[k][r] * W[k][s] for k in range(3)) for s in range(3)] for r in range(3)]

        def qdot(x, y):
            return sum(x[r] * sum(Q[r][s] * y[s] for s in range(3)) for r in range(3))
        fixed = [(i, Fraction(self.hi[i] if k > 0 else self.lo[i]))
                 for i, k in enumerate(key) if k]
        tau = (Fraction(t0), Fraction(t1), Fraction(t2))
        c = [tau[r] - sum(cols[i][r] * v for i, v in fixed) for r in range(3)]
        # The free columns _signs projects on (Layout's independent ones, at most two).
        free, mask = self._independent(key)
        G = [[qdot(cols[a], cols[b]) for b in free] for a in free]
        h = [qdot(cols[a], c) for a in free]
        if len(free) == 2:
            det = G[0][0] * G[1][1] - G[0][1] * G[1][0]
            x = [(h[0] * G[1][1] - h[1] * G[0][1]) / det,
                 (G[0][0] * h[1] - G[1][0] * h[0]) / det]
        else:
            x = [h[0] / G[0][0]] if free else []
        res = [sum(cols[j][r] * xj for j, xj in zip(free, x)) - c[r] for r in range(3)]
        rank, al = self.layout.rank, self.alive
        # A column in the free span has gradient exactly zero (see _signs): left out.
        return {i: (1 if key[i] > 0 else -1) * qdot(cols[i], res) for i, _ in fixed
                if rank[mask | 1 << al[i]] > len(free)}

    def step(self, key, t0, t1, t2, tn, inside=True):
        """Certify pattern ``key``: its u (a list) if optimal, else the next pattern (a tuple)."""
        return self._step_fn(t0, t1, t2, tn, key, self.coefficients(key, inside))

    def reproduces(self, ua, t0, t1, t2, tn):
        """Return True when B u = tau to round-off: max |B u - tau| <= CUT (tn + extent)."""
        r = 0.0
        for row, t in zip(self.B_rows, (t0, t1, t2)):
            r = max(r, abs(sum(b * x for b, x in zip(row, ua)) - t))
        return r <= CUT * (tn + self.extent)

    def off_range(self, t0, t1, t2, tn):
        """Return True when tau is off range(B) (B lost rank), beyond round-off."""
        return any(abs(a * t0 + b * t1 + c * t2) > CUT * tn for a, b, c in self.off_rows)

    def expand(self, ua):
        """Return the full n-vector: dead thrusters get exactly 0."""
        # list.insert, not a loop over the n entries: this runs on every call with one out.
        u = list(ua)
        for i in self._dead_idx:
            u.insert(i, 0.0)
        return u

    def solve(self, t0, t1, t2, tn, warm=None, max_iterations=20, tol=1e-9, tried=None):
        """Return (u_alive, iterations, key, inside, inner, facet): the exact optimum.

        ``tn`` is max |tau_i|; ``warm`` the previous call's (u_alive, key, ...) or None;
        ``iterations`` counts eq. 16 updates; ``inside`` is True when tau is in Phi (zero
        residual), False when outside and None when B lost rank (the caller decides);
        ``inner`` whether the W_v = I rows were used, ``facet`` the gauge's facet or None.
        ``tried``: warm_step's hand-over (visited, side, facet, gauge): the patterns that
        failed there, on that side's rows, and the side's proof, none of it redone.
        """
        if not self.lo:
            return [], 0, (), None, True, None
        if tried is not None and tried[1] == 'outer':
            # Proven clearly outside by one facet: no gauge; the pseudoinverse only if needed.
            f = tried[2]
            return self._chains(t0, t1, t2, tn, warm, f, False, False, None, None, tried[0],
                                warm[1] in tried[0], max_iterations, tol) + (False, f)
        if self._gauge_fn is not None:
            # The gauge first: outside Phi the pseudoinverse cannot be feasible, and is only
            # computed should the seeds below not certify (_chains).
            if tried is not None:
                g, f = tried[3], tried[2]
            else:
                g, f = self._gauge_fn(t0, t1, t2, self._gauge_c)
            inside = g <= 1.0 + TOL_GAUGE
            near = g <= 1.0 + TOL_NEAR
            if inside:
                u, feasible, ukey = self._pinv_fn(t0, t1, t2, tn, self._pinv_c)
                if feasible:
                    return u, 0, self.free_key, True, True, None
            else:
                u = ukey = None
        else:
            u, feasible, ukey = self._pinv_fn(t0, t1, t2, tn, self._pinv_c)
            if feasible:
                return u, 0, self.free_key, None, True, None
            inside = f = None
            near = False
        # Seeds: the previous solution's pattern (warm start); outside Phi, the pattern of the
        # facet tau projects on; inside, that of the clipped pseudoinverse solution (ukey).
        # Inside Phi, or so near it that the W_v and the unweighted optimum differ by less than
        # ~TOL_NEAR: certify with W_v = I, which a weakly weighted direction cannot fool.
        inner = inside is True or near
        patterns = self._patterns_in if inner else self._patterns_out
        step = self._step_inner if inner else self._step_out
        # The first seed's first step on its own: it certifies in most calls, and then none of
        # the chain bookkeeping below is needed.
        first = warm[1] if warm is not None else (self.facet_keys[f] if inside is False
                                                  else ukey)
        if tried is not None:
            visited = tried[0]          # warm_step's steps, on these rows (inner: near or in)
        elif self.PDAS_STEPS:
            c = patterns.get(first)
            out = step(t0, t1, t2, tn, first, c or self.coefficients(first, inner))
            if out.__class__ is list:
                return out, 0, first, inside, inner, f
            visited = {first: out}
        else:
            first, visited = None, {}
        return self._chains(t0, t1, t2, tn, warm, f, inside, inner, ukey, u, visited,
                            first in visited, max_iterations, tol) + (inner, f)

    def warm_step(self, t0, t1, t2, tn, warm, hint=None):
        """Certify the previous call's pattern, or one near it: (u, key, inside, c, f).

        The common call of a smooth command (warm start, rank 3, the least-squares mode): no
        pseudoinverse and no gauge. ``warm`` is the previous call's (u, key, outer, facet, c,
        spans, tau): c the pattern's coefficient rows on its side (or None), spans True when
        its free set is known to span R^3 (else None). The rows side needs no gauge either:
        outside Phi (``outer``: certified with the W_v rows) one facet value beyond
        1 + TOL_NEAR proves tau still clearly outside, since the gauge is the largest facet
        value; inside, a certified pattern whose free set spans R^3 and whose free thrusters
        needed no clipping puts tau in Phi (to round-off). When the warm pattern fails, the
        first pattern near it (``_successors``) is certified next, with the same rows. Should
        that fail too, or tau cross dPhi, the gauge is asked (solve's own test of the side)
        and the patterns around are searched on the side it names (``_search``). A ``hint``
        (``HybridAllocator.prepare``: (warm, ``speculate``'s pattern)) for this warm start is
        certified first once the warm pattern fails (``_hinted``).

        Returns (u, key, inside, c, f) when certified (c: key's rows, for the next warm start;
        f: outside, the facet that proves it, else None); else (None, visited, side, g, f)
        for ``solve`` to go on from: ``visited`` maps every pattern that failed to the update
        it proposed, on the rows of ``side`` ('outer': tau proven clearly outside by facet f;
        'inner': the W_v = I rows, tau inside Phi or within TOL_NEAR of it, g and f the
        gauge's), or five None (the full path from scratch), or ``_JUMPED`` (tau jumped, see
        ``_jumped``: the full path from scratch without the warm start).
        """
        key = warm[1]
        if not warm[2]:
            patterns = self._patterns_in
            # Inside, a certified u must also be the closed form itself, no free thruster
            # clipped (step_in returns None otherwise): a certificate lets a free thruster past
            # its bound by its round-off allowance, which with a spanning free set can be a tau
            # outside Phi by as much. Unclipped, u is in the box and B u = tau to the closed
            # form's residual round-off, which puts tau in Phi to that round-off (not to
            # TOL_NEAR: a tau outside by less than the residual's round-off, ~eps kappa of
            # tau's terms, is allocated as inside, where W_v plays no part). Such a call goes
            # the full path.
            step_in = self._step_in_fn
            c = warm[4] or patterns.get(key) or self.coefficients(key, True)
            out = step_in(t0, t1, t2, tn, key, c)
            if out.__class__ is list:
                if warm[5] or self._spanning(key):
                    return out, key, True, c, None
                return None, None, None, None, None
            if out is None:
                return None, None, None, None, None
            # Not for a clipped u (None): its thruster is past a bound within round-off, where
            # the pattern with it saturated ties; the full path decides, as with no hint.
            if hint is not None and hint[0] is warm:
                got = self._hinted(t0, t1, t2, tn, hint[1])
                if got is not None:
                    return got
            if self._jumped(t0, t1, t2, warm):
                return _JUMPED
            visited = {key: out}
            # The update next, unless prepare() built key's single changes and not it (see
            # the outside branch below).
            cand = out
            c = patterns.get(cand)
            if c is None:
                single = _successors(key, out)[0]
                c = patterns.get(single)
                if c is None:
                    c = self.coefficients(cand, True)
                else:
                    cand = single
            nxt = step_in(t0, t1, t2, tn, cand, c)
            if nxt.__class__ is list:
                if self._spanning(cand):
                    return nxt, cand, True, c, None
            elif nxt is not None:
                visited[cand] = nxt
            # tau may have left Phi: clearly outside (the gauge, solve's own test of the side),
            # the warm pattern goes on with the outside rows, as below; else the search inside.
            g, f = self._gauge_fn(t0, t1, t2, self._gauge_c)
            # What the candidate's update proposes is mostly where tau went: tried first.
            lead = (nxt,) if nxt.__class__ is tuple else ()
            if not g > 1.0 + TOL_NEAR:
                return self._search(t0, t1, t2, tn, visited, None, True, g, f, lead)
            if self._identity_W:
                # The outside rows are these: what certified or failed here holds there, but
                # a sign the rows left unresolved is settled as outside Phi (_settle).
                if nxt.__class__ is list:
                    nxt = self._step_out(t0, t1, t2, tn, cand, c)
                    if nxt.__class__ is list:
                        return nxt, cand, False, c, f
                    visited[cand] = nxt
                    lead = (nxt,)
                return self._search(t0, t1, t2, tn, visited, None, False, None, f, lead)
            # A candidate certified inside (whose free set does not span, or with a free
            # thruster clipped: step_in's None, no pattern): tau left Phi through it, mostly
            # its optimum outside too, so it is certified first there.
            queue = [key, nxt] if nxt.__class__ is tuple else [cand, key]
            return self._search(t0, t1, t2, tn, {}, queue, False, None, f)
        else:
            f = warm[3]
            n0, n1, n2, k = self._facet_rows[f]
            if not (n0 * t0 + n1 * t1 + n2 * t2) * k > 1.0 + TOL_NEAR:
                if hint is not None and hint[0] is warm:
                    got = self._hinted(t0, t1, t2, tn, hint[1])
                    if got is not None:
                        return got
                    hint = None
                if self._jumped(t0, t1, t2, warm):
                    return _JUMPED
                # Another facet may prove it (the gauge: along dPhi outside, the common case),
                # else tau has come in (_entering).
                g, fg = self._gauge_fn(t0, t1, t2, self._gauge_c)
                if not g > 1.0 + TOL_NEAR:
                    return self._entering(t0, t1, t2, tn, key, f, g, fg)
                f = fg
        patterns = self._patterns_out
        step = self._step_out_fn
        c = warm[4] or patterns.get(key) or self.coefficients(key, False)
        out = step(t0, t1, t2, tn, key, c)
        if out is None:
            out = self._settle(t0, t1, t2, tn, key, c)
        if out.__class__ is list:
            return out, key, False, c, f
        if hint is not None and hint[0] is warm:
            got = self._hinted(t0, t1, t2, tn, hint[1])
            if got is not None:
                return got
        if self._jumped(t0, t1, t2, warm):
            return _JUMPED
        # The update next when it changes one thruster, or swaps two (one freed, one
        # saturated: along dPhi from a facet or edge to the next); when it frees or saturates
        # several, the search, its single changes first, ranked by the stage-1 gradient
        # (_successors). Counted on random layouts' smooth commands (108 such failures): of
        # the swaps the update was the optimum in 9 of 17, the top single in 5; of the others
        # the top single in 63 of 91, the update in 4. The count of free thrusters tells them
        # apart (C-level, this path runs often): it moves by at least 2 only in the latter.
        moved = out.count(0) - key.count(0)
        if moved > 1 or moved < -1:
            return self._search(t0, t1, t2, tn, {key: out},
                                _successors(key, out, c, t0, t1, t2), False, None, f)
        c = patterns.get(out) or self.coefficients(out, False)
        nxt = step(t0, t1, t2, tn, out, c)
        if nxt is None:
            nxt = self._settle(t0, t1, t2, tn, out, c)
        if nxt.__class__ is list:
            return nxt, out, False, c, f
        return self._search(t0, t1, t2, tn, {key: out, out: nxt}, None, False, None, f)

    def _jumped(self, t0, t1, t2, warm):
        """Return whether tau moved more than JUMP times Phi's extent since the warm call.

        Asked once the warm pattern failed: the search around it (``_search``) pays where
        tau moved a little (a smooth command: the optimum is near); after a jump (a step
        command, a first call far from rest) it mostly builds and certifies patterns in
        vain, and solve, which starts where tau is (its facet, the clipped pseudoinverse),
        goes first.
        """
        return abs(t0 - warm[6]) + abs(t1 - warm[7]) + abs(t2 - warm[8]) > JUMP * self.extent

    def _entering(self, t0, t1, t2, tn, key, facet, g, f):
        """Certify inside Phi from the outside pattern ``key`` that held beyond ``facet``.

        tau has come in (the gauge: ``g``, ``f``), mostly across that facet, and the optimum
        inside frees one more thruster of ``key``. Which one, to first order: coming in by a
        depth d along the facet's normal n takes moving a saturated thruster j off its bound
        by d / |n . b_j|, at a cost rate of its stage-2 multiplier m_j (the W_v = I rows of
        ``key``, whose free set spans the facet's plane), so the one of largest
        m_j / |n . b_j| is certified first (on bench_allocation's long trajectory it was the
        optimum in every such call); then ``_search`` goes on. Returns as warm_step.
        """
        if g > 1.0 + TOL_GAUGE:
            return None, {}, 'inner', g, f
        patterns = self._patterns_in
        # step_in, as in _search: a clipped u is left to solve.
        step = self._step_in_fn
        c = patterns.get(key) or self.coefficients(key, True)
        out = step(t0, t1, t2, tn, key, c)
        if out.__class__ is not tuple:
            if out is not None and self._spanning(key):
                return out, key, True, c, None
            return None, {}, 'inner', g, f
        visited = {key: out}
        n0, n1, n2, _ = self._facet_rows[facet]
        b0, b1, b2 = self.B_rows
        best, jb = -math.inf, -1
        for j, k in enumerate(key):
            if k and not out[j]:
                i = ROW * j
                m = c[i + 6] * t0 + c[i + 7] * t1 + c[i + 8] * t2 + c[i + 9]
                nb = abs(n0 * b0[j] + n1 * b1[j] + n2 * b2[j])
                r = m / nb if nb > 0.0 else math.inf
                if r > best:
                    best, jb = r, j
        if jb >= 0:
            cand = key[:jb] + (0,) + key[jb + 1:]
            cc = patterns.get(cand) or self.coefficients(cand, True)
            u = step(t0, t1, t2, tn, cand, cc)
            if u.__class__ is tuple:
                visited[cand] = u
            elif u is not None and self._spanning(cand):
                return u, cand, True, cc, None
        return self._search(t0, t1, t2, tn, visited, None, True, g, f)

    def _search(self, t0, t1, t2, tn, visited, queue, inner, g, f, lead=()):
        """Certify the patterns near those that failed, breadth first: warm_step's local search.

        ``visited`` maps each pattern that failed to the update its step proposed; the
        candidates are ``lead``, then their ``_successors`` (``queue``: the first ones, when
        given), at most LOCAL_STEPS of them, certified with one rows side as solve certifies:
        the W_v = I rows (``inner``) for tau in Phi by the gauge (``g`` <= 1 + TOL_GAUGE), the
        W_v rows for tau proven clearly outside by facet ``f``. Inside, a pattern whose free
        set does not span R^3 is left to solve, which takes it, so that a warm pattern
        certified inside always spans; so is a u with a free thruster clipped (step_in's None:
        the certificate let it past its bound by its round-off allowance, B u misses tau by
        as much, and the next call's step_in would refuse it), where another pattern, mostly
        the optimum's own, is exact. Any certified pattern is the optimum (to the
        certificate's round-off), so the order only decides how soon it is found: along a
        smooth command the optimum mostly differs from a failed pattern in one of the
        thrusters its update changes, where the full update, changing them all at once, may
        overshoot and cycle. Returns warm_step's certified 5-tuple, or its hand-over to solve,
        with every failed step in ``visited``.
        """
        side = 'inner' if inner else 'outer'
        if inner and g > 1.0 + TOL_GAUGE:
            # Within TOL_NEAR outside dPhi: solve decides (its region is 'outside').
            return None, visited, side, g, f
        patterns = self._patterns_in if inner else self._patterns_out
        # Breadth first, each failed pattern's successors listed only once the queue before
        # them is spent: most searches certify within the first few, and listing (and, outside,
        # ranking) the rest is most of a search's own time.
        if queue is None:
            queue = list(lead)
            pending = [(key, out, None if inner else patterns.get(key))
                       for key, out in visited.items()]
        else:
            pending = []
        # Inside step_in (a clipped u: None, no proposal); outside _step_out (step's, a sign
        # unresolved by the rows settled).
        step = self._step_in_fn if inner else self._step_out
        budget = self.LOCAL_STEPS
        clipped = set()                 # step_in's None: no proposal, not tried twice
        # A candidate whose rows are not built (prepare() builds those within two thrusters
        # of the warm pattern) costs several steps' time to build: it waits until the built
        # ones listed are spent, once.
        later = []
        i = p = 0
        while budget:
            if i == len(queue):
                if p < len(pending):
                    key, out, c = pending[p]
                    p += 1
                    queue += _successors(key, out, c, t0, t1, t2)
                elif later:
                    queue += later
                    later = None
                else:
                    break
                continue
            cand = queue[i]
            i += 1
            if cand in visited or cand in clipped:
                continue
            c = patterns.get(cand)
            if c is None:
                if later is not None:
                    later.append(cand)
                    continue
                c = self.coefficients(cand, inner)
            budget -= 1
            out = step(t0, t1, t2, tn, cand, c)
            if out is None:
                clipped.add(cand)
                continue
            if out.__class__ is list:
                if not inner:
                    return out, cand, False, c, f
                if self._spanning(cand):
                    return out, cand, True, c, None
                break
            visited[cand] = out
            pending.append((cand, out, None if inner else c))
        return None, visited, side, g, f

    def _spanning(self, key):
        """Return whether pattern ``key``'s free set spans R^3."""
        return self._spans[self._free_id[self._index[key]]]

    def _chains(self, t0, t1, t2, tn, warm, f, inside, inner, ukey, u, visited, taken,
                max_iterations, tol):
        """Continue ``solve`` after the steps already taken (``visited``, see below).

        ``taken``: the first chain's first pattern was stepped (by solve or warm_step: it is in
        ``visited``), which counts against its PDAS_STEPS.
        """
        lo, hi = self.lo, self.hi
        seed = self.facet_keys[f] if inside is False else ukey
        patterns = self._patterns_in if inner else self._patterns_out
        coefficients = self.coefficients
        step = self._step_inner if inner else self._step_out
        # visited: pattern -> the update it proposed (the first seed's first step, or
        # warm_step's search). A chain that reaches a pattern another chain stopped at follows
        # that chain's proposals for free (so a chain cut short by PDAS_STEPS is continued),
        # and stops only on a cycle.
        # Outside Phi the clipped pseudoinverse's pattern is the last seed, computed (with u,
        # the iteration's start) only when the chains before it did not certify.
        seeds = (seed,) if inside is not False else (seed, None)
        for n_chain, key in enumerate(seeds if warm is None else (warm[1],) + seeds):
            if key is None:
                u, _, key = self._pinv_fn(t0, t1, t2, tn, self._pinv_c)
            steps = 1 if n_chain == 0 and taken else 0
            seen = set()
            while steps < self.PDAS_STEPS:
                seen.add(key)
                nxt = visited.get(key)
                if nxt is None:
                    steps += 1
                    out = step(t0, t1, t2, tn, key,
                               patterns.get(key) or coefficients(key, inner))
                    if out.__class__ is list:
                        return out, 0, key, inside
                    visited[key] = nxt = out
                if nxt in seen:
                    # The full update cycles. Smaller steps leave the cycle: from each pattern
                    # on it, change one of the thrusters its update would change.
                    found = self._leave_cycle(nxt, visited, t0, t1, t2, tn, inner)
                    if found is not None:
                        return found[0], 0, found[1], inside
                    break
                key = nxt
        # Step 3 proper: the fixed-point iteration (eq. 16), warm-started from the previous
        # solution, reveals saturation patterns; each new one is certified exactly.
        if warm is not None:
            uk = list(warm[0])
        else:
            uk = u if u is not None else self._pinv_fn(t0, t1, t2, tn, self._pinv_c)[0]
        if self._fp is None:
            self._build_fp()
        eta, fp_c, G = self._fp
        c = [a * t0 + b * t1 + d * t2 for a, b, d in fp_c]
        J_prev = None
        iterations = 0
        while iterations < max_iterations:
            iterations += 1
            v = [ci - sum(gk * x for gk, x in zip(row, uk)) for ci, row in zip(c, G)]
            # J(u_k) up to a constant, from this update's by-products (eq. 15 = eq. 19 form).
            J = sum(x * (x - y) - ci * x for x, y, ci in zip(uk, v, c)) / eta
            if J_prev is not None and abs(J - J_prev) < tol:   # eq. 21
                break
            J_prev = J
            uk = [h if x > h else (m if x < m else x) for x, m, h in zip(v, lo, hi)]
            key = _key(uk, lo, hi)
            if key not in visited:
                out = step(t0, t1, t2, tn, key, patterns.get(key) or coefficients(key, inner))
                if out.__class__ is list:
                    return out, iterations, key, inside
                visited[key] = out
        u, key = self.exhaustive(t0, t1, t2, tn, inner)
        return u, iterations, key, inside

    def _leave_cycle(self, start, visited, t0, t1, t2, tn, inner):
        """Certify the one-thruster neighbours of a cycle's patterns; (u, key) or None."""
        cycle = []
        key = start
        while key not in cycle and key in visited:
            cycle.append(key)
            key = visited[key]
        step = self._step_inner if inner else self._step_out
        for key in cycle:
            nxt = visited[key]
            for j, (a, b) in enumerate(zip(key, nxt)):
                if a == b:
                    continue
                cand = key[:j] + (b,) + key[j + 1:]
                if cand in visited:
                    continue
                out = step(t0, t1, t2, tn, cand, self.coefficients(cand, inner))
                if out.__class__ is list:
                    return out, cand
                visited[cand] = out
        return None

    def exhaustive(self, t0, t1, t2, tn, inside=False):
        """Return (u_alive, key): the lexicographic optimum, every pattern evaluated at once.

        Every pattern whose free thrusters are within their bounds gives a u in the box, so
        the least residual of those u is stage 1's optimum and the least cost among its ties
        stage 2's (the W_v residual outside Phi; inside, where the W_v = I rows serve, the
        optimum leaves none). Inside Phi the patterns the rows certify are candidates too:
        a certificate takes a free thruster past its bound within its allowance as at it.
        No certificate is asked of a candidate: near dPhi the gradients are of the
        residual's size, and a sign within the rows' allowance can fail the optimum's own
        pattern (its multiplier then decides) while another passes
        (test_the_exhaustive_step_outside_takes_the_least_...). Signs only break ties
        (below).
        """
        tau = np.array([t0, t1, t2])
        C = self.batch_side(inside)
        proposal, U = codegen.evaluate_patterns(tau, tn, self._keys_arr, C)
        certified = (proposal == self._keys_arr).all(axis=1)
        # The residual of the u returned, free thrusters clipped: a closed form past its bound
        # within its allowance (an ill-conditioned set: up to ~1e-6) would otherwise be judged
        # by a residual its clipped u does not have.
        W = self.W_v if not inside else np.eye(3)
        res = np.linalg.norm((U @ self.B_alive.T - tau) @ W.T, axis=1)
        cost = (U * U) @ np.array(self._w)
        X = C[..., 0:3] @ tau + C[..., 3]
        slack = C[..., 4] * tn + C[..., 5]
        free = self._keys_arr == 0
        ok = ~(free & ((X > C[..., 13] + slack) | (X < C[..., 12] - slack)))
        # Inside Phi the certified patterns too: a certificate clips a free thruster within
        # its allowance, which can put it outside the ``ok`` test's bounds.
        cand = np.flatnonzero(ok.all(axis=1) | (certified if inside else False))
        # The rows' u carries up to its allowance per free thruster (REL kappa^2: ~1e-6 of
        # the bounds in an ill-conditioned set), and so its residual up to |W| sum |b_j| e_j:
        # every pattern that close to the least residual is evaluated again accurately
        # (_free_values), at most EXHAUSTIVE_ACCURATE of them, and judged by that u.
        slack = np.where(free, slack, 0.0)
        spread = np.linalg.norm(W, 2) * slack @ np.linalg.norm(self.B_alive, axis=0)
        i0 = cand[np.argmin(res[cand])]
        near = cand[res[cand] <= res[i0] + spread[i0] + spread[cand]]
        # Inside Phi the certified first: many feasible patterns can reproduce tau there, in
        # an order of round-off, and the optimum's own is certified.
        order = np.lexsort((res[near], ~certified[near])) if inside else \
            np.argsort(res[near], kind='stable')
        near = near[order][:EXHAUSTIVE_ACCURATE]
        best = []
        for k in near.tolist():
            key = self._keys[k]
            got = self._accurate_u(key, t0, t1, t2, tn, inside)
            if got is not None:
                u, err, clipped = got
                best.append((self._residual(u, t0, t1, t2, inside), err, cost_of(u, self._w),
                             k, u, clipped))
        if not best:
            best = [(res[k], CUT * (tn + self.extent), cost[k], k, U[k].tolist(), False)
                    for k in near.tolist()]
        # Ties: residuals within both patterns' round-off (the accurate u's, not the rows').
        # A tied pattern with a stage-1 sign wrong (_signs: exact where the floats cannot
        # tell, ~2 ms each, this step being rare) lowers its residual by freeing that
        # thruster: it is not the optimum (r8 fuzz case 5120, 1.8e-6 of the bounds off).
        # A tied pattern whose u needed a free thruster clipped (past its bound within its
        # allowance, which can be ~100 times its actual error) ties only by that allowance:
        # one that needed none goes first (r8 review case, 4e-8 off in u).
        if inside:
            # In Phi the optimum reproduces tau (``reproduces``: the rule warm calls use), and
            # so does every pattern tied with it; err, which bounds each u's residual
            # round-off, can be far wider (make fuzz seed 50648: a u that did not, 1.8e-6 of
            # the span off, tied by err and cheaper).
            best = [b for b in best if self.reproduces(b[4], t0, t1, t2, tn)] or best
        least = min(best)
        tied = [b for b in best if b[0] <= least[0] + least[1] + b[1]]
        if len(tied) > 1:
            tied = [b for b in tied if not b[5]] or tied
        if len(tied) > 1:
            tied = [b for b in tied if 1 not in self._signs(
                self._keys[b[3]], t0, t1, t2, inside).values()] or tied
        k, u = min(tied, key=lambda b: (b[2], b[3]))[3:5]
        return u, self._keys[k]

    def _accurate_u(self, key, t0, t1, t2, tn, inner):
        """Return (u, err, clipped): pattern ``key``'s u from ``_free_values``, clipped.

        err bounds the round-off of u's residual |W (B u - tau)| (W's Frobenius norm times
        sum |b_j| e_j over the free thrusters, plus REL of tau's and Phi's size); clipped:
        a free thruster lay past its bound (within e_j) by more than moves the residual
        beyond the round-off of a residual of tau's size (REL (|tau| + extent)): a clip of
        the last bits is none (r9 review: parallel columns, 5e-16 past). None when one lies
        past its bound by more than its round-off e_j: the pattern is then not feasible.
        """
        u = [self.hi[i] if k > 0 else self.lo[i] for i, k in enumerate(key)]
        W = IDENTITY if inner else self._W_rows
        wn = math.sqrt(sum(x * x for row in W for x in row))
        err = last = REL * (tn + self.extent)
        clipped = False
        for j, (x, e) in self._free_values(key, t0, t1, t2, inner).items():
            if x > self.hi[j] + e or x < self.lo[j] - e:
                return None
            b = math.sqrt(sum(c * c for c in self._cols[j]))
            clipped |= max(x - self.hi[j], self.lo[j] - x) * b > last
            u[j] = min(max(x, self.lo[j]), self.hi[j])
            err += e * b
        return u, wn * err, clipped

    def _residual(self, u, t0, t1, t2, inner):
        """Return |W (B u - tau)| (math.fsum), W = I inside Phi (``inner``), else W_v."""
        cols = self._cols
        tau = (t0, t1, t2)
        r = [math.fsum([-tau[k]] + [c[k] * x for c, x in zip(cols, u)]) for k in range(3)]
        W = IDENTITY if inner else self._W_rows
        return math.sqrt(sum(math.fsum([W[a][k] * r[k] for k in range(3)]) ** 2
                             for a in range(3)))


#: warm_step's answer after a jump of tau (FaultState._jumped): the full path, warm start dropped.
_JUMPED = (None, None, 'jump', None, None)


def _gram_schmidt(vectors, rank=None, pivot=False):
    """Return (Q, R): ``vectors`` orthonormalised by modified Gram-Schmidt, twice.

    R[a][b] = q_a . vectors[b] (upper triangular, in the order taken). With ``pivot`` the
    ``rank`` vectors of largest remaining norm are taken, the others (dependent) left out.
    """
    left = [list(v) for v in vectors]
    rank = len(left) if rank is None else rank
    Q, R = [], []
    order = list(range(len(left)))
    for a in range(rank):
        if pivot:
            best = max(order[a:], key=lambda b: sum(x * x for x in left[b]))
            p = order.index(best)
            order[a], order[p] = order[p], order[a]
        v = left[order[a]]
        coef = [0.0] * len(Q)
        for _ in range(2):
            for k, q in enumerate(Q):
                d = math.fsum([x * y for x, y in zip(q, v)])
                coef[k] += d
                v = [x - d * y for x, y in zip(v, q)]
        nv = math.sqrt(sum(x * x for x in v))
        q = [x / nv for x in v] if nv > 0.0 else [0.0] * len(v)
        for k in range(len(Q)):
            R[k].append(coef[k])
        Q.append(q)
        R.append([0.0] * a + [nv])
        if pivot:
            for b in order[a + 1:]:
                for _ in range(2):
                    d = math.fsum([x * y for x, y in zip(q, left[b])])
                    left[b] = [x - d * y for x, y in zip(left[b], q)]
    return Q, R


def cost_of(u, w):
    """Return stage 2's cost sum w_i u_i^2 (math.fsum)."""
    return math.fsum([wi * x * x for wi, x in zip(w, u)])


def _cond_tri(R):
    """Return |R|_F |R^-1|_F of an upper-triangular R (a bound, within sqrt(n) x, on cond)."""
    n = len(R)
    inv = [[0.0] * n for _ in range(n)]
    for c in range(n):
        for a in reversed(range(c + 1)):
            x = (1.0 if a == c else 0.0) - sum(R[a][b] * inv[b][c] for b in range(a + 1, c + 1))
            inv[a][c] = x / R[a][a] if R[a][a] else math.inf
    fro = math.sqrt(sum(x * x for row in R for x in row[:n]))
    return fro * math.sqrt(sum(x * x for row in inv for x in row))


def _successors(key, out, c=None, t0=0.0, t1=0.0, t2=0.0):
    """Return the candidates after pattern ``key`` whose update proposed ``out`` (_search).

    The patterns that differ from ``key`` in one of the thrusters the update changes, in
    thruster order; then, when it changes more than one, the update itself. Given key's rows
    ``c`` (outside Phi, the W_v rows), the thrusters it releases come first, the one of
    largest stage-1 gradient g_i (the residual's steepest descent) first.
    """
    changed = [i for i, a in enumerate(key) if a != out[i]]
    if len(changed) > 1 and c is not None:
        # (-g_i, i) ascending: a tie keeps thruster order; one saturated by the update last.
        ranked = []
        for i in changed:
            if key[i]:
                r = ROW * i
                ranked.append((-(c[r] * t0 + c[r + 1] * t1 + c[r + 2] * t2 + c[r + 3]), i))
            else:
                ranked.append((math.inf, i))
        ranked.sort()
        changed = [i for _, i in ranked]
    singles = [key[:i] + (out[i],) + key[i + 1:] for i in changed]
    if len(singles) > 1:
        singles.append(out)
    return singles


_ZEROS6 = [0.0] * 6


def _around(key, inside, both, ahead=None):
    """Yield (pattern, rows side) around ``key`` in the order ``FaultState.prepare`` builds.

    Given a predicted update ``ahead`` (``FaultState._predict``), its single changes and
    then itself if it changes two, on each side. Then, with ``both`` (W_v != I: two rows
    sides), ``key`` on the other side; the patterns that differ from ``key`` in one thruster
    on its own side (``inside``), then (``both``) on the other; then the ones that differ in
    two thrusters, on its side and then on the other. A thruster changes as the step rule
    moves it (a saturated one is freed, a free one saturates at either bound), never from
    one bound to the other: a smooth command goes through free, and the patterns left out
    (a third of them, two thirds of the changes of two at a vertex) are rows prepare would
    build in vain.
    """
    n = len(key)
    sides = (inside, not inside) if both else (inside,)
    if ahead is not None:
        lead = [key[:i] + (b,) + key[i + 1:] for i, (a, b) in enumerate(zip(key, ahead))
                if a != b]
        if len(lead) == 2:
            lead.append(ahead)          # further, it is the rows of a pattern seldom taken
        for cand in lead:
            for side in sides:
                yield cand, side
    others = [(-1, 1) if k == 0 else (0,) for k in key]
    one = [key[:i] + (v,) + key[i + 1:] for i in range(n) for v in others[i]]
    if both:
        # A call that crosses dPhi certifies key on the other side first (warm_step).
        yield key, not inside
    for cand in one:
        yield cand, inside
    if both:
        for cand in one:
            yield cand, not inside
    for side in sides:
        for i in range(n):
            for j in range(i + 1, n):
                for v in others[i]:
                    for w in others[j]:
                        yield key[:i] + (v,) + key[i + 1:j] + (w,) + key[j + 1:], side


def _rows_plain(key, m, s, rel):
    """Plain form of the generated 'rows': closed_form.pattern_rows on the same flat maps."""
    n = len(key)
    per = [m[12 * i:12 * i + 12] for i in range(n)]
    kg = [r[0:3] for r in per]
    kga = [r[3:6] for r in per]
    st = [s[9 * i:9 * i + 9] for i in range(n)]
    return tuple(pattern_rows(key, [r[0:3] for r in st], [r[6] for r in st],
                              [r[7] for r in st], [r[8] for r in st],
                              (kg, kga, kg, kga, [r[6:9] for r in per], [r[9:12] for r in per]),
                              rel))


def _key(u, lo, hi):
    """Saturation pattern of u clipped to the bounds: +1 at or past hi_i, -1 at or past lo_i."""
    return tuple(1 if x >= h else (-1 if x <= m else 0) for x, m, h in zip(u, lo, hi))
