"""The hybrid_allocator node's parameters: declaration, type coercion and validation.

Everything here is plain data and functions on a ``{name: value}`` dictionary, so the node can
validate a proposed change without side effects: merge it into the values in force, build the
candidate allocator and node settings from the merged set, and keep them only if that succeeds.
"""

from array import array
from dataclasses import dataclass
import math
import time

from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.allocation import MODES
from hybrid_allocator_ros.allocation.allocator import WV_COND_MAX
from hybrid_allocator_ros.allocation.output import FULL_SCALE_MAX, THRUST_EXPONENT_RANGE
from hybrid_allocator_ros.allocation.solver import COND_MAX
from hybrid_allocator_ros.node import vehicle
from hybrid_allocator_ros.node.messages import BODY_FRAMES
import numpy as np
from rcl_interfaces.msg import FloatingPointRange
from rcl_interfaces.msg import IntegerRange
from rcl_interfaces.msg import ParameterDescriptor
from rcl_interfaces.msg import ParameterType
from rclpy.parameter import Parameter

#: Upper end of max_iterations. The core finishes with an exact finite step whatever the cap,
#: so more iterations buy no accuracy, only time inside the wrench callback.
MAX_ITERATIONS_CAP = 1000


@dataclass(frozen=True)
class Spec:
    """One parameter: name, default, description, range and whether it is fixed at start-up.

    The numeric range lives here and nowhere else in the node: ``low``/``high`` are the
    descriptor's closed range (what ``ros2 param describe`` shows and rclpy enforces for
    scalars), ``open_low``/``open_high`` exclude an end (checked by :func:`check_ranges`, for
    scalars and every element of an array). ``per_thruster`` arrays need one entry per
    thruster. ``type_`` is needed only where the default (an empty list) does not imply it.
    """

    name: str
    default: object
    description: str
    low: float = None
    high: float = None
    step: float = 0
    read_only: bool = False
    constraints: str = ''
    open_low: bool = False
    open_high: bool = False
    per_thruster: bool = False
    type_: object = None

    @property
    def param_type(self):
        """Return the rclpy parameter type (declared, or implied by the default value)."""
        if self.type_ is not None:
            return self.type_
        return Parameter.Type.from_parameter_value(self.default)

    def descriptor(self):
        """Return the ParameterDescriptor that ``ros2 param describe`` shows."""
        d = ParameterDescriptor(
            name=self.name, type=self.param_type.value, description=self.description,
            additional_constraints=self.constraints, read_only=self.read_only)
        floating = (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY)
        integral = (Parameter.Type.INTEGER, Parameter.Type.INTEGER_ARRAY)
        if self.low is not None and self.param_type in floating:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(self.low), to_value=float(self.high), step=float(self.step))]
        elif self.low is not None and self.param_type in integral:
            d.integer_range = [IntegerRange(
                from_value=int(self.low), to_value=int(self.high), step=int(self.step))]
        return d


#: The paper's vehicle: four thrusters, HT1..HT4 (messages and the default parameters).
PAPER_N = 4
PAPER_NAMES = ('HT1', 'HT2', 'HT3', 'HT4')

#: Values of thrusters.source.
PAPER = 'paper'
PARAMETERS = 'parameters'
URDF = 'urdf'
SOURCES = (PAPER, PARAMETERS, URDF)

#: input_timeout below this (other than 0, which disables the watchdog) is refused: the check
#: runs every 5 ms at best, so a shorter time-out would zero the thrusters between two
#: wrenches of any real controller.
MIN_INPUT_TIMEOUT = 1e-3

#: force_scale and torque_scale ends. Below 1e-9 a wrench of a few kN already overflows or
#: loses the allocator's relative precision; 1e9 covers any vehicle in N.
MIN_SCALE = 1e-9
MAX_SCALE = 1e9

_STRINGS = Parameter.Type.STRING_ARRAY
_DOUBLES = Parameter.Type.DOUBLE_ARRAY

