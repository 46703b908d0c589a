"""bench_node_latency's pairing of answers with wrenches under a changing fault state (no DDS).

The reference is a simulated node: wrenches and fault messages sent on a clock, each handled
in its own order after a random delay, every answer the allocation of its wrench under the
last fault message handled before it; some wrenches lost. The matcher sees only what the
benchmark's driver sees (send times, arrival times, setpoints) and must find the simulation's
pairing, or say that it cannot.
"""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'bench'))
import bench_node_latency as bench  # noqa: E402, I100 - found through the path above


def simulate(expect, n_wrench, n_fault, drop=0.0, seed=0, wrench_dt=2e-3, fault_dt=1e-3,
             commands=64):
    """Return (sends, keys, received, fault send times, true send, true fault) of one slice.

    Delays up to several fault periods, so that a fault message may overtake a wrench sent
    before it and the state in force lags behind the stream.
    """
    rng = np.random.default_rng(seed)
    sends = np.arange(n_wrench) * wrench_dt + rng.uniform(0, 1e-4, n_wrench)
    keys = np.arange(n_wrench) % commands
    faults = list(np.arange(n_fault) * fault_dt + 3e-4)
    # Each topic handled in order: the handling times never decrease along a topic.
    handled = np.maximum.accumulate(sends + rng.exponential(1.5e-3, n_wrench))
    applied = np.maximum.accumulate(np.array(faults) + rng.exponential(1.5e-3, n_fault))
    received, true_send, true_fault = [], [], []
    for j in range(n_wrench):
        if rng.random() < drop:
            continue
        k = int(np.searchsorted(applied, handled[j], side='right')) - 1
        received.append((handled[j] + rng.uniform(1e-5, 2e-4), expect(keys[j], k)))
        true_send.append(j)
        true_fault.append(k)
    return sends, keys, received, faults, np.array(true_send), np.array(true_fault)


def synthetic(key, k):
    """Return setpoints that name the command and the state (no two pairs alike)."""
    return (int(key), int(k), 0, 0)


def test_no_drops_pairs_every_answer_with_its_wrench_and_state():
    sends, keys, received, faults, js, ks = simulate(synthetic, 400, 800)
    m = bench.match(sends, keys, received, synthetic, faults)
    assert (m.drops, m.unknown, m.sent) == (0, 0, 400)
    np.testing.assert_array_equal(m.sends, js)
    np.testing.assert_array_equal(m.faults, ks)
    np.testing.assert_array_equal(m.latencies, [received[i][0] - sends[j]
                                                for i, j in enumerate(js)])
    assert not m.ambiguous.any()
    assert m.k_end == ks[-1]
    # Some wrenches met a state sent after them, some a state several messages old.
    assert m.behind.min() < 0 < m.behind.max()


def test_drops_are_counted_exactly_and_the_rest_paired():
    sends, keys, received, faults, js, ks = simulate(synthetic, 400, 800, drop=0.2, seed=1)
    m = bench.match(sends, keys, received, synthetic, faults)
    assert m.drops == 400 - len(js) > 40
    assert m.unknown == 0
    np.testing.assert_array_equal(m.sends, js)
    np.testing.assert_array_equal(m.faults, ks)
    assert not m.ambiguous.any()


def test_real_allocations_with_drops():
    """The core's own answers, where distinct commands can share setpoints under a state."""
    taus, _ = bench.command_table(64)
    stream = bench.FaultStream()
    for _ in range(300):
        stream.next_payload()
    model = bench.NodeModel(taus, stream.states)
    sends, keys, received, faults, js, ks = simulate(model, 150, 300, drop=0.3, seed=2)
    m = bench.match(sends, keys, received, model, faults)
    assert m.unknown == 0
    assert m.drops == 150 - len(js)
    sure = ~m.ambiguous
    np.testing.assert_array_equal(m.sends[sure], js[sure])
    # An ambiguous answer is paired with the earliest send that reproduces it: its latency is
    # an upper bound.
    assert (m.sends <= js).all()
    # Where the pairing is right the state found gives the same answer and is no later.
    right = m.sends == js
    assert (m.faults[right] <= ks[right]).all()
    for j, k, kt in zip(m.sends[right], m.faults[right], ks[right]):
        assert model(keys[j], k) == model(keys[j], kt)


