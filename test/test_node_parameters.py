"""The node's parameter table, coercion and validation, message conversions, diagnostics.

Without DDS.
"""

import math
import os

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Wrench
from hybrid_allocator_ros.allocation import HybridAllocator
from hybrid_allocator_ros.node import diagnostics as ros_diagnostics
from hybrid_allocator_ros.node import messages as ros_messages
from hybrid_allocator_ros.node import parameters as ros_parameters
import pytest
from rclpy.parameter import Parameter

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def config():
    """Return the ros__parameters of config/hybrid_allocator.yaml (dotted names)."""
    return ros_parameters.load_file(os.path.join(ROOT, 'config', 'hybrid_allocator.yaml'))


def defaults():
    """Return ``{name: default}`` of every declared parameter."""
    return {s.name: s.default for s in ros_parameters.SPECS}


def test_config_file_holds_every_parameter_at_its_default():
    """The YAML file and the declarations agree, value for value."""
    cfg = config()
    for name, default in defaults().items():
        assert name in cfg, name
        assert cfg[name] == default, name
    assert {n.split('.')[0] for n in set(cfg) - set(defaults())} == {'qos_overrides'}


def test_every_parameter_is_documented():
    """msg_conventions.md has a table row for every parameter."""
    with open(os.path.join(ROOT, 'msg_conventions.md')) as f:
        text = f.read()
    for name in defaults():
        assert f'| `{name}` |' in text, name


def test_descriptors():
    """Every descriptor has a description; ranges where the type allows one."""
    for spec in ros_parameters.SPECS:
        d = spec.descriptor()
        assert d.description and d.type == spec.param_type.value, spec.name
    eps = ros_parameters.SPEC_BY_NAME['epsilon'].descriptor()
    assert (eps.floating_point_range[0].from_value, eps.floating_point_range[0].to_value) == (
        0.0, 1.0)
    assert ros_parameters.SPEC_BY_NAME['diagnostic_period'].descriptor().read_only
    cap = ros_parameters.SPEC_BY_NAME['max_iterations'].descriptor().integer_range[0]
    assert (cap.from_value, cap.to_value) == (0, 1000)


def documented_ranges():
    """Return ``{name: range column}`` of msg_conventions.md's parameter table."""
    with open(os.path.join(ROOT, 'msg_conventions.md')) as f:
        rows = [line.split(' | ') for line in f if line.startswith('| `')]
    return {r[0][3:-1]: r[3] for r in rows if len(r) > 3}


@pytest.mark.parametrize('name, text', [
    ('epsilon', '(0, 1)'), ('tol', '(0, 1]'), ('max_iterations', '0..1000'),
    ('force_scale', '[1e-9, 1e9]'), ('torque_scale', '[1e-9, 1e9]'), ('full_scale', '1..32767'),
    ('thrust_exponent', '[0.5, 4]'), ('input_timeout', '0 (disabled) or [0.001, 3600] s'),
    ('diagnostic_period', '[0.05, 60] s'), ('body_frame', '`frd`, `flu`'),
])
def test_documented_range_matches_the_descriptor(name, text):
    """The table's range column states the descriptor's ends (open where validation says)."""
    assert documented_ranges()[name] == text
    spec = ros_parameters.SPEC_BY_NAME[name]
    if spec.low is not None:
        ends = [f'{v:g}'.replace('e+0', 'e').replace('e-0', 'e-')
                for v in (spec.low, spec.high)]
        assert all(e in text for e in ends), (ends, text)


