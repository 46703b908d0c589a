"""Generated straight-line code for the per-call rules, and the plain NumPy rules it optimises.

Each rule the allocator evaluates per call is written twice:

* a **plain** evaluation, ``*_plain``, in NumPy from the coefficient rows, readable, and the
  definition of the rule (it is also what the exhaustive step runs over every pattern at once);
* a **generated** one, ``compiled(kind, n)``: the same arithmetic as straight-line Python on
  floats (no loops, no NumPy calls, which on arrays this small cost more than the arithmetic).

The generated functions depend only on the number of alive thrusters ``n``, never on B, the
fault state or the pattern: the coefficient rows are an argument (a flat tuple, unpacked into
locals). So they are compiled once per process and size, when an allocator is built, and a new
fault state or a saturation pattern met for the first time compiles nothing (no first-use
latency spike). Tests check every generated rule equal to its plain form for every pattern.

Coefficient layout of one saturation pattern, ``ROW`` floats per alive thruster i::

    free thruster (k_i = 0):     x-row  a0 a1 a2 b  ta tb   (unused x 6)       lo hi
    saturated (k_i = +1 or -1):  g-row  a0 a1 a2 b  ta tb   m-row (same 6)     lo hi

where a row's value is ``a . tau + b`` and its round-off bound ``ta * |tau|_inf + tb``; x is
the free thruster's closed form, g = k_i b_i^T Q r the signed stage-1 gradient, m the signed
stage-2 multiplier (see solver.py). lo, hi are the bounds in force, s_i u_min_i and s_i u_max_i.
"""

import numpy as np

#: Floats per alive thruster in a pattern's coefficient tuple (see the module docstring).
ROW = 14

_CACHE = {}


def compiled(kind, n):
    """Return the generated function ``kind`` (a key of ``SOURCES``).

    ``n`` is the number of alive thrusters; for 'gauge', of facet normals (padded: a zero row
    never wins).
    """
    fn = _CACHE.get((kind, n))
    if fn is None:
        fn = _CACHE[(kind, n)] = _compile(SOURCES[kind](n), kind, f'{kind}{n}')
    return fn


def _compile(source, name, label):
    scope = {}
    # The one exec of the package: every generated source is built in this module.
    exec(compile(source, f'<hybrid_allocator:{label}>', 'exec'), scope)  # noqa: S102
    fn = scope[name]
    fn.source = source
    return fn


def setpoints(directions, fwd, rev, inv_p, fs, signs):
    """Return the generated step 4 output rule (output.py) for one output stage.

    One expression per thruster with the constants inlined (see ``setpoints_plain``, the
    rule itself): it runs on every message, and a generic per-thruster loop costs several
    times the arithmetic. Compiled when an output stage is built, never per call.
    """
    return _compile(setpoints_source(directions, fwd, rev, inv_p, fs, signs), 'setpoints',
                    'setpoints')


def setpoints_source(directions, fwd, rev, inv_p, fs, signs):
    """Source of setpoints(u0, ..): ``setpoints_plain`` with its constants inlined."""
    n = len(directions)
    args = ', '.join(f'u{i}' for i in range(n))
    lines = [f'# step 4 output rule, {n} thrusters: direction, thrust curve, rounding, clamp',
             f'def setpoints({args}):']
    for i, (d, kf, kr) in enumerate(zip(directions, fwd, rev)):
        if d not in (1.0, -1.0):
            raise ValueError(f'a direction is +1 or -1, got {d!r}')   # output.OutputStage
        # v = d * u is folded into the constants: (-K) * u is K * (-u) bit for bit, and
        # v >= 0 is u >= 0 (d = +1) or u <= 0 (d = -1), -0.0 included.
        kp, kn = d * kf, -d * kr
        pos = f'{fs * kp!r} * u{i}' if inv_p == 1.0 else f'{fs!r} * ({kp!r} * u{i}) ** {inv_p!r}'
        neg = f'{fs * kn!r} * u{i}' if inv_p == 1.0 else f'{fs!r} * ({kn!r} * u{i}) ** {inv_p!r}'
        lines.append(f'    if u{i} {">=" if d == 1.0 else "<="} 0.0:')
        lines += [f'        c{i} = int({pos} + 0.5)',
                  f'        if c{i} > {fs}:',
                  f'            c{i} = {fs}',
                  '    else:',
                  f'        c{i} = -int({neg} + 0.5)',
                  f'        if c{i} < -{fs}:',
                  f'            c{i} = -{fs}']
    out = [f'c{i}' if k > 0 else f'-c{i}' for i, k in enumerate(signs)]
    lines.append(f'    return [{", ".join(out)}]')
    return '\n'.join(lines) + '\n'