def test_an_answer_no_wrench_gives_is_unmatched():
    sends, keys, received, faults, js, ks = simulate(synthetic, 100, 200, seed=3)
    received.insert(50, (received[50][0], (999, 0, 0, 0)))
    m = bench.match(sends, keys, received, synthetic, faults)
    assert m.unknown == 1
    assert m.drops == 0
    np.testing.assert_array_equal(m.sends, js)


def test_a_state_sent_after_the_answer_arrived_is_never_credited():
    # The answer is what command 0 gives under message 1, but message 1 was sent after it
    # arrived: it cannot be that allocation.
    sends, keys = np.array([0.0]), np.array([0])
    received = [(1.0, synthetic(0, 1))]
    assert bench.match(sends, keys, received, synthetic, [0.5, 1.5]).unknown == 1
    m = bench.match(sends, keys, received, synthetic, [0.5, 0.9])
    assert (m.unknown, list(m.faults)) == (0, [1])


def test_a_wrench_sent_after_the_answer_arrived_is_never_credited():
    sends, keys = np.array([0.0, 2.0]), np.array([0, 1])
    received = [(1.0, synthetic(1, -1))]
    m = bench.match(sends, keys, received, synthetic)
    assert (m.unknown, m.drops) == (1, 2)


def test_a_lost_wrench_whose_twin_answers_is_flagged_ambiguous():
    # Commands 0 and 1 give the same setpoints: when the first is lost, the second's answer
    # could be either's.
    def twins(key, k):
        return (1, int(k), 0, 0) if key < 2 else synthetic(key, k)

    sends, keys = np.arange(4) * 1.0, np.array([0, 1, 2, 3])
    received = [(1.5, twins(1, -1)), (2.5, twins(2, -1)), (3.5, twins(3, -1))]
    m = bench.match(sends, keys, received, twins)
    assert (m.drops, m.unknown) == (1, 0)
    assert list(m.sends) == [0, 2, 3]
    assert list(m.ambiguous) == [True, False, False]
    np.testing.assert_allclose(m.latencies, [1.5, 0.5, 0.5])


def test_without_faults_the_state_stays_where_it_was():
    sends, keys = np.arange(3) * 1.0, np.array([0, 1, 2])
    received = [(t + 0.5, synthetic(k, 7)) for t, k in zip(sends, keys)]
    m = bench.match(sends, keys, received, synthetic, None, k_start=7)
    assert (m.drops, m.unknown, m.k_end) == (0, 0, 7)
    assert list(m.behind) == [0, 0, 0]


def test_node_model_keeps_the_state_before_a_refused_one():
    """A state the core refuses leaves the previous one in force, as in the node."""
    refused = 3
    taus, _ = bench.command_table(8)
    states = [np.full(4, 0.5), np.full(4, 0.6), np.full(4, 0.7), np.array([1.0, 2.0, 1, 1])]
    model = bench.NodeModel(taus, states)
    with pytest.raises(ValueError):
        bench.HybridAllocator(fault_bounds=states[refused])
    for key in range(8):
        assert model(key, refused) == model(key, refused - 1)
        assert model(key, 0) == tuple(bench.HybridAllocator(fault_bounds=states[0]).allocate(
            taus[key]).setpoints_list)
    assert any(model(key, 0) != model(key, 2) for key in range(8))


@pytest.mark.parametrize('argv', [['--fault-offset', '1.0'], ['--fault-offset', '-0.1'],
                                  ['--fault-rate', '-1'], ['--fault-drift', '-0.01'],
                                  ['--fault-drift', '0.01', '--fault-same']])
def test_an_offset_rate_or_drift_out_of_range_is_a_usage_error(argv, capsys):
    """--fault-offset outside [0, 1), a negative rate or drift, or drift with same: exit 2."""
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert '--fault-' in capsys.readouterr().err


