"""HybridAllocator: the public face of the allocation core (no rclpy here)."""

from array import array
from collections import OrderedDict
import copy
import math
from math import isfinite
import time

import numpy as np

from . import codegen
from .closed_form import Layout
from .geometry import attainable_volume, check_box, DEAD_BOUND, DEFAULT_B
from .output import OutputStage
from .solver import FaultState, RANK_CUT, TOL_GAUGE, weighting

#: Out-of-range approximations for tau outside Phi (section 3.2).
MODES = ('least_squares', 'truncation', 'scaling')
#: A fault state holds all 3^n saturation patterns; beyond 6 (729 patterns) neither its build
#: time nor the exhaustive step's is one a control loop can live with.
MAX_THRUSTERS = 6
#: B must span the three degrees of freedom (tau_X, tau_Y, tau_N) when healthy.
MIN_THRUSTERS = 3
#: Largest condition number of W_v (after the rows of B are normalised) accepted. Inside Phi
#: W_v plays no part (zero residual); outside, the stage-1 gradient b_i^T W_v^T W_v r of a
#: weakly weighted direction is cond(W_v)^2 times smaller than a strong one's, and past 1e3
#: (1e6 squared) its sign is lost in the round-off of the certificate.
WV_COND_MAX = 1e4
#: A tau larger than this many times the attainable set is first scaled back to it (direction
#: kept). Far outside Phi the optimum's pattern no longer changes with |tau| (a free thruster
#: whose closed form grew with |tau| would leave its bounds), so the answer is the limit one
#: for every direction not within ~1e-6 of a degenerate one; and the closed forms, which
#: cancel terms of size |tau|, keep ~1e-10 of accuracy instead of losing it all at 1e16.
TAU_FAR = 1e6
#: The prepare() call of a fault state that computes all its free sets' maps at once
#: (FaultState.build_sets), and the tenure that marks a state as one that stays: the node calls
#: prepare() once per wake-up, so a fault estimate replaced within a few wrenches (100 Hz
#: beside wrenches at up to ~1 kHz) never pays for them, a fault that stays does once.
SETS_AFTER = 16
#: The tau of a warm start carried into a new fault state (prepare()): it was never certified
#: there, so should it fail, FaultState.warm_step takes it for a jump (the full path at once,
#: no search around it).
_FAR_TAU = (math.inf, math.inf, math.inf)


class AllocationResult:
    """What ``HybridAllocator.allocate`` returns.

    Attributes
    ----------
    u : numpy float array (n,)
        Normalised thruster demands, s_i u_min_i <= u_i <= s_i u_max_i; 0 for a dead thruster.
    setpoints : numpy int array (n,)
        After the step 4 stage: integers in -full_scale..+full_scale.
    iterations : int
        Fixed-point iterations (eq. 16) used; 0 when the pseudoinverse was feasible or the
        warm-started saturation pattern was certified at once.
    region : str
        'pseudoinverse' (tau in Phi_p), 'fixed_point' (tau in Phi minus Phi_p) or 'outside'
        (tau outside Phi: the selected approximation).
    tau_achieved : numpy float array (3,)
        B u, the wrench the demands produce (in tau's units).
    u_list, setpoints_list : lists
        The same values as plain Python lists (no NumPy conversion: cheaper for a publisher).

    """

    __slots__ = ('u_list', 'setpoints_list', 'iterations', 'region', '_B', '_u', '_sp')

    def __init__(self, u, setpoints, iterations, region, B):
        self.u_list = u
        self.setpoints_list = setpoints
        self.iterations = iterations
        self.region = region
        self._B = B
        self._u = self._sp = None

    @property
    def u(self):
        """Return the demands as a NumPy array (``u_list``: the same as a list of floats)."""
        if self._u is None:
            self._u = np.array(self.u_list, dtype=float)
        return self._u

    @property
    def setpoints(self):
        """Return the setpoints as a NumPy int array (``setpoints_list``: as a list)."""
        if self._sp is None:
            self._sp = np.array(self.setpoints_list, dtype=np.int64)
        return self._sp

    @property
    def tau_achieved(self):
        """B u."""
        # Python floats, not a BLAS matmul: the same bits on every CPU.
        u = self.u_list
        return np.array([sum(b * x for b, x in zip(row, u)) for row in self._B])

    def __repr__(self):
        """Show the fields an engineer reads first."""
        return (f'AllocationResult(u={self.u.tolist()}, setpoints={self.setpoints.tolist()}, '
                f'iterations={self.iterations}, region={self.region!r})')