def _names(prefix, count):
    return [f'{prefix}{k}' for k in range(count)]


def step_source(n, unclipped=False, resolved=False):
    """Source of step(t0, t1, t2, tn, key, c): certificate and active-set update of a pattern.

    Returns the pattern's u (a list) when its KKT certificate holds, else the next pattern (a
    tuple): a free thruster past a bound saturates there, a saturated thruster whose stage-1
    gradient (or, tied, stage-2 multiplier) has the wrong sign is freed. Same rule as
    ``step_plain``. With ``unclipped`` (``step_in``, see ``step_in_plain``) a certified
    pattern whose u had a free thruster clipped to a bound returns None instead of u; with
    ``resolved`` (``step_out``, see ``step_out_plain``) None whenever a test lay within its
    round-off allowance and no other test failed beyond doubt: a free thruster past its bound
    by no more than its allowance (clipped, though the overshoot need not be round-off), or a
    saturated thruster's nonzero stage-1 gradient (its sign unresolved: the stage-2 multiplier
    would decide). A gradient exactly zero (a free set of rank 3 leaves no residual) is no
    doubt.

    Arranged for the common call, a free thruster inside its bounds: its round-off allowance
    e >= 0 is computed only past a bound (within them no bound is exceeded by more than e),
    the next pattern is the key with the thrusters that change overwritten (k_i), and
    ``c[ROW * i + j]`` is read where used, not unpacked (most of a row goes unread).
    """
    name = 'step_in' if unclipped else 'step_out' if resolved else 'step'
    what = ', None if u clips a free thruster' if unclipped else \
        ', None if a bound or gradient test is unresolved' if resolved else ''
    lines = [f'# saturation-pattern step, {n} alive thrusters: certificate{what}, else next '
             f'pattern; coefficient j of thruster i is c[{ROW} i + j]',
             f'def {name}(t0, t1, t2, tn, key, c):',
             f'    {", ".join(_names("k", n))}, = key',
             '    ch = 0']
    if unclipped or resolved:
        lines.append('    cl = 0')
    clip = ['            cl = 1'] if unclipped or resolved else []
    for i in range(n):
        a = [f'c[{i * ROW + j}]' for j in range(ROW)]
        e = f'({a[4]} * tn + {a[5]})'
        m = f'{a[6]} * t0 + {a[7]} * t1 + {a[8]} * t2 + {a[9]} > {a[10]} * tn + {a[11]}'
        if resolved:
            # Only a release beyond doubt counts as a change (g > e, or g exactly zero and the
            # multiplier's); a nonzero g within the allowance flags the sign (cl), its
            # multiplier's release still proposed.
            fixed = ['        if g > e:', f'            k{i} = 0', '            ch = 1',
                     '        elif g:', '            if g >= -e:', '                cl = 1',
                     f'                if {m}:', f'                    k{i} = 0',
                     f'        elif {m}:', f'            k{i} = 0', '            ch = 1']
        else:
            fixed = [f'        if g > e or g >= -e and {m}:', f'            k{i} = 0',
                     '            ch = 1']
        lines += [
            f'    if k{i} == 0:',
            f'        v{i} = {a[0]} * t0 + {a[1]} * t1 + {a[2]} * t2 + {a[3]}',
            f'        if v{i} > {a[13]}:',
            f'            if v{i} > {a[13]} + {e}:',
            f'                k{i} = 1',
            '                ch = 1',
            f'            v{i} = {a[13]}',
        ] + clip + [
            f'        elif v{i} < {a[12]}:',
            f'            if v{i} < {a[12]} - {e}:',
            f'                k{i} = -1',
            '                ch = 1',
            f'            v{i} = {a[12]}',
        ] + clip + [
            '    else:',
            f'        v{i} = {a[13]} if k{i} > 0 else {a[12]}',
            f'        g = {a[0]} * t0 + {a[1]} * t1 + {a[2]} * t2 + {a[3]}',
            f'        e = {a[4]} * tn + {a[5]}',
        ] + fixed
    # The common call certifies: no proposal tuple is built.
    lines += ['    if ch:', f'        return ({", ".join(_names("k", n))},)']
    if unclipped or resolved:
        lines += ['    if cl:', '        return None']
    lines.append(f'    return [{", ".join(_names("v", n))}]')
    return '\n'.join(lines) + '\n'


