"""Bag I/O, topic mapping, alignment and comparison of the replay tool, without DDS."""

import os
from pathlib import Path

from hybrid_allocator_ros.bag import bagio, compare, offline, scenarios
from hybrid_allocator_ros.bag.bagio import FLOAT64_ARRAY, INT16_ARRAY, WRENCH
from hybrid_allocator_ros.bag.reader import open_input_bag
from hybrid_allocator_ros.bag.topics import TopicMap
from hybrid_allocator_ros.node.messages import WrenchFields
import numpy as np
import pytest
import yaml

DATA = Path(__file__).parent / 'data'
T0 = scenarios.T0


def _setpoints(values):
    return bagio.serialize(bagio.make_array(INT16_ARRAY, values), INT16_ARRAY)


def _wrench(*tau):
    return bagio.serialize(bagio.make_wrench(*tau), WRENCH)


def write_bag(path, messages, storage='mcap'):
    """Write [(topic, t, msgtype, raw)] into a new bag."""
    with bagio.AtomicBagWriter(path, storage) as w:
        for topic, _, msgtype, _ in messages:
            w.add_topic(topic, msgtype)
        for topic, t, _, raw in messages:
            w.write(topic, t, raw)


def read_bag(path):
    reader = bagio.open_reader(path)
    try:
        return [(c.topic, t, raw) for c, t, raw in bagio.stream(reader, [])]
    finally:
        reader.close()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip_and_jazzy_metadata(tmp_path, storage):
    path = tmp_path / 'bag'
    msgs = [('/wrench_cmd', T0 + k, WRENCH, _wrench(0.1 * k, -0.2, 0.3)) for k in range(5)]
    write_bag(path, msgs, storage)
    assert read_bag(path) == [(t, s, r) for t, s, _, r in msgs]
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    # Jazzy's rosbag2 writes (and reads) version 8, with the QoS profiles as a YAML string.
    assert meta['version'] == 8
    assert meta['storage_identifier'] == storage
    topic = meta['topics_with_message_count'][0]
    assert topic['message_count'] == 5
    qos = yaml.safe_load(topic['topic_metadata']['offered_qos_profiles'])
    assert qos[0]['reliability'] == 1 and qos[0]['durability'] == 2   # reliable, volatile
    assert meta['relative_file_paths'] == [f'bag.{"mcap" if storage == "mcap" else "db3"}']
    assert [p.name for p in tmp_path.iterdir()] == ['bag']   # no temporary left behind


def test_writer_refuses_existing_output_and_leaves_nothing_on_failure(tmp_path):
    (tmp_path / 'exists').mkdir()
    with pytest.raises(bagio.BagError, match='exists'):
        bagio.AtomicBagWriter(tmp_path / 'exists')
    with pytest.raises(RuntimeError):
        with bagio.AtomicBagWriter(tmp_path / 'failed') as w:
            w.add_topic('/wrench_cmd', WRENCH)
            w.write('/wrench_cmd', T0, _wrench(0, 0, 0))
            raise RuntimeError('boom')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['exists']


def test_open_reader_reports_missing_and_corrupt_bags(tmp_path):
    with pytest.raises(bagio.BagError, match='no such bag'):
        bagio.open_reader(tmp_path / 'missing')
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 8}\n')
    with pytest.raises(bagio.BagError):
        bagio.open_reader(broken)
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(b'not an mcap file at all' * 10)
    with pytest.raises(bagio.BagError):
        bagio.open_reader(garbage)


def test_topic_map_remap_prefix_and_namespace():
    bag_topics = ['/rov/wrench_cmd', '/rov/thruster_faults', '/other']
    tmap = TopicMap(prefix='/rov')
    assert tmap.find(bag_topics, 'wrench_cmd') == '/rov/wrench_cmd'
    assert tmap.find(bag_topics, 'thruster_setpoints') is None
    tmap = TopicMap(remaps=['/other:=wrench_cmd'])
    assert tmap.find(bag_topics, 'wrench_cmd') == '/other'
    tmap = TopicMap(remaps=['/rov/wrench_cmd:=wrench_cmd'], namespace='/v1')
    assert tmap.node_topic('wrench_cmd') == '/v1/wrench_cmd'
    assert tmap.map_bag_topic('/rov/wrench_cmd') == '/v1/wrench_cmd'
    with pytest.raises(ValueError, match='several'):
        TopicMap(remaps=['/other:=/wrench_cmd']).find(['/other', '/wrench_cmd'], 'wrench_cmd')
    with pytest.raises(ValueError, match='FROM:=TO'):
        TopicMap(remaps=['/a=b'])