SPECS = (
    Spec('epsilon', 1e-3,
         'Fixed-point iteration weight epsilon of eq. 15: trades the residual |B u - tau| '
         'against control effort; smaller is more exact and needs more iterations.',
         0.0, 1.0, constraints='0 < epsilon < 1', open_low=True, open_high=True),
    Spec('tol', 1e-9,
         'Stop rule of eq. 21: the fixed-point iteration stops when |Delta J| < tol.',
         0.0, 1.0, constraints='0 < tol <= 1', open_low=True),
    Spec('max_iterations', 20,
         'Cap on fixed-point iterations (eq. 16) per allocation; the core finishes with an '
         'exact finite step either way, so the cap bounds latency, not accuracy.',
         0, MAX_ITERATIONS_CAP),
    Spec('mode', 'least_squares',
         'What to allocate for a command outside the attainable set Phi: least_squares '
         '(the W_v-weighted closest attainable wrench, then least effort), truncation (the '
         'pseudoinverse solution clipped to the bounds) or scaling (the exact allocation of '
         'the largest alpha * tau inside Phi: keeps the direction of tau).',
         constraints='one of: ' + ', '.join(MODES)),
    Spec('W_v', [1.0, 1.0, 1.0],
         'Weights on (tau_X, tau_Y, tau_N) for the out-of-range approximation: 3 values '
         '(diagonal) or 9 (a 3x3 matrix, row-major). The allocator scales each row of B (and '
         'tau and W_v with it) to a largest entry of 1 and refuses a W_v whose condition '
         f'number is then over {WV_COND_MAX:g}: its weakest direction would be lost in the '
         'round-off of the strongest.',
         constraints=f'3 or 9 finite values; cond(W_v) <= {WV_COND_MAX:g} with the rows of B '
         'scaled to a largest entry of 1'),
    Spec('warm_start', True,
         'Start each fixed-point iteration from the previous solution.'),
    Spec('fault_bounds', [1.0] * PAPER_N,
         'Operator fault setting s_i per thruster, in thrusters.names order (1 healthy, 0 '
         'dead). The fault state in force is the element-wise minimum of this and the last '
         'thruster_faults message. A state in which some thrusters are nearly but not exactly '
         f'dependent (condition number over {COND_MAX:g} with the columns of B scaled by the '
         'fault weights, e.g. a thruster at s = 2e-9) is refused: no exact allocation exists '
         'in double precision.',
         0.0, 1.0, per_thruster=True,
         constraints=f'n values in [0, 1]; the state in force allocatable (every set of '
         f'thrusters with condition number <= {COND_MAX:g})'),
    Spec('directions', [1] * PAPER_N,
         'Per-thruster sign, in thrusters.names order: -1 where a thruster is wired or '
         'mounted reversed (the setpoint is negated after allocation).',
         -1, 1, 2, constraints='n values, each +1 or -1', per_thruster=True),
    Spec('reverse_ratio', [1.0] * PAPER_N,
         "Paper's normalised vehicle only (thrusters.source paper): per-thruster ratio r of "
         "maximum reverse to maximum forward thrust. u = +-1 is the weaker direction's "
         "maximum, so the stronger direction's setpoints are scaled down (by r forward when "
         'r < 1, by 1/r in reverse when r > 1). With a geometry, set thrusters.max_reverse.',
         0.0, 1e3, constraints='n values > 0; all 1 with a geometry', open_low=True,
         per_thruster=True),
    Spec('thrust_exponent', 1.0,
         'Thrust-curve correction: 1 when the setpoint is linear in thrust, 2 when it is '
         'proportional to propeller speed (thrust ~ speed^2).',
         *THRUST_EXPONENT_RANGE),
    Spec('full_scale', 100,
         'Setpoint for full thrust: setpoints are integers in -full_scale..+full_scale.',
         1, FULL_SCALE_MAX),
    Spec('body_frame', 'frd',
         'Axes of wrench_cmd and wrench_achieved: frd = the '
         "paper's body axes (x forward, y starboard, z down); flu = ROS REP-103 base_link "
         '(x forward, y left, z up), read as tau_Y = -force.y, tau_N = -torque.z (and '
         'written back the same way).',
         constraints='one of: ' + ', '.join(BODY_FRAMES)),
    Spec('force_scale', 1.0,
         'Wrench normalisation: tau_X = force.x / force_scale, tau_Y = force.y / '
         'force_scale (1.0: wrench_cmd already in the units of B, N with a geometry).',
         MIN_SCALE, MAX_SCALE, constraints=f'{MIN_SCALE:g} <= force_scale <= {MAX_SCALE:g}'),
    Spec('torque_scale', 1.0,
         'Wrench normalisation: tau_N = torque.z / torque_scale (1.0: wrench_cmd already in '
         'the units of B, N m with a geometry).',
         MIN_SCALE, MAX_SCALE, constraints=f'{MIN_SCALE:g} <= torque_scale <= {MAX_SCALE:g}'),
    Spec('input_timeout', 0.5,
         'Watchdog: no accepted wrench_cmd for this many seconds (steady clock) publishes '
         f'zero setpoints once and warns; 0 disables it; otherwise at least '
         f'{MIN_INPUT_TIMEOUT:g} s.',
         0.0, 3600.0, constraints=f'0 (disabled) or {MIN_INPUT_TIMEOUT:g}..3600 s'),
    Spec('publish_tuning', True,
         'Also publish thruster_demands (continuous u) and wrench_achieved (B u).'),
    Spec('diagnostic_period', 1.0,
         'Seconds between /diagnostics messages.',
         0.05, 60.0, read_only=True),
    Spec('batch_outputs', False,
         'Wrenches taken from a backlog in one executor wake-up (at most 1 + DRAIN_MAX) '
         'publish their outputs together after the last of them, topic by topic, not each '
         'after its own allocation: the same messages in the same order per topic, fewer '
         'hand-overs to the middleware, the earlier answers of a backlog later. replay_bag '
         'sets it for the node it starts.',
         read_only=True),
    Spec('thrusters.source', PAPER,
         "Where the thruster geometry comes from: paper (the paper's normalised X, HT1..HT4), "
         'parameters (thrusters.names/x/y/angle/max_forward/max_reverse) or urdf (the '
         'robot_description parameter, else the latched robot_description topic).',
         read_only=True, constraints='one of: ' + ', '.join(SOURCES)),
    Spec('thrusters.frame', 'frd',
         'Axes thrusters.x/y/angle are written in (thrusters.source parameters): frd (the '
         "paper's: x forward, y starboard) or flu (REP-103 base_link: x forward, y left). "
         'Independent of body_frame, the axes of the wrench, which may change at run time '
         '(a URDF is always REP-103).',
         read_only=True, constraints='one of: ' + ', '.join(BODY_FRAMES)),
    Spec('thrusters.names', [],
         'Thruster names in allocation order (every per-thruster parameter and message uses '
         'it). paper: empty (HT1..HT4) or 4 names; parameters: n names, 3 <= n <= 6; urdf: '
         'empty (every joint named thrusters.urdf_prefix*, in natural order) or the joints.',
         read_only=True, constraints='unique names', type_=_STRINGS),
    Spec('thrusters.x', [],
         'Thruster positions x [m] in the thrusters.frame axes (thrusters.source parameters).',
         read_only=True, constraints='n finite values', type_=_DOUBLES),
    Spec('thrusters.y', [],
         'Thruster positions y [m] in the thrusters.frame axes (thrusters.source parameters).',
         read_only=True, constraints='n finite values', type_=_DOUBLES),
    Spec('thrusters.angle', [],
         'Direction of the positive (forward) thrust of each thruster [rad], from +x toward +y '
         'in the thrusters.frame axes (thrusters.source parameters).',
         read_only=True, constraints='n finite values', type_=_DOUBLES),
    Spec('thrusters.max_forward', [],
         'Maximum forward thrust [N] per thruster (parameters and urdf sources): u_i = F_i / '
         'max_forward_i, setpoint +full_scale.',
         read_only=True, constraints='n values > 0', type_=_DOUBLES),
    Spec('thrusters.max_reverse', [],
         'Maximum reverse thrust [N] per thruster (parameters and urdf sources): u_i >= '
         '-max_reverse_i / max_forward_i, setpoint -full_scale.',
         read_only=True, constraints='n values > 0', type_=_DOUBLES),
    Spec('thrusters.urdf_prefix', 'thruster',
         'urdf source: thrusters are the joints whose name starts with this.',
         read_only=True),
    Spec('thrusters.base_link', 'base_link',
         'urdf source: the body link the thruster positions and axes are composed up to.',
         read_only=True),
    Spec('robot_description', '',
         'urdf source: the URDF; empty: wait for the latched robot_description topic.',
         read_only=True),
    Spec('output.order', [],
         'Driver order of thruster_setpoints and thruster_forces: the thrusters.names in the '
         'order the driver wants them (empty: allocation order).',
         read_only=True, constraints='empty or a permutation of thrusters.names',
         type_=_STRINGS),
)