def step_in_source(n):
    """Source of step_in: ``step`` that returns None for a certified u it had to clip."""
    return step_source(n, unclipped=True)


def step_out_source(n):
    """Source of step_out: ``step`` that returns None for a certificate with a test unresolved."""
    return step_source(n, resolved=True)


def rows_source(n):
    """Source of rows(key, m, s, rel): a pattern's coefficient rows from its free set's maps.

    ``m`` holds per thruster the set's row (K free, G saturated), its magnitude, the
    multiplier row and its magnitude (3 each); ``s`` per thruster b_i (3), |b_i| (3), w_i,
    lo_i, hi_i. The same arithmetic, in the same order, as ``closed_form.pattern_rows`` (its
    plain form, with which it is tested equal bit for bit).
    """
    lines = [f'# coefficient rows of a saturation pattern from its free set, {n} thrusters',
             'def rows(key, m, s, rel):',
             f'    {", ".join(_names("k", n))}, = key']
    ms, ss = [], []
    for i in range(n):
        ms += [f'm{i}_{j}' for j in range(12)]
        ss += [f'b{i}_{j}' for j in range(6)] + [f'w{i}', f'l{i}', f'h{i}']
    lines += [f'    {", ".join(ms)}, = m', f'    {", ".join(ss)}, = s',
              '    t0 = t1 = t2 = a0 = a1 = a2 = 0.0']
    for i in range(n):
        lines += [f'    if k{i}:',
                  f'        v = h{i} if k{i} > 0 else l{i}',
                  f'        t0 += b{i}_0 * v', f'        t1 += b{i}_1 * v',
                  f'        t2 += b{i}_2 * v', f'        av{i} = abs(v)',
                  f'        a0 += b{i}_3 * av{i}', f'        a1 += b{i}_4 * av{i}',
                  f'        a2 += b{i}_5 * av{i}']
    for i in range(n):
        x = [f'm{i}_{j}' for j in range(12)]
        lines += [
            f'    if k{i} == 0:',
            f'        r{i} = ({x[0]}, {x[1]}, {x[2]}, -({x[0]} * t0 + {x[1]} * t1 + {x[2]} * t2), '
            f'rel * ({x[3]} + {x[4]} + {x[5]}), rel * ({x[3]} * a0 + {x[4]} * a1 + {x[5]} * a2), '
            f'0.0, 0.0, 0.0, 0.0, 0.0, 0.0, l{i}, h{i})',
            '    else:',
            f'        g0, g1, g2 = k{i} * {x[0]}, k{i} * {x[1]}, k{i} * {x[2]}',
            f'        q0, q1, q2 = k{i} * {x[6]}, k{i} * {x[7]}, k{i} * {x[8]}',
            f'        wb = w{i} * av{i}',
            f'        r{i} = (g0, g1, g2, -(g0 * t0 + g1 * t1 + g2 * t2), '
            f'rel * ({x[3]} + {x[4]} + {x[5]}), rel * ({x[3]} * a0 + {x[4]} * a1 + {x[5]} * a2), '
            f'q0, q1, q2, wb - (q0 * t0 + q1 * t1 + q2 * t2), rel * ({x[9]} + {x[10]} + {x[11]}), '
            f'rel * ({x[9]} * a0 + {x[10]} * a1 + {x[11]} * a2 + wb), l{i}, h{i})']
    lines.append(f'    return {" + ".join(f"r{i}" for i in range(n))}')
    return '\n'.join(lines) + '\n'


def pseudoinverse_source(n):
    """Source of pseudoinverse(t0, t1, t2, tn, c) -> (u clipped, feasible, pattern).

    ``c`` holds per thruster: the eq. 13 row p (3), its round-off factor ta, lo, hi. The
    pattern is that of the clipped u (+1 at or past hi_i, -1 at or past lo_i, else 0): the
    inside seed of step 3, found in the same pass. See the plain form.
    """
    lines = [f'# weighted pseudoinverse (eq. 13) and its bound test, {n} alive thrusters',
             'def pseudoinverse(t0, t1, t2, tn, c):']
    cs = []
    for i in range(n):
        cs += [f'c{i}_{j}' for j in range(6)]
    lines.append(f'    {", ".join(cs)}, = c')
    lines.append('    ok = True')
    for i in range(n):
        a = [f'c{i}_{j}' for j in range(6)]
        lines += [f'    x = {a[0]} * t0 + {a[1]} * t1 + {a[2]} * t2',
                  f'    e = {a[3]} * tn',
                  f'    if x >= {a[5]}:',
                  f'        if x > {a[5]} + e:',
                  '            ok = False',
                  f'        x = {a[5]}',
                  f'        k{i} = 1',
                  f'    elif x <= {a[4]}:',
                  f'        if x < {a[4]} - e:',
                  '            ok = False',
                  f'        x = {a[4]}',
                  f'        k{i} = -1',
                  '    else:',
                  f'        k{i} = 0',
                  f'    x{i} = x']
    lines.append(f'    return [{", ".join(_names("x", n))}], ok, ({", ".join(_names("k", n))},)')
    return '\n'.join(lines) + '\n'