def test_causal_groups_line_up_live_and_replayed_outputs(tmp_path):
    # A live recording: each output logged 3 ms after its wrench; one output before the first
    # wrench (start-up), a rejected wrench (#1, no output) and a watchdog stop after #2.
    ms = 1_000_000
    msgs = [
        ('/thruster_setpoints', T0 - 5 * ms, INT16_ARRAY, _setpoints([9, 9, 9, 9])),
        ('/wrench_cmd', T0, WRENCH, _wrench(0.1, 0, 0)),
        ('/thruster_setpoints', T0 + 3 * ms, INT16_ARRAY, _setpoints([10, 10, 10, 10])),
        ('/wrench_cmd', T0 + 100 * ms, WRENCH, _wrench(float('nan'), 0, 0)),
        ('/wrench_cmd', T0 + 200 * ms, WRENCH, _wrench(0.2, 0, 0)),
        ('/thruster_setpoints', T0 + 203 * ms, INT16_ARRAY, _setpoints([20, 20, 20, 20])),
        ('/thruster_setpoints', T0 + 900 * ms, INT16_ARRAY, _setpoints([0, 0, 0, 0])),
        # Replay style: two wrenches and their outputs on one timestamp.
        ('/wrench_cmd', T0 + 1000 * ms, WRENCH, _wrench(0.3, 0, 0)),
        ('/wrench_cmd', T0 + 1000 * ms, WRENCH, _wrench(0.4, 0, 0)),
        ('/thruster_setpoints', T0 + 1000 * ms, INT16_ARRAY, _setpoints([30, 30, 30, 30])),
        ('/thruster_setpoints', T0 + 1000 * ms, INT16_ARRAY, _setpoints([40, 40, 40, 40])),
    ]
    write_bag(tmp_path / 'g', msgs)
    counts = {}
    with open_input_bag(tmp_path / 'g') as bag:
        groups = list(compare.causal_groups(bag, '/wrench_cmd', '/thruster_setpoints',
                                            INT16_ARRAY, counts=counts))
    assert counts == {'/wrench_cmd': 5, '/thruster_setpoints': 6}
    assert [g.index for g in groups] == [0, 1, 2, 3, 4]
    assert [g.outputs for g in groups] == [
        [(10,) * 4], [], [(20,) * 4, (0,) * 4], [(30,) * 4], [(40,) * 4]]
    assert np.isnan(groups[1].tau[0]) and groups[2].tau == (0.2, 0.0, 0.0)


def test_causal_groups_skip_rejected_wrenches_in_a_tie(tmp_path):
    # Replay style, all on one timestamp: wrenches #0 (NaN: the node rejects it), #1, #2
    # (inf), #3, and the two outputs #1 and #3 caused. Handing outputs out one per wrench
    # would give #1's output to #0 and #3's to #1.
    nan, inf = float('nan'), float('inf')
    msgs = [('/wrench_cmd', T0, WRENCH, _wrench(nan, 0, 0)),
            ('/wrench_cmd', T0, WRENCH, _wrench(0.1, 0, 0)),
            ('/wrench_cmd', T0, WRENCH, _wrench(0, inf, 0)),
            ('/wrench_cmd', T0, WRENCH, _wrench(0.3, 0, 0)),
            ('/thruster_setpoints', T0, INT16_ARRAY, _setpoints([10, 10, 10, 10])),
            ('/thruster_setpoints', T0, INT16_ARRAY, _setpoints([30, 30, 30, 30])),
            # A watchdog stop on the same stamp: the latest wrench's, as at a later time.
            ('/thruster_setpoints', T0, INT16_ARRAY, _setpoints([0, 0, 0, 0])),
            ('/wrench_cmd', T0 + 1, WRENCH, _wrench(nan, 0, 0)),
            ('/thruster_setpoints', T0 + 2, INT16_ARRAY, _setpoints([0, 0, 0, 0]))]
    write_bag(tmp_path / 'g', msgs)
    with open_input_bag(tmp_path / 'g') as bag:
        groups = list(compare.causal_groups(bag, '/wrench_cmd', '/thruster_setpoints',
                                            INT16_ARRAY))
    assert [g.outputs for g in groups] == [
        [], [(10,) * 4], [], [(30,) * 4, (0,) * 4], [(0,) * 4]]