SPEC_BY_NAME = {s.name: s for s in SPECS}

#: rclpy types that a parameter of the given type accepts and converts (``ros2 param set``
#: parses its argument as YAML, so ``1`` arrives as an INTEGER even for a double parameter,
#: and a YAML file written by a tool may hold ``100.0`` for an integer one).
_COERCIBLE = {
    Parameter.Type.DOUBLE: (Parameter.Type.INTEGER,),
    Parameter.Type.DOUBLE_ARRAY: (Parameter.Type.INTEGER_ARRAY,),
    Parameter.Type.INTEGER: (Parameter.Type.DOUBLE,),
    Parameter.Type.INTEGER_ARRAY: (Parameter.Type.DOUBLE_ARRAY,),
}


_ARRAYS = (Parameter.Type.BYTE_ARRAY, Parameter.Type.BOOL_ARRAY, Parameter.Type.INTEGER_ARRAY,
           Parameter.Type.DOUBLE_ARRAY, Parameter.Type.STRING_ARRAY)


def _integral(v):
    return math.isfinite(v) and float(v).is_integer()


def coerce(parameter):
    """Return ``parameter`` converted to the type its spec declares, when that is lossless.

    Integers become doubles for double (array) parameters; doubles with integral values
    (``100.0``) become integers for integer (array) parameters. Anything else (a parameter
    this node does not own, ``99.5`` for an integer, a type that does not convert) is
    returned unchanged, for rclpy's own type check to refuse with its reason ("Wrong
    parameter type, expected 'Type.INTEGER' got 'Type.DOUBLE'").
    """
    spec = SPEC_BY_NAME.get(parameter.name)
    if spec is None or parameter.type_ == spec.param_type:
        return parameter
    if spec.param_type in _ARRAYS and parameter.type_ in _ARRAYS and len(parameter.value) == 0:
        # YAML's [] has no element type (rclpy reads it as a byte array).
        return Parameter(parameter.name, spec.param_type, [])
    if parameter.type_ not in _COERCIBLE.get(spec.param_type, ()):
        return parameter
    value = parameter.value
    if spec.param_type == Parameter.Type.DOUBLE:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(value))
    if spec.param_type == Parameter.Type.DOUBLE_ARRAY:
        return Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value])
    if spec.param_type == Parameter.Type.INTEGER:
        if _integral(value):
            return Parameter(parameter.name, Parameter.Type.INTEGER, int(value))
        return parameter
    if all(_integral(v) for v in value):
        return Parameter(parameter.name, Parameter.Type.INTEGER_ARRAY, [int(v) for v in value])
    return parameter