@pytest.mark.parametrize('param, expected', [
    (Parameter('tol', Parameter.Type.INTEGER, 1), (Parameter.Type.DOUBLE, 1.0)),
    (Parameter('fault_bounds', Parameter.Type.INTEGER_ARRAY, [1, 0, 1, 1]),
     (Parameter.Type.DOUBLE_ARRAY, [1.0, 0.0, 1.0, 1.0])),
    (Parameter('directions', Parameter.Type.DOUBLE_ARRAY, [1.0, -1.0, 1.0, 1.0]),
     (Parameter.Type.INTEGER_ARRAY, [1, -1, 1, 1])),
    # Lossy or foreign conversions are left for rclpy's type check to refuse.
    (Parameter('directions', Parameter.Type.DOUBLE_ARRAY, [1.5, -1.0, 1.0, 1.0]),
     (Parameter.Type.DOUBLE_ARRAY, [1.5, -1.0, 1.0, 1.0])),
    # Integral doubles become integers (a YAML file holding 100.0); 99.5 stays a double.
    (Parameter('max_iterations', Parameter.Type.DOUBLE, 10.0), (Parameter.Type.INTEGER, 10)),
    (Parameter('full_scale', Parameter.Type.DOUBLE, 100.0), (Parameter.Type.INTEGER, 100)),
    (Parameter('full_scale', Parameter.Type.DOUBLE, 99.5), (Parameter.Type.DOUBLE, 99.5)),
    (Parameter('full_scale', Parameter.Type.DOUBLE, math.inf),
     (Parameter.Type.DOUBLE, math.inf)),
    (Parameter('mode', Parameter.Type.DOUBLE, 1.0), (Parameter.Type.DOUBLE, 1.0)),
    (Parameter('use_sim_time', Parameter.Type.INTEGER, 1), (Parameter.Type.INTEGER, 1)),
])
def test_coerce(param, expected):
    """Integers become doubles for double parameters, and nothing else changes type."""
    out = ros_parameters.coerce(param)
    want_type, want = expected
    got = list(out.value) if isinstance(want, list) else out.value
    assert out.type_ == want_type
    assert got == want
    as_list = (lambda v: v if isinstance(v, list) else [v])
    assert [type(v) for v in as_list(got)] == [type(v) for v in as_list(want)]


def test_build_accepts_the_defaults():
    """The default set builds, and the allocator matches one built by hand."""
    alloc, settings = ros_parameters.build(defaults())
    assert isinstance(alloc, HybridAllocator)
    assert settings.input_timeout == 0.5 and settings.full_scale == 100
    tau = (0.6, 0.35, 0.1)
    assert alloc.allocate(tau).setpoints.tolist() == \
        HybridAllocator().allocate(tau).setpoints.tolist()


@pytest.mark.parametrize('name, value', [
    ('epsilon', 0.0), ('epsilon', 1.0), ('epsilon', math.nan), ('tol', 0.0), ('tol', -1e-9),
    ('tol', math.inf), ('fault_bounds', [1.0, 1.0, 1.0]), ('fault_bounds', [1.0, -0.1, 1, 1]),
    ('fault_bounds', [1.0, math.nan, 1.0, 1.0]), ('mode', 'fast'), ('W_v', [1.0, 1.0]),
    ('W_v', [0.0, 1.0, 1.0]), ('directions', [1, 0, 1, 1]), ('directions', [1, 1, 1]),
    ('reverse_ratio', [1.0, 0.0, 1.0, 1.0]), ('force_scale', 0.0), ('torque_scale', math.inf),
    ('input_timeout', -1.0), ('input_timeout', math.nan), ('full_scale', 0),
    ('thrusters.names', ['a', 'b']), ('thrust_exponent', math.nan),
    ('input_timeout', 1e-4), ('input_timeout', 5e-324), ('force_scale', 1e-10),
    ('torque_scale', 5e-324), ('thrusters.source', 'sdf'), ('thrusters.x', [1.0] * 4),
    ('robot_description', '<robot name="r"/>'), ('output.order', ['HT1', 'HT2', 'HT3']),
    ('output.order', ['HT1', 'HT2', 'HT3', 'HT5']), ('reverse_ratio', [1.0, math.inf, 1, 1]),
    ('max_iterations', -1),
    ('max_iterations', 1001), ('max_iterations', 1000000), ('tol', 1.5),
    ('force_scale', 2e9), ('directions', [1, -3, 1, 1]), ('full_scale', 40000),
    ('body_frame', 'ned'), ('body_frame', 'FLU'), ('body_frame', ''),
])
def test_build_rejects_with_the_name(name, value):
    """Each invalid value raises ValueError, and the message names the parameter."""
    values = dict(defaults(), **{name: value})
    with pytest.raises(ValueError) as err:
        ros_parameters.build(values)
    assert name in str(err.value)