class HybridAllocator:
    """Thruster fault-tolerant control allocation by the hybrid method (Omerdic et al. 2019).

    Parameters
    ----------
    B : array (3, n), optional
        Normalised control effectiveness matrix, rows (tau_X, tau_Y, tau_N); default the
        paper's X-configuration ``DEFAULT_B`` (eq. 5, rows 1, 2, 4). Must have full row rank.
    fault_bounds : n floats in [0, 1], optional
        s_i: s_i u_min_i <= u_i <= s_i u_max_i; 1 healthy, 0 dead (the thruster is removed).
        Default all 1. The cost stays sum w_i u_i^2 with w_i from s_i (eq. 22-23).
    u_min, u_max : n floats each, optional
        Healthy bounds of eq. 2 in the normalised variables, u_min_i < 0 < u_max_i; default -1
        and +1. Also the output stage's full reverse and full forward (see ``OutputStage``).
    epsilon : float in (0, 1)
        The eq. 15 trade-off of the fixed-point iteration.
    tol : float > 0
        The eq. 21 stopping tolerance on |J(u_k+1) - J(u_k)|.
    max_iterations : int >= 0
        Cap on fixed-point iterations per call; the exact finite step follows either way.
    W_v : 3 floats (diagonal) or (3, 3), optional
        Virtual-control weighting (eq. 10, 15): priorities among tau_X, tau_Y, tau_N when tau is
        outside Phi. Default identity.
    mode : 'least_squares' | 'truncation' | 'scaling'
        What to deliver for tau outside Phi: the W_v-weighted least-squares optimum (eq. 10,
        then the least effort; what the fixed-point iteration tends to), the truncated
        pseudoinverse solution (T-approximation), or the exact allocation of alpha*tau, the
        largest direction-preserving scaling of tau inside Phi (S-approximation). With two or
        more thrusters out (B loses rank) every mode gives least squares.
    warm_start : bool
        Start from the previous call's solution (Burken et al. 2001).
    directions, reverse_ratio, thrust_exponent, full_scale
        The step 4 output stage, see ``OutputStage`` (``reverse_ratio`` and ``u_min``/``u_max``
        are two ways of saying the same thing: give one).
    compiled : bool
        Evaluate the per-call rules with the generated code (default) or their plain NumPy
        form (codegen.py); the results are the same.

    Units and conditioning: each row of B is scaled to a largest entry of 1 (and tau, and W_v,
    with it, which changes no optimum), so B may be in N and N m. A B, s or W_v for which no
    exact allocation is possible in double precision is refused with a ValueError: W_v with a
    condition number over ``WV_COND_MAX`` after that scaling, and any set of thrusters whose
    columns (scaled by the fault weights) are nearly but not exactly dependent
    (``solver.COND_MAX``).

    Fault-state cost: ``fault_state_builds`` counts the fault states built (a state met again
    among the last 16 is reused), ``last_build_seconds`` is the last one's build time.

    """

    def __init__(self, B=None, fault_bounds=None, epsilon=1e-3, tol=1e-9, max_iterations=20,
                 W_v=None, mode='least_squares', warm_start=True, directions=None,
                 reverse_ratio=None, thrust_exponent=1.0, full_scale=100, u_min=None,
                 u_max=None, compiled=True):
        self.B = _check_B(DEFAULT_B if B is None else B)
        self.n = self.B.shape[1]
        self.epsilon = _check_open_unit(epsilon, 'epsilon')
        self.tol = _check_positive(tol, 'tol')
        self.max_iterations = _check_iterations(max_iterations)
        self.compiled = bool(compiled)
        self.u_min, self.u_max = check_box(u_min, u_max, self.n)
        # Each row of B to a largest entry of 1: tau' = D tau, B' = D B, and
        # ||W_v (B u - tau)|| = ||W_v D^-1 (B' u - tau')||, so W_v' = W_v D^-1 (then scaled to
        # norm 1) leaves every optimum unchanged while the tolerances see rows of one size.
        self._row_scale = tuple((1.0 / np.abs(self.B).max(axis=1)).tolist())
        self._Bn = self.B * np.array(self._row_scale)[:, None]
        self._B_rows = tuple(tuple(row) for row in self.B.tolist())
        self.W_v = _check_W_v(W_v)
        Wn = self.W_v / np.array(self._row_scale)[None, :]
        sv = np.linalg.svd(Wn, compute_uv=False)
        if sv[0] > WV_COND_MAX * sv[-1]:
            raise ValueError(
                f'W_v has condition number {sv[0] / sv[-1]:.3g} (with the rows of B scaled to a '
                f'largest entry of 1) > {WV_COND_MAX:g}: its smallest weight is below the '
                f'round-off of its largest, so no exact allocation is possible; got {W_v!r}')
        # Scaled by its largest entry (not its 2-norm, an SVD): the same bits on every CPU.
        self._Wn = Wn / float(np.abs(Wn).max())
        self._layout = Layout(self._Bn, RANK_CUT)
        if self.compiled:
            # Every size a fault state can leave (thrusters out), compiled now and once per
            # process: the first fault that removes a thruster compiles nothing.
            for na in range(1, self.n + 1):
                codegen.compiled('step', na)
                codegen.compiled('pseudoinverse', na)
                if na >= 3:
                    codegen.compiled('gauge', na * (na - 1) // 2)
        self._weighting = weighting(self._Wn, float(sv[0] / sv[-1]))
        self.mode = _check_mode(mode)
        self._approximate = mode != 'least_squares'
        self.warm_start = bool(warm_start)
        self._asymmetric = u_min is not None or u_max is not None
        self._set_output(directions, reverse_ratio, thrust_exponent, full_scale)
        self._states = OrderedDict()
        self._warm = None
        # What prepare() allocates to start warm (see there): (tau, its pattern: (alive
        # thrusters, warm start) or None); at first, the vehicle at rest.
        self._carry = ((0.0, 0.0, 0.0), None)
        # The warm call's tau at the last prepare(): with the next one, tau's motion (there).
        self._last_tau = None
        # (warm start, the pattern certified one call ahead): prepare()'s hint (see there).
        self._hint = None
        self._state = None
        # prepare() calls with the state in force (see set_fault_bounds): the first state is
        # taken to stay. _preparing: prepare() has been called.
        self._tenure = SETS_AFTER
        self._preparing = False
        self.fault_state_builds = 0
        self.last_build_seconds = 0.0
        self._healthy_volume = attainable_volume(self._Bn, np.ones(self.n), self.u_min,
                                                 self.u_max)
        # In tau's own units: the normalised extent over the largest row scale.
        self._far = TAU_FAR * float(np.abs(self._Bn).sum(axis=1).max() *
                                    max(np.abs(self.u_min).max(), self.u_max.max())) / \
            max(self._row_scale)
        self.set_fault_bounds(np.ones(self.n) if fault_bounds is None else fault_bounds)
        # So is the first one set after it (a fault message at start-up, a parameter).
        self._tenure = SETS_AFTER

    def _set_output(self, directions, reverse_ratio, thrust_exponent, full_scale):
        if self._asymmetric and reverse_ratio is not None:
            raise ValueError('give reverse_ratio or u_min/u_max, not both: the asymmetric '
                             'bounds already say how strong reverse thrust is')
        if self._asymmetric:
            self.output = OutputStage(self.n, directions, None, thrust_exponent, full_scale,
                                      u_min=self.u_min, u_max=self.u_max)
        else:
            self.output = OutputStage(self.n, directions, reverse_ratio, thrust_exponent,
                                      full_scale)
        self._setpoints = self.output._setpoints

    def with_options(self, tol, max_iterations, mode, warm_start, directions=None,
                     reverse_ratio=None, thrust_exponent=1.0, full_scale=100):
        """Return a copy with new solver and output options that shares the fault states.

        The options that leave the fault states alone (their meaning as in the constructor,
        checked alike): a change of them builds no fault state again. The copy has its own
        cache of the fault states, shared with this one (their caches grow as either
        allocates, and nothing either returns depends on what they hold): this allocator is
        left as it was.
        """
        new = self._copy()
        new.tol = _check_positive(tol, 'tol')
        new.max_iterations = _check_iterations(max_iterations)
        new.mode = _check_mode(mode)
        new._approximate = mode != 'least_squares'
        new.warm_start = bool(warm_start)
        new._set_output(directions, reverse_ratio, thrust_exponent, full_scale)
        if not new.warm_start:
            new._warm = None
        return new

    def with_fault_bounds(self, fault_bounds):
        """Return a copy with fault bounds s_i in force; this allocator is left as it was.

        Checks and refusals as ``set_fault_bounds`` (a ValueError leaves nothing changed):
        a caller can try a fault state before it commits to it.
        """
        new = self._copy()
        new.set_fault_bounds(fault_bounds)
        return new

    def _copy(self):
        new = copy.copy(self)
        new._states = OrderedDict(self._states)
        return new

    # -- fault state -----------------------------------------------------------------------
    def set_fault_bounds(self, fault_bounds):
        """Put fault bounds s_i in force (eq. 22-23); s_i = 0 removes thruster i.

        Per-fault-state matrices are cached, so returning to a recent state costs nothing.
        Raises ValueError for a wrong length, NaN, a value outside [0, 1], or a state whose
        conditioning makes an exact allocation impossible; the state in force is then kept.
        """
        # Python floats (check_fault_bounds' checks, no NumPy for a list: a fault estimate's
        # message arrives as one, and each NumPy call costs it in a cold cache).
        sl = fault_bounds_list(fault_bounds, self.n)
        key = tuple(sl)
        state = self._states.get(key)
        built = state is None
        if built:
            t_start = time.perf_counter()
            state = FaultState(self._Bn, sl, self.u_min, self.u_max, self._weighting,
                               self.epsilon, compiled=self.compiled, layout=self._layout)
            self.last_build_seconds = time.perf_counter() - t_start
            self.fault_state_builds += 1
            self._states[key] = state
            if len(self._states) > 16:
                self._states.popitem(last=False)
        else:
            self._states.move_to_end(key)
        if self._state is not state:
            # The warm start belongs to the state it was certified in; its tau and pattern are
            # kept for prepare(), which allocates that tau again in the new state (see there).
            if self._warm is not None:
                self._carry = (self._warm[6:], (self._state.alive, self._warm))
            self._warm = self._hint = None
            # A state that stayed (SETS_AFTER prepare() calls or more: a fault that came and
            # stays) is followed by another that will: its free sets are computed now. After
            # one replaced within a call or two (a fault estimate), when a call needs them,
            # or on prepare(); so an allocator whose prepare() is never called (nothing
            # would compute them ahead) computes every state's at once.
            if (self._tenure >= SETS_AFTER or not self._preparing) and not state.sets_built:
                t_start = time.perf_counter()
                state.build_sets()
                # The whole state's time: its build (none if it was cached) and its batch.
                self.last_build_seconds = (self.last_build_seconds if built else 0.0) + \
                    time.perf_counter() - t_start
            self._tenure = 0
        self._state = state
        self._fault_key = key
        self._alive = tuple(x > DEAD_BOUND for x in sl)

    @property
    def fault_bounds(self):
        """Return the fault bounds s_i in force (a new array)."""
        return np.array(self._fault_key)

    @property
    def fault_bounds_tuple(self):
        """Return the fault bounds s_i in force as a tuple of Python floats (no NumPy)."""
        return self._fault_key

    @property
    def manoeuvrability(self):
        """Return vol(Phi) / vol(Phi fault-free) for the fault state in force (section 3.4)."""
        st = self._state
        m = getattr(st, 'manoeuvrability', None)
        if m is None:
            # On demand: a fault estimate that changes every cycle need not pay for it.
            m = st.manoeuvrability = attainable_volume(
                self._Bn, np.array(self._fault_key), self.u_min, self.u_max) / \
                self._healthy_volume
        return m

    @property
    def rank(self):
        """Return the rank of B over the thrusters still alive (3 unless two or more are out)."""
        return self._state.rank

    @property
    def pseudoinverse_matrix(self):
        """Return eq. 13's weighted pseudoinverse over the alive thrusters, in tau's units."""
        return self._state.P * np.array(self._row_scale)[None, :]

    def reset(self):
        """Forget the warm start."""
        self._warm = self._carry = self._last_tau = self._hint = None

    def prepare(self, max_patterns=4):
        """Build ahead the rows of the patterns the next calls may move to; return how many.

        Call it when idle, after a result is used (the node does, once per executor wake-up).
        A saturation pattern met for the first time in a fault state costs its coefficient
        rows inside that call (7-10 us in a cold cache, several times a warm call); a smooth
        command moves from the warm pattern to one of its one-thruster neighbours, so these
        are built here instead, at most ``max_patterns`` per call (~3-5 us each), until the
        neighbourhood is complete. The first built are those of the pattern the warm one's
        step proposes a few calls ahead, tau's motion since the last prepare() extrapolated
        (``FaultState.prepare``).

        Then, once per warm start where calls take the warm step (the least-squares mode, a
        state of rank 3) and rows are built ahead (``max_patterns`` > 0, a settled state), the
        next call is certified ahead: tau's motion extrapolated once, the pattern it moves to
        where the warm one fails there (``FaultState.speculate``: rows already built, no sign
        settled) is the hint the next call tries right after the warm pattern, before any
        search. Along a smooth command a call that changes pattern then costs two steps
        instead of the gauge and a search (on bench_allocation's long trajectory at n = 6 the
        worst call went from 32-48 to 13-16 us). A hint only orders what is tried: it is taken
        only if its own certificate holds for the next tau, so the result is the same to the
        certificates' round-off (where two patterns tie, the first tried wins).

        With no warm start, after a change of fault state (which drops it), the last call's
        tau is first allocated again in the new state (before the first call: tau = 0), so
        that the next call starts warm, from rows already built, instead of with the full
        solve (two to seven first uses, 25-80 us). With the same thrusters alive it starts
        from the last call's pattern: where s_i moved a little (a fault estimate) that is one
        certificate in the new state, not the full solve; a pattern that no longer holds goes
        to the full solve at once, no search around it. Results are the same with or without it,
        to round-off: a warm start only chooses where the exact certification starts, but
        where the cold call would end in the exhaustive step (SVD rows) the warm one may
        certify with the closed form's rows, which differ in the last bits (u up to 1.5e-14
        apart in 12 of 1.87 million fuzzed calls; setpoints the same).
        """
        st = self._state
        self._tenure += 1
        self._preparing = True
        if not st.sets_built:
            # A young state: a fault estimate replaces it within a call or two, where every
            # pattern built ahead (a free set's maps by the scalar closed form each) is lost;
            # one that stays has its sets computed at once on its SETS_AFTER-th prepare,
            # and patterns are built ahead from then on.
            if self._tenure >= SETS_AFTER:
                st.build_sets()
                return 0
            max_patterns = 0
        warm = self._warm
        built = 0
        if warm is None:
            carry, self._carry = self._carry, None
            if carry is None or not self.warm_start:
                return 0
            st = self._state
            before = st.rows_built()
            tau, pattern = carry
            if pattern is not None and pattern[0] == st.alive:
                # The same thrusters alive: its pattern is the warm start, certified in this
                # state by the call's own certificates, a step where s_i moved a little; the
                # rows of the old state are not this one's. Its u stays: where solve() goes on
                # to the fixed-point iteration (eq. 16) that is only where it starts.
                old = pattern[1]
                self._warm = (old[0], old[1], old[2], old[3], None, old[5]) + _FAR_TAU
            d0, d1, d2 = self._row_scale
            self.allocate((tau[0] / d0, tau[1] / d1, tau[2] / d2))
            built = st.rows_built() - before
            warm = self._warm
            if warm is None:
                return built
        else:
            # A warm start of its own: a tau carried from before it (the construction's, one
            # carried to an earlier state) is stale, and set_fault_bounds takes this one's.
            self._carry = None
        last, self._last_tau = self._last_tau, warm[6:]
        built += self._state.prepare(warm[1], not warm[2], max_patterns, warm, last)
        # Only where allocate() takes the warm step (least squares, a state of rank 3, which
        # has the gauge): elsewhere no call would try a hint.
        st = self._state
        if max_patterns and not self._approximate and st.has_gauge and \
                (self._hint is None or self._hint[0] is not warm):
            hint = st.speculate(warm, last)
            self._hint = None if hint is None else (warm, hint)
        return built

    # -- allocation ------------------------------------------------------------------------
    def allocate(self, tau):
        """Allocate the normalised virtual control input tau = (tau_X, tau_Y, tau_N).

        tau is in the units of B's rows. Returns an ``AllocationResult``. Raises ValueError for a
        wrong length or a non-finite component; any finite tau is allocated.
        """
        try:
            t0, t1, t2 = tau
            t0 = float(t0)
            t1 = float(t1)
            t2 = float(t2)
        except (TypeError, ValueError):
            raise ValueError(f'tau must be 3 numbers (tau_X, tau_Y, tau_N), got {tau!r}') from None
        far = self._far
        # One chain of comparisons per component: False for NaN too, so a NaN, an infinity
        # and a tau beyond TAU_FAR all take the branch, and the common call pays for no
        # function call here.
        if not (-far <= t0 <= far and -far <= t1 <= far and -far <= t2 <= far):
            if not (isfinite(t0) and isfinite(t1) and isfinite(t2)):
                raise ValueError(f'tau must be finite, got {[t0, t1, t2]}')
            # Scaled back before anything is multiplied, so nothing overflows (direction kept).
            k = far / max(abs(t0), abs(t1), abs(t2))
            t0 *= k
            t1 *= k
            t2 *= k
        d0, d1, d2 = self._row_scale
        t0 *= d0
        t1 *= d1
        t2 *= d2
        # max |tau_i|, without the four calls of max(abs(), ...): this runs on every message.
        tn = t0 if t0 >= 0.0 else -t0
        a = t1 if t1 >= 0.0 else -t1
        if a > tn:
            tn = a
        a = t2 if t2 >= 0.0 else -t2
        if a > tn:
            tn = a
        st = self._state
        warm = self._warm
        tried = None
        if warm is not None and not self._approximate and st.has_gauge:
            ua, key, inside, c, f = st.warm_step(t0, t1, t2, tn, warm, self._hint)
            if ua is not None:
                # c: key's rows on the side certified (which may not be the warm pattern's);
                # a pattern certified inside spans R^3 (warm_step checked it); outside, f is
                # the facet that proved it.
                self._warm = (ua, key, not inside, f, c, inside or None, t0, t1, t2)
                u = st.expand(ua) if st.dead else ua
                return AllocationResult(
                    u, self._setpoints(*u), 0,
                    'outside' if not inside else
                    'pseudoinverse' if key == st.free_key else 'fixed_point', self._B_rows)
            if key is not None:
                # Not certified: what warm_step tried, for solve (solver.warm_step).
                tried = (key, inside, f, c)
            elif inside == 'jump':
                # tau jumped: the full path starts where tau is, not from the old pattern.
                warm = None
        iterations = 0
        key = None
        inner, f = True, None
        g = st.gauge(t0, t1, t2)[0] if self._approximate and st.has_gauge else 0.0
        if g > 1.0 + TOL_GAUGE:
            if self.mode == 'truncation':
                ua = st.pseudoinverse(t0, t1, t2, tn)[0]
            else:
                # alpha* = 1/g puts tau on the boundary of Phi, where the allocation is exact.
                t0 /= g
                t1 /= g
                t2 /= g
                tn /= g
                ua, iterations, key, _, inner, f = st.solve(t0, t1, t2, tn, warm,
                                                            self.max_iterations, self.tol)
            region = 'outside'
        else:
            ua, iterations, key, inside, inner, f = st.solve(t0, t1, t2, tn, warm,
                                                             self.max_iterations, self.tol,
                                                             tried)
            if inside is None:
                inside = not st.off_range(t0, t1, t2, tn) and st.reproduces(ua, t0, t1, t2, tn)
            region = ('outside' if not inside else
                      'pseudoinverse' if key == st.free_key else 'fixed_point')
        if self.warm_start:
            # The rows side (outer: W_v rows, with the facet that proves it) for warm_step;
            # its rows and whether its free set spans are looked up there (solver.warm_step);
            # tau (normalised) for prepare() after a change of fault state.
            self._warm = None if key is None else (ua, key, not inner, f, None, None, t0, t1,
                                                   t2)
        u = st.expand(ua) if st.dead else ua
        return AllocationResult(u, self._setpoints(*u), iterations, region, self._B_rows)


def _check_B(B):
    try:
        B = np.array(B, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'B must be a 3 x n array of numbers, got {B!r}') from None
    if B.ndim != 2 or B.shape[0] != 3 or not MIN_THRUSTERS <= B.shape[1] <= MAX_THRUSTERS:
        raise ValueError(f'B must be 3 x n with {MIN_THRUSTERS} <= n <= {MAX_THRUSTERS}, '
                         f'got shape {B.shape}')
    if not np.all(np.isfinite(B)):
        raise ValueError(f'B must be finite, got {B.tolist()}')
    if np.linalg.matrix_rank(B) < 3:
        raise ValueError(f'B must have full row rank 3 when healthy, got {B.tolist()}')
    return B


def _check_iterations(max_iterations):
    if not isinstance(max_iterations, (int, float, np.integer, np.floating)) or \
            isinstance(max_iterations, bool) or not math.isfinite(max_iterations) or \
            int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f'max_iterations must be an integer >= 0, got {max_iterations!r}')
    return int(max_iterations)