def coerce_message(msg):
    """Return an rcl_interfaces Parameter message coerced like :func:`coerce`."""
    return coerce(Parameter.from_parameter_msg(msg)).to_parameter_msg()


@dataclass(frozen=True)
class Settings:
    """The node's settings that are not part of the allocator.

    ``geometry`` is the vehicle's ThrusterGeometry (None: the paper's normalised X);
    ``output_index[k]`` is the allocation index of the k-th driver output (None: identity).
    """

    force_scale: float
    torque_scale: float
    body_frame: str
    input_timeout: float
    publish_tuning: bool
    diagnostic_period: float
    thruster_names: tuple
    full_scale: int
    max_iterations: int
    geometry: object = None
    output_index: tuple = None

    @property
    def n(self):
        """Return the number of thrusters."""
        return len(self.thruster_names)

    def forces(self, u):
        """Return the thrusts [N] of normalised demands u (u itself for the paper's vehicle)."""
        if self.geometry is None:
            return [float(v) for v in u]
        return self.geometry.forces(u)

    def to_output(self, values):
        """Return per-thruster ``values`` (allocation order) in the driver's output order."""
        if self.output_index is None:
            return values
        return [values[i] for i in self.output_index]


def check_ranges(values, names=None):
    """Raise ValueError for a number outside its spec's range (open ends as the spec says).

    The one home of every parameter range: rclpy checks the descriptors' closed ranges of
    scalars set through its services, but not those of arrays, nor open ends, and the
    offline bag tools build from a parameter file without rclpy. Values that are not numbers
    are left to the specific checks.
    """
    for name in (SPEC_BY_NAME if names is None else names):
        spec = SPEC_BY_NAME[name]
        if spec.low is None:
            continue
        value = values[name]
        # Arrays arrive as lists, tuples or (through the parameter services) array.array.
        items = list(value) if isinstance(value, (list, tuple, np.ndarray, array)) else [value]
        for v in items:
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                continue
            low_ok = v > spec.low if spec.open_low else v >= spec.low
            high_ok = v < spec.high if spec.open_high else v <= spec.high
            if not (low_ok and high_ok and math.isfinite(v)):
                lo = '(' if spec.open_low else '['
                hi = ')' if spec.open_high else ']'
                raise ValueError(f'{name} must lie in {lo}{spec.low:g}, {spec.high:g}{hi}, '
                                 f'got {value!r}')