def gauge_source(nf):
    """Source of gauge(t0, t1, t2, c) -> (g, f): the Minkowski gauge of Phi and its facet.

    ``c`` holds per facet normal: n (3), 1 / (offset of the + side), 1 / (offset of the - side);
    g = max_f max(n_f . tau / o+_f, -n_f . tau / o-_f), f = +-(index + 1) of the maximum.
    """
    lines = [f'# gauge of the attainable set Phi over {nf} facet normals (tau in Phi iff g <= 1)',
             'def gauge(t0, t1, t2, c):']
    cs = []
    for k in range(nf):
        cs += [f'c{k}_{j}' for j in range(5)]
    lines.append(f'    {", ".join(cs)}, = c')
    lines += ['    g = 0.0', '    f = 1']
    for k in range(nf):
        a = [f'c{k}_{j}' for j in range(5)]
        lines += [f'    v = {a[0]} * t0 + {a[1]} * t1 + {a[2]} * t2',
                  '    if v > 0.0:',
                  f'        v *= {a[3]}',
                  '        if v > g:',
                  f'            g = v\n            f = {k + 1}',
                  '    else:',
                  f'        v *= -{a[4]}',
                  '        if v > g:',
                  f'            g = v\n            f = {-(k + 1)}']
    lines.append('    return g, f')
    return '\n'.join(lines) + '\n'


SOURCES = {'step': step_source, 'step_in': step_in_source, 'step_out': step_out_source,
           'pseudoinverse': pseudoinverse_source, 'gauge': gauge_source, 'rows': rows_source}
# setpoints_source has its own entry point (setpoints): its constants are per output stage.


# -- the plain rules (NumPy) ---------------------------------------------------------------
def evaluate_patterns(tau, tn, keys, C):
    """Plain rule of ``step`` for many patterns at once.

    ``keys`` (m, n) in {0, +1, -1}, ``C`` (m, n, ROW). Returns (proposal (m, n) int, u (m, n)):
    the next pattern of each (equal to its key where the certificate holds) and its u.
    """
    t0, t1, t2 = (float(x) for x in tau)
    # Written term by term, in the generated code's order, so that both round alike.
    r1 = C[..., 0] * t0 + C[..., 1] * t1 + C[..., 2] * t2 + C[..., 3]   # x (free), g (fixed)
    e1 = C[..., 4] * tn + C[..., 5]
    r2 = C[..., 6] * t0 + C[..., 7] * t1 + C[..., 8] * t2 + C[..., 9]   # m (saturated)
    e2 = C[..., 10] * tn + C[..., 11]
    lo, hi = C[..., 12], C[..., 13]
    free = keys == 0
    up = r1 > hi + e1
    down = r1 < lo - e1
    p_free = np.where(up, 1, np.where(down, -1, 0))
    release = (r1 > e1) | ((r1 >= -e1) & (r2 > e2))
    p_fixed = np.where(release, 0, keys)
    proposal = np.where(free, p_free, p_fixed)
    u = np.where(free, np.clip(r1, lo, hi), np.where(keys > 0, hi, lo))
    return proposal, u


def step_plain(t0, t1, t2, tn, key, c):
    """Plain form of the generated ``step`` for one pattern (same arguments, same result)."""
    n = len(key)
    keys = np.array([key], dtype=int)
    C = np.asarray(c, dtype=float).reshape(1, n, ROW)
    proposal, u = evaluate_patterns((t0, t1, t2), tn, keys, C)
    nxt = tuple(int(p) for p in proposal[0])
    if nxt != tuple(key):
        return nxt
    return u[0].tolist()