def test_fault_state_in_force_is_the_minimum():
    """min(parameter, message), element-wise."""
    values = dict(defaults(), fault_bounds=[1.0, 0.5, 1.0, 0.2])
    got = ros_parameters.fault_bounds_in_force(values, [0.0, 1.0, 0.7, 1.0])
    assert got.tolist() == [0.0, 0.5, 0.7, 0.2]
    alloc = ros_parameters.allocator_from(values, [0.0, 1.0, 0.7, 1.0])
    assert alloc.fault_bounds.tolist() == [0.0, 0.5, 0.7, 0.2]


def test_max_iterations_cap_is_accepted():
    """The top of the range builds."""
    alloc, settings = ros_parameters.build(dict(defaults(), max_iterations=1000))
    assert settings.max_iterations == 1000


def wrench(fx, fy, tz):
    """Return a geometry_msgs/Wrench with force.x, force.y and torque.z set."""
    msg = Wrench()
    msg.force.x, msg.force.y, msg.torque.z = float(fx), float(fy), float(tz)
    return msg


@pytest.mark.parametrize('frd', [(0.6, 0.35, 0.1), (-0.2, 0.0, -0.45), (0.0, -0.3, 0.0)])
def test_body_frame_flu_is_frd_with_y_and_z_negated(frd):
    """The same physical command in REP-103 axes gives bit-identical tau (zeros included)."""
    fx, fy, tz = frd
    tau_frd = ros_messages.wrench_to_tau(wrench(fx, fy, tz), 2.0, 4.0, 'frd')
    tau_flu = ros_messages.wrench_to_tau(wrench(fx, -fy, -tz), 2.0, 4.0, 'flu')
    assert tau_frd == (fx / 2.0, fy / 2.0, tz / 4.0)
    assert [math.copysign(1.0, v) for v in tau_flu] == [math.copysign(1.0, v) for v in tau_frd]
    assert tau_flu == tau_frd
    # tau_to_wrench is the inverse, frame for frame.
    back = ros_messages.tau_to_wrench(tau_flu, 2.0, 4.0, 'flu')
    assert (back.force.x, back.force.y, back.torque.z) == (fx, -fy, -tz)
    assert ros_messages.wrench_to_tau(wrench(fx, fy, tz)) == (fx, fy, tz)  # default frd


def test_body_frame_changes_the_setpoints():
    """Reading a REP-103 command as FRD would flip sway and yaw (what the parameter prevents)."""
    alloc = HybridAllocator()
    msg = wrench(0.2, 0.15, 0.1)   # in FLU: sway to port, yaw bow to port
    frd = alloc.allocate(ros_messages.wrench_to_tau(msg, body_frame='frd')).setpoints
    flu = alloc.allocate(ros_messages.wrench_to_tau(msg, body_frame='flu')).setpoints
    # 100 * 4 B^T tau / 4 by hand: HT1 = X + Y + N, HT2 = X - Y - N, HT3 = X + Y - N,
    # HT4 = X - Y + N (pseudoinverse region).
    assert frd.tolist() == [45, -5, 25, 15]
    assert flu.tolist() == [-5, 45, 15, 25]


def test_unknown_body_frame_is_refused_by_the_conversions():
    """The conversions refuse a frame they do not know rather than guess."""
    with pytest.raises(ValueError, match='body_frame'):
        ros_messages.wrench_to_tau(wrench(0, 0, 0), body_frame='ned')
    with pytest.raises(ValueError, match='body_frame'):
        ros_messages.tau_to_wrench((0, 0, 0), body_frame='base_link')