def _per_thruster(values, name, n):
    """Return a per-thruster parameter as a list, or raise naming it for a wrong length."""
    items = list(values[name])
    if len(items) != n:
        raise ValueError(f'{name} needs {n} values (one per thruster, thrusters.names order), '
                         f'got {len(items)}: {items!r}')
    return items


class AwaitingDescription(ValueError):
    """thrusters.source is urdf, the parameter is empty and no robot_description arrived yet."""


def geometry_of(values, description=None):
    """Return (ThrusterGeometry or None for the paper's X, names, [(joint, reason) left out]).

    ``description`` is a URDF received on the robot_description topic (used when the
    robot_description parameter is empty). Raises ValueError naming the parameter, and
    AwaitingDescription when the URDF is still to come.
    """
    source = values['thrusters.source']
    names = tuple(values['thrusters.names'])
    geo_keys = ('thrusters.x', 'thrusters.y', 'thrusters.angle', 'thrusters.max_forward',
                'thrusters.max_reverse')
    if source == PAPER:
        given = [k for k in geo_keys if len(values[k])]
        if given or values['robot_description']:
            raise ValueError(f'{", ".join(given) or "robot_description"} set but '
                             "thrusters.source is 'paper' (the paper's normalised X): set "
                             "thrusters.source to 'parameters' or 'urdf'")
        if names and len(names) != PAPER_N:
            raise ValueError(f'thrusters.names needs {PAPER_N} names for the paper vehicle, '
                             f'got {list(names)!r}')
        return None, names or PAPER_NAMES, []
    if source == PARAMETERS:
        if values['robot_description']:
            raise ValueError("robot_description set but thrusters.source is 'parameters'")
        g = vehicle.geometry_from(names, *(values[k] for k in geo_keys),
                                  frame=values['thrusters.frame'])
        return g, g.names, []
    if source == URDF:
        given = [k for k in geo_keys[:3] if len(values[k])]
        if given:
            raise ValueError(f"{', '.join(given)} set but thrusters.source is 'urdf' (the "
                             'URDF gives positions and axes)')
        xml = values['robot_description'] or description
        if not xml:
            raise AwaitingDescription('waiting for robot_description (thrusters.source urdf)')
        from . import urdf
        g, left_out = urdf.thrusters_from_urdf(
            xml, values['thrusters.max_forward'], values['thrusters.max_reverse'],
            prefix=values['thrusters.urdf_prefix'], base_link=values['thrusters.base_link'],
            names=names)
        return g, g.names, left_out
    raise ValueError(f'thrusters.source must be one of {", ".join(SOURCES)}, got {source!r}')


def _output_index(values, names):
    order = list(values['output.order'])
    if not order:
        return None
    if sorted(order) != sorted(names):
        raise ValueError(f'output.order must be a permutation of thrusters.names {list(names)!r}'
                         f', got {order!r}')
    index = tuple(names.index(s) for s in order)
    return None if index == tuple(range(len(names))) else index