def _check_mode(mode):
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    return mode


def _check_open_unit(x, name):
    x = _number(x, name)
    if not 0.0 < x < 1.0:
        raise ValueError(f'{name} must be in (0, 1), got {x!r}')
    return x


def _check_positive(x, name):
    x = _number(x, name)
    if not x > 0.0:
        raise ValueError(f'{name} must be > 0, got {x!r}')
    return x


def _number(x, name):
    if isinstance(x, bool):
        raise ValueError(f'{name} must be a number, got {x!r}')
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {x!r}') from None
    if not math.isfinite(x):
        raise ValueError(f'{name} must be finite, got {x!r}')
    return x


def _check_W_v(W_v):
    if W_v is None:
        return np.eye(3)
    try:
        W = np.array(W_v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'W_v must be 3 weights or a 3 x 3 matrix, got {W_v!r}') from None
    if W.shape == (3,):
        W = np.diag(W)
    if W.shape != (3, 3) or not np.all(np.isfinite(W)):
        raise ValueError(f'W_v must be 3 finite weights or a finite 3 x 3 matrix, got {W_v!r}')
    if np.linalg.matrix_rank(W) < 3:
        raise ValueError(f'W_v must be non-singular (every tau component weighted), got {W_v!r}')
    return W


def check_fault_bounds(fault_bounds, n):
    """Return fault bounds s_i as a float array, or raise ValueError: n finite values in [0, 1].

    The one check of their form, for the core's own use and its callers (a fault message).
    """
    try:
        s = np.array(fault_bounds, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'fault_bounds must be {n} numbers in [0, 1], got {fault_bounds!r}') \
            from None
    if s.shape != (n,):
        raise ValueError(f'fault_bounds must be {n} values (one per thruster), got shape '
                         f'{s.shape}: {fault_bounds!r}')
    _check_unit_range(s.tolist())
    return s


def fault_bounds_list(fault_bounds, n):
    """Return fault bounds s_i as a list of Python floats; the checks of ``check_fault_bounds``.

    For a fault message's array of doubles (``array.array('d')``, a list of floats): no NumPy
    call at all, where a 100 Hz fault estimate pays for each one in a cold cache; anything
    else goes through ``check_fault_bounds`` itself.
    """
    if type(fault_bounds) is array and fault_bounds.typecode == 'd' and len(fault_bounds) == n:
        s = fault_bounds.tolist()
    elif type(fault_bounds) is list and len(fault_bounds) == n and \
            all(type(x) is float for x in fault_bounds):
        s = list(fault_bounds)
    else:
        return check_fault_bounds(fault_bounds, n).tolist()
    _check_unit_range(s)
    return s


def _check_unit_range(s):
    # In Python floats: n comparisons cost less than NumPy's calls (a fault estimate's cost).
    if not all(0.0 <= x <= 1.0 for x in s):       # NaN fails both
        raise ValueError(f'fault_bounds must be in [0, 1] each, got {s}')