def test_output_messages_write_wrench_achieved_in_the_body_frame():
    """wrench_achieved carries B u back in the command's axes and units."""
    from rclpy.serialization import deserialize_message
    out = ros_messages.OutputMessages(4)
    tau = [0.25, -0.5, 0.125]
    frd = deserialize_message(out.fill([0] * 4, [0.0] * 4, tau, 2.0, 8.0, 'frd')[2], Wrench)
    assert (frd.force.x, frd.force.y, frd.torque.z) == (0.5, -1.0, 1.0)
    flu = deserialize_message(out.fill([0] * 4, [0.0] * 4, tau, 2.0, 8.0, 'flu')[2], Wrench)
    assert (flu.force.x, flu.force.y, flu.torque.z) == (0.5, 1.0, -1.0)
    # wrench_achieved read back as a command is tau again.
    assert ros_messages.wrench_to_tau(flu, 2.0, 8.0, 'flu') == tuple(tau)


class Result:
    """A stand-in AllocationResult: what AllocationStats.record reads."""

    def __init__(self, iterations, region='fixed_point'):
        self.iterations = iterations
        self.region = region


def status_of(stats, max_iterations):
    """Return the DiagnosticStatus of a healthy node with ``stats``."""
    return stats.status(
        names=['HT1', 'HT2', 'HT3', 'HT4'], in_force=[1.0] * 4, parameter_bounds=[1.0] * 4,
        message_bounds=None, manoeuvrability=1.0, watchdog=ros_diagnostics.ACTIVE,
        watchdog_trips=0, input_timeout=0.5, mode='least_squares',
        max_iterations=max_iterations)


def test_diagnostics_no_cap_warning_with_max_iterations_zero():
    """max_iterations 0: no allocation iterates, so nothing hits a cap; the level stays OK."""
    stats = ros_diagnostics.AllocationStats()
    assert status_of(stats, 0).level == DiagnosticStatus.OK   # empty window
    stats.record(Result(0, 'pseudoinverse'), 0)
    stats.record(Result(0, 'fixed_point'), 0)
    status = status_of(stats, 0)
    assert status.level == DiagnosticStatus.OK, status.message
    values = {kv.key: kv.value for kv in status.values}
    assert values['iterations_at_cap_in_window'] == '0'


def test_diagnostics_warn_when_an_allocation_ran_up_to_the_cap():
    """WARN for a window with an allocation at the cap it ran with, then OK again."""
    stats = ros_diagnostics.AllocationStats()
    stats.record(Result(4), 5)
    assert status_of(stats, 5).level == DiagnosticStatus.OK
    stats.record(Result(5), 5)
    stats.record(Result(2), 5)
    status = status_of(stats, 5)
    assert status.level == DiagnosticStatus.WARN
    assert 'max_iterations' in status.message
    assert {kv.key: kv.value for kv in status.values}['iterations_at_cap_in_window'] == '1'
    assert status_of(stats, 5).level == DiagnosticStatus.OK   # a new window
    # The cap in force at each allocation counts, not the one at report time.
    stats.record(Result(30), 50)
    assert status_of(stats, 10).level == DiagnosticStatus.OK


def test_offline_bag_check_follows_body_frame(tmp_path):
    """The bag tools' in-process node reads body_frame from a parameter file as the node does."""
    from hybrid_allocator_ros.bag import bagio
    from hybrid_allocator_ros.bag import offline
    path = tmp_path / 'flu.yaml'
    path.write_text('hybrid_allocator:\n  ros__parameters:\n    body_frame: flu\n'
                    '    max_iterations: 50.0\n')
    node = offline.OfflineNode(path)
    assert node.settings.body_frame == 'flu' and node.settings.max_iterations == 50
    # (0.2, -0.15, -0.1) in FLU is (0.2, 0.15, 0.1) in FRD: the by-hand setpoints above.
    assert node.wrench(bagio.make_wrench(0.2, -0.15, -0.1)).setpoints.tolist() == [
        45, -5, 25, 15]
    assert offline.OfflineNode().wrench(bagio.make_wrench(0.2, 0.15, 0.1)).setpoints.tolist() \
        == [45, -5, 25, 15]