def settings_from(values, geometry=None, names=PAPER_NAMES):
    """Return the node Settings of a full parameter set, or raise ValueError naming the value.

    ``geometry`` and ``names`` are :func:`geometry_of`'s.
    """
    check_ranges(values)
    timeout = values['input_timeout']
    if 0.0 < timeout < MIN_INPUT_TIMEOUT:
        raise ValueError(f'input_timeout must be 0 (disabled) or >= {MIN_INPUT_TIMEOUT:g} s, '
                         f'got {timeout!r}')
    frame = values['body_frame']
    if frame not in BODY_FRAMES:
        raise ValueError("body_frame must be 'frd' (the paper's x forward, y starboard, "
                         f"z down) or 'flu' (REP-103: x forward, y left, z up), got {frame!r}")
    return Settings(
        force_scale=float(values['force_scale']),
        torque_scale=float(values['torque_scale']),
        body_frame=frame,
        input_timeout=float(timeout),
        publish_tuning=bool(values['publish_tuning']),
        diagnostic_period=float(values['diagnostic_period']),
        thruster_names=tuple(names),
        full_scale=int(values['full_scale']),
        max_iterations=int(values['max_iterations']),
        geometry=geometry,
        output_index=_output_index(values, tuple(names)))


def fault_bounds_in_force(values, message_bounds, n=None):
    """Return the element-wise minimum of the fault_bounds parameter and the last message."""
    n = len(values['fault_bounds']) if n is None else n
    bounds = np.asarray(_per_thruster(values, 'fault_bounds', n), dtype=float)
    check_ranges(values, ('fault_bounds',))
    if message_bounds is not None:
        bounds = np.minimum(bounds, message_bounds)
    return bounds


#: Parameters that configure the HybridAllocator itself (a change builds a new one).
ALLOCATOR_PARAMETERS = frozenset({
    'epsilon', 'tol', 'max_iterations', 'mode', 'W_v', 'warm_start', 'directions',
    'reverse_ratio', 'thrust_exponent', 'full_scale'})


def allocator_kwargs(values, geometry=None, n=PAPER_N):
    """Return the HybridAllocator keyword arguments of a full parameter set (no fault bounds).

    Raises ValueError naming the parameter. The core checks its own arguments again (its
    constructor is public API); the node's ranges are :func:`check_ranges`'.
    """
    check_ranges(values, sorted(ALLOCATOR_PARAMETERS))
    mode = values['mode']
    if mode not in MODES:
        raise ValueError(f'mode must be one of {", ".join(MODES)}, got {mode!r}')
    w_v = np.asarray(list(values['W_v']), dtype=float)
    if w_v.size == 9:
        w_v = w_v.reshape(3, 3)
    elif w_v.size != 3:
        raise ValueError(f'W_v needs 3 (diagonal) or 9 (3x3) values, got {w_v.size}')
    if not np.all(np.isfinite(w_v)):
        raise ValueError(f'W_v must be finite, got {list(values["W_v"])!r}')
    directions = _per_thruster(values, 'directions', n)
    if any(d not in (-1, 1) for d in directions):
        raise ValueError(f'directions needs values of +1 or -1, got {directions!r}')
    kwargs = {
        'epsilon': float(values['epsilon']), 'tol': float(values['tol']),
        'max_iterations': int(values['max_iterations']), 'W_v': w_v, 'mode': mode,
        'warm_start': bool(values['warm_start']), 'directions': directions,
        'thrust_exponent': float(values['thrust_exponent']),
        'full_scale': int(values['full_scale'])}
    if geometry is None:
        kwargs['reverse_ratio'] = [float(r) for r in _per_thruster(values, 'reverse_ratio', n)]
        return kwargs
    if any(float(r) != 1.0 for r in values['reverse_ratio']):
        raise ValueError('reverse_ratio is for the normalised paper vehicle; with a '
                         'geometry the reverse thrust is thrusters.max_reverse (leave '
                         f'reverse_ratio at 1), got {list(values["reverse_ratio"])!r}')
    kwargs['B'] = geometry.effectiveness()
    u_min = geometry.u_min()
    if np.any(u_min != -1.0):
        # Symmetric thrusters are the core's default box; only asymmetric ones need eq. 2's
        # general bounds.
        kwargs.update(u_min=u_min, u_max=geometry.u_max())
    return kwargs