def test_scenario_inputs_have_no_cross_topic_ties():
    # A fault message and a wrench on one log time have no defined order (rosbags' reader,
    # ros2 bag play): the scenarios must not depend on one.
    for name, (_, ns) in scenarios.SCENARIOS.items():
        reader = bagio.open_reader(DATA / name / 'input')
        try:
            times = {}
            for c, t, _ in bagio.stream(reader, []):
                times.setdefault(t, set()).add(c.topic)
        finally:
            reader.close()
        assert not [t for t, topics in times.items() if len(topics) > 1], name


def test_offline_parameters_are_coerced_as_the_node_coerces_them(tmp_path):
    # YAML integers for doubles, integral doubles for the integer array 'directions'.
    path = tmp_path / 'p.yaml'
    path.write_text('hybrid_allocator:\n  ros__parameters:\n    force_scale: 2\n'
                    '    directions: [1.0, 1.0, -1.0, 1.0]\n    fault_bounds: [1, 0, 1, 1]\n')
    values = offline.load_parameters(path)
    assert values['force_scale'] == 2.0 and isinstance(values['force_scale'], float)
    assert values['directions'] == [1, 1, -1, 1]
    assert all(isinstance(v, int) for v in values['directions'])
    assert values['fault_bounds'] == [1.0, 0.0, 1.0, 1.0]
    node = offline.OfflineNode(path)
    # tau = (0.4 / force_scale, 0, 0) with HT2 dead: B u = tau, u_2 = 0 gives
    # u = (0, 0, 0.4, 0.4) by hand; HT3 reversed.
    result = node.wrench(bagio.make_wrench(0.4, 0.0, 0.0))
    assert result.setpoints.tolist() == [0, 0, -40, 40]
    # A fault message: min(parameter, message); a bad one leaves the state alone.
    ok = bagio.make_array(FLOAT64_ARRAY, [0.5, 1.0, 1.0, 1.0])
    assert node.faults(ok).tolist() == [0.5, 0.0, 1.0, 1.0]
    assert node.faults(bagio.make_array(FLOAT64_ARRAY, [1.0, 1.0])).tolist() == [
        0.5, 0.0, 1.0, 1.0]
    assert node.faults(bagio.make_array(FLOAT64_ARRAY, [1.0, 2.0, 1.0, 1.0])).tolist() == [
        0.5, 0.0, 1.0, 1.0]
    # Rejected as the node rejects them: non-finite, and finite but overflowing the scale.
    assert node.wrench(bagio.make_wrench(float('nan'), 0.0, 0.0)) is None
    small = tmp_path / 'small.yaml'
    small.write_text('hybrid_allocator:\n  ros__parameters:\n    force_scale: 0.5\n')
    assert offline.OfflineNode(small).wrench(bagio.make_wrench(1.7e308, 0.0, 0.0)) is None


def test_comparison_counts_and_reports_the_first_mismatch():
    c = compare.Comparison(tolerance=1, start_ns=T0)
    c.add(0, T0, (0.1, 0, 0), [(10, 10, 10, 10)], [(10, 11, 10, 10)])   # within tolerance
    assert c.ok
    c.add(1, T0 + 2 * 10**9, (0.2, 0, 0), [(20, 20, 20, 20)], [(20, 20, 17, 20)])
    c.add(2, T0 + 3 * 10**9, (0.3, 0, 0), [(30, 30, 30, 30)], [])
    c.add(3, T0 + 4 * 10**9, (0.3, 0, 0), [], [(1, 2, 3, 4)])
    assert not c.ok
    assert (c.compared, c.mismatches, c.missing, c.extra) == (2, 3, 1, 1)
    assert c.max_diff.tolist() == [0, 1, 3, 0]
    assert c.first['index'] == 1 and c.first['new'] == (20, 20, 17, 20)
    text = c.summary()
    assert 'first mismatch: wrench #1 at 2.000000 s' in text
    assert 'HT3: 3' in text and 'REGRESSION' in text


def test_scenario_inputs_regenerate_byte_for_byte():
    assert scenarios.check_inputs(DATA) == []


def test_sweep_points_cover_the_three_regions():
    # sweep_points re-checks every point with the core; here: all three regions occur.
    for bounds in ([1.0, 1.0, 1.0, 1.0], [1.0, 0.5, 1.0, 1.0]):
        regions = [r for _, r in scenarios.sweep_points(bounds)]
        for region in ('pseudoinverse', 'fixed_point', 'outside'):
            assert regions.count(region) >= 10, (bounds, region)