def test_ranges_hold_for_arrays_as_the_services_deliver_them():
    """Through SetParameters an array arrives as array.array: its elements are still checked."""
    from array import array
    values = dict(defaults(), fault_bounds=array('d', [1.0, math.nan, 1.0, 1.0]))
    with pytest.raises(ValueError, match='fault_bounds'):
        ros_parameters.build(values)


class FakeClock:
    """A clock the test moves by hand (seconds)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_watchdog_rules_with_an_injected_clock():
    """Arms at the first wrench, trips once per silence, resumes; 0 disables; new timeouts."""
    from hybrid_allocator_ros.node import watchdog
    clock = FakeClock()
    dog = watchdog.Watchdog(0.5, clock=clock)
    assert dog.state == watchdog.WAITING and dog.period == 0.125
    clock.now += 10.0
    assert dog.check() is None, 'nothing to stop before the first wrench'
    assert dog.fed() is False and dog.state == watchdog.ACTIVE
    clock.now += 0.49
    assert dog.check() is None
    clock.now += 0.02
    assert dog.check() == pytest.approx(0.51) and dog.state == watchdog.TIMED_OUT
    clock.now += 5.0
    assert dog.check() is None and dog.trips == 1, 'once per silence'
    assert dog.fed() is True and dog.state == watchdog.ACTIVE
    # A new time-out counts from the moment it is set, not from the last wrench.
    clock.now += 0.4
    dog.set_timeout(0.3)
    clock.now += 0.29
    assert dog.check() is None
    clock.now += 0.02
    assert dog.check() is not None and dog.trips == 2
    dog.set_timeout(0.0)
    assert dog.state == watchdog.DISABLED
    dog.fed()
    assert dog.state == watchdog.DISABLED, 'a wrench does not re-arm a disabled watchdog'
    clock.now += 100.0
    assert dog.check() is None
    dog.set_timeout(1.0)
    assert dog.state == watchdog.ACTIVE and dog.period == watchdog.MAX_PERIOD
    assert watchdog.Watchdog(0.001, clock=clock).period == watchdog.MIN_PERIOD


@pytest.mark.parametrize('name, value', [
    ('full_scale', 1000), ('tol', 1e-6), ('max_iterations', 5), ('mode', 'scaling'),
    ('warm_start', False), ('directions', [1, -1, 1, 1]), ('reverse_ratio', [0.5, 1, 1, 1]),
    ('thrust_exponent', 2.0), ('input_timeout', 2.0), ('body_frame', 'flu'),
])
def test_a_set_that_keeps_the_fault_state_builds_nothing(name, value):
    """Solver, output and settings changes reuse the fault states (issue 9): same answers."""
    values = defaults()
    alloc = ros_parameters.build(values)[0]
    alloc.set_fault_bounds([0.5, 1.0, 1.0, 1.0])
    changed = dict(values, **{name: value}, fault_bounds=[0.5, 1.0, 1.0, 1.0])
    candidate = ros_parameters.reconfigure(changed, {name}, alloc)
    assert not candidate.built
    new = candidate.allocator
    assert new._state is alloc._state, 'the fault state was rebuilt'
    fresh = ros_parameters.build(changed)[0]
    for tau in [(0.2, 0.1, 0.05), (0.6, 0.35, 0.1), (1.5, -0.3, 0.9), (0.3, 0.6, -0.2)]:
        new.reset()
        fresh.reset()
        a, b = new.allocate(tau), fresh.allocate(tau)
        assert a.setpoints.tolist() == b.setpoints.tolist(), (name, tau)
        assert a.u.tolist() == b.u.tolist()
    # The live allocator is left as it was (validation has no side effects).
    assert alloc.output.full_scale == 100 and alloc.mode == 'least_squares'


@pytest.mark.parametrize('name, value', [('epsilon', 0.01), ('W_v', [1.0, 2.0, 1.0])])
def test_a_fault_state_parameter_builds_once(name, value):
    """Changing epsilon or W_v needs new fault-state matrices: one build, timed."""
    values = defaults()
    alloc = ros_parameters.build(values)[0]
    candidate = ros_parameters.reconfigure(dict(values, **{name: value}), {name}, alloc)
    assert candidate.built and candidate.build_seconds > 0.0
    assert candidate.allocator is not alloc


def test_diagnostics_count_fault_state_changes_and_their_cost():
    """fault_state_changes and its cost in ms, allocator builds, in the status values."""
    stats = ros_diagnostics.AllocationStats()
    stats.record_build(0.004)
    stats.record_fault_state(0.002)
    stats.record_fault_state(0.001)
    stats.record_fault_message(0.005)
    stats.record_fault_message(0.0025)
    values = {kv.key: kv.value for kv in status_of(stats, 20).values}
    assert values['fault_messages'] == '2' and values['fault_message_ms_max'] == '5'
    assert values['fault_message_ms_total'] == '7.5'
    assert values['fault_state_changes'] == '2'
    assert values['fault_state_ms_last'] == '1' and values['fault_state_ms_max'] == '2'
    assert values['fault_state_ms_total'] == '3'
    assert values['allocator_builds'] == '1' and values['allocator_build_ms_last'] == '4'


def test_load_file_flattens_and_keys_apply_under_any_namespace(tmp_path):
    """/** and nested maps: what rcl does with a parameter file, for the offline tools."""
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    thrusters:\n      source: parameters\n'
                    '    output.order: [b, a, c]\nother_node:\n  ros__parameters:\n'
                    '    epsilon: 0.5\n')
    assert ros_parameters.load_file(path) == {'thrusters.source': 'parameters',
                                              'output.order': ['b', 'a', 'c']}
    values = ros_parameters.values_from_files(path)
    assert values['epsilon'] == 1e-3 and values['thrusters.source'] == 'parameters'


def test_every_shipped_params_file_applies_under_any_namespace():
    """Keyed /** (a file keyed by the node name is silently ignored under -r __ns:=/rov)."""
    import glob
    import yaml
    files = glob.glob(os.path.join(ROOT, 'config', '*.yaml')) + \
        glob.glob(os.path.join(ROOT, 'config', 'vehicles', '*.yaml'))
    assert len(files) >= 7
    for path in files:
        with open(path) as f:
            assert list(yaml.safe_load(f)) == ['/**'], path
        # ... and every name in it is a parameter of the node (or one it does not own).
        for name in ros_parameters.load_file(path):
            assert name in ros_parameters.SPEC_BY_NAME or \
                name.split('.')[0] in ('qos_overrides', 'use_sim_time'), (path, name)


def test_package_xml_declares_the_pip_only_dependencies_by_rosdep_key():
    """Everything the package imports has a rosdep key, the pip-only ones too."""
    import xml.etree.ElementTree as ET
    root = ET.parse(os.path.join(ROOT, 'package.xml')).getroot()
    exec_deps = {e.text for e in root.findall('exec_depend')}
    test_deps = {e.text for e in root.findall('test_depend')}
    assert {'python3-rosbags-pip', 'urdfdom_py', 'launch', 'launch_ros', 'python3-numpy',
            'python3-yaml', 'ament_index_python'} <= exec_deps
    assert {'quadprog-pip', 'python3-scipy'} <= test_deps


def test_diagnostics_error_for_internal_errors_in_the_window():
    """A wrench dropped by the node's own error is ERROR in its window, then OK again."""
    stats = ros_diagnostics.AllocationStats()
    stats.internal_errors += 2
    status = status_of(stats, 0)
    assert status.level == DiagnosticStatus.ERROR
    assert '2 wrenches dropped by an internal error' in status.message
    assert status_of(stats, 0).level == DiagnosticStatus.OK


def test_diagnostics_tell_a_failed_prepare_from_a_dropped_wrench():
    """The idle work failing (prepare) is ERROR in its window and says no wrench was lost."""
    stats = ros_diagnostics.AllocationStats()
    stats.prepare_errors += 3
    status = status_of(stats, 0)
    assert status.level == DiagnosticStatus.ERROR
    assert '3 failures of the idle work ahead (prepare; no wrench lost)' in status.message
    assert 'dropped' not in status.message
    values = {v.key: v.value for v in status.values}
    assert values['prepare_errors'] == '3' and values['internal_errors'] == '0'
    assert status_of(stats, 0).level == DiagnosticStatus.OK


def _core_reason(**kwargs):
    """Return the core's own ValueError text for HybridAllocator(**kwargs)."""
    with pytest.raises(ValueError) as info:
        HybridAllocator(**kwargs)
    return str(info.value)


def test_ill_conditioned_w_v_is_refused_with_the_cores_reason():
    """cond(W_v) over WV_COND_MAX after row scaling: refused, live allocator untouched."""
    from hybrid_allocator_ros.allocation.allocator import WV_COND_MAX
    import numpy as np
    values = defaults()
    alloc = ros_parameters.build(values)[0]
    w_v = [1.0, 1.0, 1e-5]
    # By hand: the paper's B has rows with largest |entry| m_k, W_v' = W_v diag(m_k).
    m = np.abs(alloc.B).max(axis=1)
    cond = np.linalg.cond(np.diag(w_v) @ np.diag(m))
    assert cond > WV_COND_MAX
    with pytest.raises(ValueError) as info:
        ros_parameters.reconfigure(dict(values, W_v=w_v), {'W_v'}, alloc)
    assert str(info.value) == _core_reason(W_v=np.asarray(w_v))
    assert f'{cond:.3g}' in str(info.value) and f'{WV_COND_MAX:g}' in str(info.value)
    assert alloc.W_v.tolist() == np.eye(3).tolist()
    # Just inside the limit it is accepted (and works).
    # cond(diag(1, 1, x) diag(m)) = max(m_X, m_Y) / (x m_N) for a small x: half the limit.
    ok = [1.0, 1.0, float(max(m[0], m[1]) / (m[2] * 0.5 * WV_COND_MAX))]
    assert np.linalg.cond(np.diag(ok) @ np.diag(m)) == pytest.approx(0.5 * WV_COND_MAX)
    candidate = ros_parameters.reconfigure(dict(values, W_v=ok), {'W_v'}, alloc)
    assert np.all(np.isfinite(candidate.allocator.allocate((2.0, 1.0, 0.5)).u))
    # The descriptor says so.
    spec = ros_parameters.SPEC_BY_NAME['W_v']
    assert f'{WV_COND_MAX:g}' in spec.constraints and f'{WV_COND_MAX:g}' in spec.description


def test_fault_bounds_the_core_refuses_are_refused_by_validation():
    """A fault state with nearly dependent thrusters: refused at validation, nothing changed."""
    from hybrid_allocator_ros.allocation.solver import COND_MAX
    values = ros_parameters.values_from_files(ros_parameters.vehicle_file('six_thruster'))
    alloc, settings = ros_parameters.build(values)
    bounds = [2e-9, 1.0, 1.0, 1.0, 1.0, 1.0]
    kwargs = ros_parameters.allocator_kwargs(values, settings.geometry, 6)
    reason = _core_reason(fault_bounds=bounds, **kwargs)
    assert 'condition number' in reason
    builds = alloc.fault_state_builds
    with pytest.raises(ValueError) as info:
        ros_parameters.reconfigure(dict(values, fault_bounds=bounds), {'fault_bounds'}, alloc)
    assert str(info.value) == reason
    assert alloc.fault_bounds.tolist() == [1.0] * 6 and alloc.fault_state_builds == builds
    # An allocatable change goes in force on the candidate only, built once and timed.
    good = [0.5, 1.0, 1.0, 1.0, 1.0, 1.0]
    candidate = ros_parameters.reconfigure(dict(values, fault_bounds=good), {'fault_bounds'},
                                           alloc)
    assert candidate.allocator.fault_bounds.tolist() == good
    assert candidate.fault_state_seconds is not None and candidate.fault_state_seconds > 0
    assert alloc.fault_bounds.tolist() == [1.0] * 6
    spec = ros_parameters.SPEC_BY_NAME['fault_bounds']
    assert f'{COND_MAX:g}' in spec.constraints