def step_in_plain(t0, t1, t2, tn, key, c):
    """Plain form of the generated ``step_in``: ``step_plain``, or None for a clipped u.

    None when the pattern certifies but a free thruster's closed form lay past its bound
    (within the certificate's round-off allowance) and was clipped to it.
    """
    out = step_plain(t0, t1, t2, tn, key, c)
    if out.__class__ is not list:
        return out
    C = np.asarray(c, dtype=float).reshape(len(key), ROW)
    x = C[:, 0] * t0 + C[:, 1] * t1 + C[:, 2] * t2 + C[:, 3]
    free = np.array(key) == 0
    return None if (free & ((x > C[:, 13]) | (x < C[:, 12]))).any() else out


def step_out_plain(t0, t1, t2, tn, key, c):
    """Plain form of the generated ``step_out``: ``step_plain``, or None for a test unresolved.

    None when a free thruster's closed form x lay past its bound by at most its round-off
    allowance e (clipped), or a saturated thruster's stage-1 gradient g was nonzero within
    it, -e <= g <= e (the stage-2 multiplier would decide), unless a free thruster lay past
    its bound or a gradient had the wrong sign beyond doubt (then step's update).
    """
    n = len(key)
    out = step_plain(t0, t1, t2, tn, key, c)
    C = np.asarray(c, dtype=float).reshape(n, ROW)
    r1 = C[:, 0] * t0 + C[:, 1] * t1 + C[:, 2] * t2 + C[:, 3]
    e1 = C[:, 4] * tn + C[:, 5]
    free = np.array(key) == 0
    r2 = C[:, 6] * t0 + C[:, 7] * t1 + C[:, 8] * t2 + C[:, 9]
    e2 = C[:, 10] * tn + C[:, 11]
    sure = (free & ((r1 > C[:, 13] + e1) | (r1 < C[:, 12] - e1))) | (~free & (r1 > e1)) | (
        ~free & (r1 == 0.0) & (r2 > e2))
    if sure.any():
        return out
    clipped = free & ((r1 > C[:, 13]) | (r1 < C[:, 12]))
    return None if (clipped | (~free & (r1 >= -e1) & (r1 != 0.0))).any() else out


def pseudoinverse_plain(t0, t1, t2, tn, c):
    """Plain form of the generated ``pseudoinverse``: u = P tau clipped, bound test, pattern."""
    c = np.asarray(c, dtype=float).reshape(-1, 6)
    x = c[:, 0] * t0 + c[:, 1] * t1 + c[:, 2] * t2
    e = c[:, 3] * tn
    lo, hi = c[:, 4], c[:, 5]
    ok = bool(np.all((x <= hi + e) & (x >= lo - e)))
    key = tuple(np.where(x >= hi, 1, np.where(x <= lo, -1, 0)).tolist())
    return np.clip(x, lo, hi).tolist(), ok, key


def gauge_plain(t0, t1, t2, c):
    """Plain form of the generated ``gauge``: (g, f) of tau (first maximum, as generated)."""
    c = np.asarray(c, dtype=float).reshape(-1, 5)
    v = c[:, 0] * t0 + c[:, 1] * t1 + c[:, 2] * t2
    cand = np.where(v > 0.0, v * c[:, 3], -v * c[:, 4])
    sign = np.where(v > 0.0, 1, -1)
    g, f = 0.0, 1
    for k in range(len(cand)):
        if cand[k] > g:
            g, f = float(cand[k]), int(sign[k] * (k + 1))
    return g, f


def setpoints_plain(u, directions, fwd, rev, inv_p, fs, signs):
    """Plain form of the generated ``setpoints``: the step 4 output rule (output.py).

    Per thruster v = direction * u; the command is round-half-away(fs * (gain * |v|)^inv_p)
    with the forward gain for v >= 0 and the reverse gain otherwise, signed like v, clamped
    to +-fs, then multiplied by the thruster's sign. The products are written as the
    generated code groups them (fs * gain is one constant when inv_p is 1), so both round
    alike.
    """
    out = []
    for x, d, kf, kr, sign in zip(u, directions, fwd, rev, signs):
        v = d * x
        gain, mag = (kf, v) if v >= 0.0 else (kr, -v)
        c = int((fs * gain) * mag + 0.5) if inv_p == 1.0 else int(fs * (gain * mag) ** inv_p
                                                                  + 0.5)
        c = min(c, fs)
        out.append((c if v >= 0.0 else -c) * (1 if sign > 0 else -1))
    return out


PLAIN = {'step': step_plain, 'step_in': step_in_plain, 'step_out': step_out_plain,
         'pseudoinverse': pseudoinverse_plain,
         'gauge': gauge_plain}