def allocator_from(values, message_bounds=None, geometry=None, n=PAPER_N):
    """Return the HybridAllocator of a full parameter set, or raise ValueError naming the value.

    ``message_bounds`` is the last accepted thruster_faults message (or None): the allocator
    gets the fault state in force, the element-wise minimum of it and ``fault_bounds``.
    """
    kwargs = allocator_kwargs(values, geometry, n)
    return HybridAllocator(fault_bounds=fault_bounds_in_force(values, message_bounds, n),
                           **kwargs)


#: Parameters the core's per-fault-state matrices depend on (with a geometry, body_frame too:
#: it mirrors the geometry). A change to any other allocator parameter keeps them.
FAULT_STATE_PARAMETERS = frozenset({'epsilon', 'W_v'})


def fault_state_parameters(values):
    """Return the parameter names whose change needs new fault-state matrices."""
    return FAULT_STATE_PARAMETERS


@dataclass
class Candidate:
    """A validated configuration, to be put in force as it is (nothing is built twice).

    ``allocator`` is the live one itself when no allocator parameter changed, a copy sharing
    its fault states (:func:`derive`) for a solver or output change, or a new one (``built``)
    for a fault-state parameter; ``fault_bounds`` is the fault state to put in force then.
    """

    allocator: object
    settings: Settings
    fault_bounds: np.ndarray
    built: bool = False
    build_seconds: float = 0.0
    fault_state_seconds: float = None


def reconfigure(values, changed, allocator, message_bounds=None, description=None):
    """Return the Candidate of the full parameter set ``values`` after ``changed`` names.

    Raises ValueError naming the parameter. Side-effect free: ``allocator`` (the live one) is
    not modified; the candidate's fault bounds are put in force by the caller.
    """
    geometry, names, _ = geometry_of(values, description)
    settings = settings_from(values, geometry, names)
    n = len(names)
    bounds = fault_bounds_in_force(values, message_bounds, n)
    if changed & fault_state_parameters(values):
        start = time.perf_counter()
        new = allocator_from(values, message_bounds, geometry, n)
        return Candidate(new, settings, bounds, True, time.perf_counter() - start)
    if changed & ALLOCATOR_PARAMETERS:
        new = derive(allocator, values, geometry, n)
        return _with_fault_state(Candidate(new, settings, bounds))
    return _with_fault_state(Candidate(allocator, settings, bounds))


def _with_fault_state(candidate):
    """Return ``candidate`` with its fault bounds already in force, or raise the core's reason.

    The core refuses a fault state it cannot allocate exactly (``set_fault_bounds``); that
    must refuse the parameter change, not fail after it was accepted. The state goes in force
    on a copy of the allocator (``with_fault_bounds``), so the live one is untouched.
    """
    allocator = candidate.allocator
    if np.array_equal(candidate.fault_bounds, allocator.fault_bounds):
        return candidate
    start = time.perf_counter()
    candidate.allocator = allocator.with_fault_bounds(candidate.fault_bounds)
    candidate.fault_state_seconds = time.perf_counter() - start
    return candidate


def derive(allocator, values, geometry=None, n=PAPER_N):
    """Return a copy of ``allocator`` with new solver and output parameters.

    For a change that leaves the fault-state parameters alone (tol, max_iterations, mode,
    warm_start, directions, reverse_ratio, thrust_exponent, full_scale): building anew would
    put every cached fault state through its build again (issue 9), so the core's
    ``with_options`` makes a copy that shares them; the node discards ``allocator`` once the
    copy is in force.
    """
    kwargs = allocator_kwargs(values, geometry, n)
    return allocator.with_options(
        kwargs['tol'], kwargs['max_iterations'], kwargs['mode'], kwargs['warm_start'],
        **{k: kwargs[k] for k in ('directions', 'reverse_ratio', 'thrust_exponent',
                                  'full_scale') if k in kwargs})


def build(values, message_bounds=None, description=None):
    """Return ``(HybridAllocator, Settings)`` for a full parameter set, or raise ValueError.

    ``description``: a URDF from the robot_description topic (thrusters.source urdf).
    """
    geometry, names, _ = geometry_of(values, description)
    settings = settings_from(values, geometry, names)
    return allocator_from(values, message_bounds, geometry, len(names)), settings