def _golden_groups(path, ns=''):
    with open_input_bag(path) as bag:
        groups = {}
        for topic in ('/thruster_setpoints', '/thruster_demands'):
            msgtype = INT16_ARRAY if topic.endswith('setpoints') else FLOAT64_ARRAY
            groups[topic] = list(compare.causal_groups(bag, '/wrench_cmd', topic, msgtype))
        return groups


@pytest.mark.parametrize('scenario,golden,params', scenarios.GOLDENS)
def test_goldens_agree_with_the_core_offline(scenario, golden, params):
    """Every golden setpoint equals HybridAllocator.allocate() on the same sequence, no DDS."""
    ns = scenarios.SCENARIOS[scenario][1]
    params_file = DATA / 'params' / f'{params}.yaml' if params else None
    expected = list(offline.expected(DATA / scenario / 'input', params_file,
                                     f'{ns}/wrench_cmd', f'{ns}/thruster_faults'))
    groups = _golden_groups(DATA / scenario / golden)
    setpoints, demands = groups['/thruster_setpoints'], groups['/thruster_demands']
    assert len(setpoints) == len(expected) > 100
    for (index, _, tau, result), sp, u in zip(expected, setpoints, demands):
        assert sp.index == index and compare._same_tau(sp.tau, tau)
        if result is None:
            assert sp.outputs == [] and u.outputs == []
        else:
            assert sp.outputs == [tuple(result.setpoints.tolist())], (scenario, index, tau)
            np.testing.assert_allclose(u.outputs[0], result.u, rtol=0,
                                       atol=compare.FLOAT_TOLERANCE)


def test_fault_scenarios_hold_what_they_claim():
    # HT1 off: HT1's setpoint is 0 throughout; s_2 steps: HT2 bounded by 50 then 0.
    arc = _golden_groups(DATA / 'arc_ht1_off' / 'golden')['/thruster_setpoints']
    assert all(g.outputs[0][0] == 0 for g in arc)
    assert any(abs(g.outputs[0][1]) == 100 for g in arc)   # the arc's start saturates
    steps = _golden_groups(DATA / 'fault_steps_s2' / 'golden')['/thruster_setpoints']
    ht2 = np.array([g.outputs[0][1] for g in steps])
    assert np.abs(ht2[:100]).max() > 50
    assert np.abs(ht2[100:200]).max() == 50
    assert np.all(ht2[200:] == 0)


def test_data_stays_small():
    total = sum(f.stat().st_size for f in DATA.rglob('*') if f.is_file())
    assert total < 2 * 1024 * 1024, total


def test_convert_keeps_messages(tmp_path):
    src = DATA / 'fault_steps_s2' / 'input'
    scenarios.convert(src, tmp_path / 'sq', 'sqlite3')
    assert os.path.exists(tmp_path / 'sq' / 'sq.db3')
    assert read_bag(tmp_path / 'sq') == read_bag(src)


def _float_array(values):
    return bagio.serialize(bagio.make_array(FLOAT64_ARRAY, values), FLOAT64_ARRAY)


def _golden_like(path, demands=(0.25, -0.5, 1.0, 0.0), setpoints=(25, -50, 100, 0),
                 extra=False):
    messages = [('/wrench_cmd', T0, WRENCH, _wrench(0.1, 0.2, 0.3)),
                ('/thruster_setpoints', T0, INT16_ARRAY, _setpoints(setpoints)),
                ('/thruster_demands', T0, FLOAT64_ARRAY, _float_array(demands))]
    if extra:
        messages.append(('/thruster_setpoints', T0 + 1, INT16_ARRAY, _setpoints(setpoints)))
    write_bag(path, messages)
    return path


