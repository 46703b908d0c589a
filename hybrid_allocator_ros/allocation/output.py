"""Step 4 of the hybrid method: direction, thrust-curve correction and quantisation.

Without asymmetric bounds the allocator works in normalised thrust: |u_i| <= 1 is the
thruster's rated thrust, the same both ways so that the box of eq. 6 is symmetric (the
``reverse_ratio`` model below; with ``u_min``/``u_max`` see the end). A thruster interface
wants an integer command c_i in -full_scale..+full_scale (the paper's -100..+100), and a real
thruster is not symmetric: its reverse thrust is weaker than its forward thrust. Model, per
thruster::

    thrust(c) = T_fwd (c / full_scale)^p           for c >= 0
    thrust(c) = -T_rev (|c| / full_scale)^p        for c < 0

with p = ``thrust_exponent`` (1: the command is proportional to thrust; 2: the command is
propeller speed and thrust grows with speed squared) and ``reverse_ratio`` r = T_rev / T_fwd.
The rated thrust is the weaker direction's maximum, min(T_fwd, T_rev), so that u = +-1 is
attainable both ways; the correction inverts the model:
c = full_scale * sign(v) * (|v| * min(1, r) / r_dir)^(1/p), v = direction * u, r_dir = 1 forward,
r reverse. ``direction`` (+1/-1) absorbs wiring and propeller handedness.

With asymmetric bounds (``u_min``/``u_max``, eq. 2) the normalised variable already says how
strong each direction is: u = u_max_i is full forward (+full_scale) and u = u_min_i full
reverse (-full_scale), each direction on the thrust_exponent curve::

    c = direction * full_scale * sign(u) * (|u| / bound)^(1/p),  bound = u_max_i if u >= 0
                                                                 else |u_min_i|

(the bounds are in the direction of b_i, the thruster's column of B, so ``direction`` here
only flips the command's sign for the wiring). ``reverse_ratio`` and ``u_min``/``u_max`` are
two descriptions of the same thruster: give one.
"""

import math

import numpy as np

from . import codegen
from .geometry import check_box


#: Range of thrust_exponent p accepted (thrust ~ command^p).
THRUST_EXPONENT_RANGE = (0.5, 4.0)
#: Largest full_scale: the largest magnitude an Int16MultiArray element can carry.
FULL_SCALE_MAX = 32767


class OutputStage:
    """Map normalised thruster demands u to integer setpoints (paper section 3.4, step 4)."""

    def __init__(self, n, directions=None, reverse_ratio=None, thrust_exponent=1.0,
                 full_scale=100, u_min=None, u_max=None):
        self.n = int(n)
        asymmetric = u_min is not None or u_max is not None
        if asymmetric and reverse_ratio is not None:
            raise ValueError('give reverse_ratio or u_min/u_max, not both: the asymmetric '
                             'bounds already say how strong reverse thrust is')
        self.directions = tuple(_as_list(directions, n, 1.0, 'directions'))
        for d in self.directions:
            if d not in (1.0, -1.0):
                raise ValueError(f'directions must be +1 or -1 each, got {list(self.directions)}')
        self.reverse_ratio = tuple(_as_list(reverse_ratio, n, 1.0, 'reverse_ratio'))
        for r in self.reverse_ratio:
            if not (math.isfinite(r) and r > 0.0):
                raise ValueError(
                    f'reverse_ratio must be finite and > 0 each, got {list(self.reverse_ratio)}')
        try:
            p = float(thrust_exponent)
        except (TypeError, ValueError):
            raise ValueError(f'thrust_exponent must be a number, got {thrust_exponent!r}') \
                from None
        low, high = THRUST_EXPONENT_RANGE
        if not (math.isfinite(p) and low <= p <= high):
            raise ValueError(f'thrust_exponent must be in [{low:g}, {high:g}], got '
                             f'{thrust_exponent!r}')
        self.thrust_exponent = p
        if not isinstance(full_scale, (int, float, np.integer, np.floating)) or \
                isinstance(full_scale, bool) or not math.isfinite(full_scale) or \
                int(full_scale) != full_scale or not (
                1 <= int(full_scale) <= FULL_SCALE_MAX):
            raise ValueError(f'full_scale must be an integer in 1..{FULL_SCALE_MAX}, got '
                             f'{full_scale!r}')
        self.full_scale = int(full_scale)
        if asymmetric:
            lo, hi = check_box(u_min, u_max, self.n)
            self.u_min, self.u_max = tuple(lo.tolist()), tuple(hi.tolist())
            # The direction flips the command, not the choice of curve (module docstring).
            fwd = [1.0 / h for h in self.u_max]
            rev = [1.0 / -m for m in self.u_min]
            directions = [1.0] * self.n
            signs = self.directions
        else:
            self.u_min = self.u_max = None
            # Gains on |v| for forward and reverse commands (see the module docstring).
            fwd = [min(1.0, r) for r in self.reverse_ratio]
            rev = [min(1.0, r) / r for r in self.reverse_ratio]
            directions = self.directions
            signs = [1.0] * self.n
        #: The rule's constants: per thruster direction, forward and reverse gain and sign of
        #: the command; 1 / thrust_exponent; full scale (codegen.setpoints_plain).
        self.rule = (tuple(directions), tuple(fwd), tuple(rev), 1.0 / p, self.full_scale,
                     tuple(signs))
        self._setpoints = codegen.setpoints(*self.rule)
        self.source = self._setpoints.source

    def setpoints(self, u):
        """Return the integer setpoints, as a list, for the normalised demands u.

        Rounds half away from zero and clamps to +-full_scale; u_i = 0 (a dead thruster) gives 0.
        """
        return self._setpoints(*u)

    def quantise(self, u):
        """Return the setpoints of u (any sequence of n numbers) as a NumPy int array."""
        u = [float(x) for x in u]
        if len(u) != self.n:
            raise ValueError(f'u must have {self.n} values, got {len(u)}')
        return np.array(self._setpoints(*u), dtype=np.int64)


def _as_list(values, n, default, name):
    if values is None:
        return [default] * n
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a list of {n} numbers, got {values!r}') from None
    if len(out) != n:
        raise ValueError(f'{name} must have {n} values (one per thruster), got {len(out)}')
    return out