#: Keys of a parameter file's sections that apply to this node (ROS 2 matches ``/**`` to any
#: node in any namespace; the node's own name with or without a namespace). Applied in the
#: file's order, not this one's (:func:`file_sections`).
FILE_KEYS = ('/**', 'hybrid_allocator', '/hybrid_allocator', '/**/hybrid_allocator')


def _flatten(prefix, tree, out):
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            _flatten(name + '.', value, out)
        else:
            out[name] = value


def file_sections(path):
    """Return the ``ros__parameters`` maps of a ROS 2 parameter file that apply to this node.

    In the file's order, as rcl applies them (a later section overrides an earlier one,
    whether it is the wildcard or the node's own name), as written (nested maps not
    flattened). Raises ValueError for a file that is not a parameter file, OSError for one
    that cannot be read, yaml.YAMLError for bad YAML.
    """
    import yaml
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f'{path}: not a ROS 2 parameter file')
    return [section['ros__parameters'] for key, section in data.items()
            if key in FILE_KEYS and isinstance(section, dict)
            and isinstance(section.get('ros__parameters'), dict)]


def load_file(path):
    """Return ``{name: value}`` of a ROS 2 parameter file's sections for this node.

    Nested maps are flattened to dotted names (``thrusters: {x: ...}`` is ``thrusters.x``),
    as rcl does; later sections override earlier ones. Raises ValueError for a file that is
    not a parameter file.
    """
    out = {}
    for section in file_sections(path):
        _flatten('', section, out)
    return out


def config_file(*parts):
    """Return the path of a shipped file under config/ (install share, else the source tree).

    ``config_file('vehicles', 'bluerov2_heavy.yaml')``. Raises ValueError naming the choices
    when there is no such file.
    """
    import os
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))), 'config')
    roots = [here]
    try:
        from ament_index_python.packages import get_package_share_directory
        roots.insert(0, os.path.join(get_package_share_directory('hybrid_allocator_ros'),
                                     'config'))
    except (ImportError, LookupError, ValueError, OSError):
        # Not installed, or no AMENT_PREFIX_PATH (a plain Python shell): the source tree.
        pass
    for root in roots:
        path = os.path.join(root, *parts)
        if os.path.isfile(path):
            return path
    folder = os.path.join(here, *parts[:-1])
    known = sorted(f for f in os.listdir(folder)) if os.path.isdir(folder) else []
    raise ValueError(f'no config/{"/".join(parts)} (there are: {", ".join(known)})')


def vehicle_file(name):
    """Return the path of config/vehicles/NAME.yaml (a shipped vehicle)."""
    return config_file('vehicles', f'{name}.yaml')


def values_from(parameters, values=None, origin='parameters'):
    """Return the node's full parameter set: ``values`` (default: the defaults) overridden.

    ``parameters`` is ``{dotted name: value}`` (:func:`load_file`'s); each value is coerced as
    the node coerces its start-up overrides (:func:`coerce`); names the node does not own
    (use_sim_time, qos_overrides.*) are left out. Raises ValueError naming ``origin`` and the
    parameter for a value rclpy cannot hold.
    """
    values = dict({s.name: s.default for s in SPECS} if values is None else values)
    for name, value in parameters.items():
        if name in values:
            try:
                parameter = Parameter(name, value=value)
            except TypeError as exc:
                raise ValueError(f'{origin}: {name}: {exc}') from exc
            values[name] = coerce(parameter).value
    return values


def values_from_files(*paths):
    """Return the node's full parameter set: defaults, overridden by each file in turn.

    Each file is read as the node reads its ``--params-file`` (:func:`load_file`) and applied
    with :func:`values_from`.
    """
    values = None
    for path in paths:
        values = values_from(load_file(path), values, path)
    return values_from({}, values)


def parameter_type_name(type_value):
    """Return the ROS name of a ParameterType value (for messages and documentation)."""
    names = {v: k[len('PARAMETER_'):].lower() for k, v in vars(ParameterType).items()
             if k.startswith('PARAMETER_') and isinstance(v, int)}
    return names.get(type_value, str(type_value))