def test_bag_differences_keeps_the_golden_promise(tmp_path):
    golden = _golden_like(tmp_path / 'golden')
    # Last-bit differences on a float topic (what another OpenBLAS kernel gives) are within
    # the promise; 1e-9 is not (hand-picked: 1e3 x FLOAT_TOLERANCE at |u| <= 1).
    ulp = _golden_like(tmp_path / 'ulp', demands=(0.25 + 2**-54, -0.5, 1.0 - 2**-53, 0.0))
    assert (tmp_path / 'ulp' / 'ulp.mcap').read_bytes() != (
        tmp_path / 'golden' / 'golden.mcap').read_bytes()
    assert compare.bag_differences(ulp, golden) == []
    far = _golden_like(tmp_path / 'far', demands=(0.25 + 1e-9, -0.5, 1.0, 0.0))
    found = compare.bag_differences(far, golden)
    assert len(found) == 1 and '/thruster_demands' in found[0] and 'beyond' in found[0]
    # Setpoints are integers: one step is a difference; so is a missing or extra message.
    step = _golden_like(tmp_path / 'step', setpoints=(25, -50, 99, 0))
    assert compare.bag_differences(step, golden) == [
        f'message #1 (/thruster_setpoints at {T0}): bytes differ from the golden']
    longer = _golden_like(tmp_path / 'longer', extra=True)
    found = compare.bag_differences(longer, golden)
    assert '/thruster_setpoints: 2 messages, golden 1' in found
    assert any('only in new' in f for f in found)


def test_pipelined_answers_are_matched_by_count_per_topic():
    # The matching rule alone (no DDS): answers of two wrenches in flight arrive interleaved
    # across topics (DDS orders each topic, not across topics); the k-th message of every
    # awaited topic belongs to the k-th wrench.
    from collections import deque

    from hybrid_allocator_ros.bag import lockstep
    client = object.__new__(lockstep.LockstepClient)
    client.inbox = []
    client._flight = deque(['wrench #0', 'wrench #1'])
    topics = ['/thruster_setpoints', '/thruster_demands', '/wrench_achieved']
    client._queues = {t: deque() for t in topics}
    sp, dm, ac = topics
    client.inbox += [(sp, b'sp0', 0.0), (sp, b'sp1', 0.0), (dm, b'dm0', 0.0)]
    assert client._route() == []              # wrench #0 still lacks wrench_achieved
    client.inbox += [(ac, b'ac0', 0.0), (dm, b'dm1', 0.0)]
    assert client._route() == [[(sp, b'sp0', 0.0), (dm, b'dm0', 0.0), (ac, b'ac0', 0.0)]]
    client.inbox += [(ac, b'ac1', 0.0)]
    assert client._route() == [[(sp, b'sp1', 0.0), (dm, b'dm1', 0.0), (ac, b'ac1', 0.0)]]
    assert not client._flight
    # An answer no wrench in flight caused, or a message on a topic no wrench causes, is an
    # error, never attributed by guess.
    client._flight.append('wrench #2')
    client.inbox += [(sp, b'sp2', 0.0), (dm, b'dm2', 0.0), (ac, b'ac2', 0.0), (sp, b'x', 0.0)]
    with pytest.raises(lockstep.ReplayFailure, match='more outputs than wrenches'):
        client._route()
    client._flight.append('wrench #3')
    client._queues = {t: deque() for t in topics}
    client.inbox += [('/thruster_faults_in_force', b'f', 0.0)]
    with pytest.raises(lockstep.ReplayFailure, match='no wrench causes one'):
        client._route()


def test_decode_wrench_reads_what_the_typestore_reads():
    """The direct unpacking agrees with the typestore's decoder; anything else goes to it."""
    values = [0.0, -0.0, 1.5, -2.25, 1e-310, 1.7976931348623157e308, float('inf'),
              float('-inf'), float('nan'), 0.1]
    for k in range(len(values)):
        f = (values * 2)[k:k + 6]
        vector3 = bagio.TYPESTORE.types['geometry_msgs/msg/Vector3']
        msg = bagio.TYPESTORE.types[WRENCH](force=vector3(*f[:3]), torque=vector3(*f[3:]))
        for little_endian in (True, False):
            raw = bytes(bagio.TYPESTORE.serialize_cdr(msg, WRENCH, little_endian=little_endian))
            ours = bagio.decode_wrench(raw)
            theirs = bagio.TYPESTORE.deserialize_cdr(raw, WRENCH)
            assert np.array_equal(bagio.wrench_fields(ours), bagio.wrench_fields(theirs),
                                  equal_nan=True)
            # Little-endian (what rosbag2 records) takes the direct path, the rest the decoder.
            assert isinstance(ours, WrenchFields) == little_endian
    with pytest.raises(bagio.BagError, match='at t=7'):
        bagio.decode_wrench(b'\x00\x01\x00\x00' + bytes(20), lambda: 'at t=7')