def test_a_drifting_stream_moves_each_s_i_by_about_the_deviation_and_stays_in_range():
    """--fault-drift: a random walk of s_i in [0.3, 1]; fresh draws jump by ~0.2 on average."""
    def steps(stream, m=400):
        for _ in range(m):
            stream.next_payload()
        states = np.array(stream.states)
        assert states.min() >= bench.FAULT_LOW and states.max() <= 1.0
        return np.abs(np.diff(states, axis=0))
    drift = steps(bench.FaultStream(drift=0.01))
    # |N(0, 0.01)| has mean 0.008; the clip to the range only shortens a step.
    assert 0.005 < drift.mean() < 0.009 and drift.max() < 0.06
    assert steps(bench.FaultStream()).mean() > 0.15
    # The first state is drawn as without drift: the same seed, the same first message.
    a, b = bench.FaultStream(drift=0.01), bench.FaultStream()
    assert a.next_payload() == b.next_payload()


def test_smooth_commands_follow_the_curve_in_order_through_every_region():
    """--smooth: the curve's points in order, none skipped but repeats; all three regions."""
    taus, regions = bench.command_table(256, smooth=True)
    curve = np.array(bench.smooth_curve(256))
    # Each command is a point of the curve, later than the one before.
    where = [int(np.flatnonzero((curve == t).all(axis=1))[0]) for t in taus]
    assert where == sorted(where) and len(set(where)) == len(where)
    assert len(taus) > 0.85 * 256
    assert set(regions) == {'pseudoinverse', 'fixed_point', 'outside'}
    # Consecutive commands close (the largest step of the curve), the cube's far apart.
    step = np.abs(np.diff(np.vstack([taus, taus[:1]]), axis=0)).max(axis=1)
    assert step.max() < 0.1
    drawn, _ = bench.command_table(64)
    assert np.abs(np.diff(drawn, axis=0)).max(axis=1).mean() > 0.5
    # Setpoints pairwise distinct, as the matching needs.
    answers = [tuple(bench.HybridAllocator().allocate(t).setpoints.tolist()) for t in taus]
    assert len(set(answers)) == len(answers)


def _rows(cost, node_drops=0):
    """Return results of one rate (100 Hz): relay 10 %, node0 10 %, node 10 % + ``cost``."""
    def row(target, cpu, drops=0):
        return {'target': target, 'rate_hz': 100.0, 'cpu_percent': cpu, 'drops': drops,
                'unknown': 0, 'p50_ms': 1.0, 'p99_ms': 2.0, 'faults_behind_p99': 0.0,
                'faults_behind_max': 0}
    return [row('relay', 10.0), row('node', 10.0 + cost, node_drops), row('node0', 10.0)]


DIAG = {'wrenches_sent': 2000, 'allocations': 2000, 'answers_received': 2000,
        'faults_sent': 2000, 'fault_state_changes': 2000, 'fault_state_ms_total': 400.0,
        'fault_state_ms_last': 0.2, 'fault_state_ms_max_since_start': 1.0,
        'fault_messages': 100, 'fault_message_ms_total': 40.0, 'rejected_wrench': 0,
        'rejected_faults': 0, 'internal_errors': 0}


@pytest.mark.parametrize('cost, drops, verdict, ok', [
    (3.0, 0, 'meets', True), (6.0, 0, 'misses', False),
    # Answering nothing costs nothing: a node that dropped wrenches gets no verdict.
    (0.1, 2000, 'not judged: drops', False)])
def test_the_fault_cpu_verdict(cost, drops, verdict, ok, capsys):
    """fault_report: the stream's cost against issue 9's target, and as a share of the relay's."""
    assert bench.fault_report([100.0], _rows(cost, drops), {100.0: DIAG}, 100.0) is ok
    out = capsys.readouterr().out
    assert f'({verdict} issue 9' in out
    assert f'{cost / 10.0:.2f} of the relay' in out


@pytest.mark.parametrize('same', [False, True])
def test_faults_behind_is_not_counted_with_one_state(same, capsys):
    """--fault-same: any message's state reproduces every answer, so no count is printed."""
    rows = _rows(3.0)
    rows[1].update(faults_behind_p99=2078.0, faults_behind_max=2098)
    bench.fault_report([100.0], rows, {100.0: DIAG}, 100.0, same=same)
    out = capsys.readouterr().out
    assert ('p99 2078 max 2098' in out) is not same
    assert ('faults behind at a wrench not counted (one state)' in out) is same
