"""Closed-loop trials through the real hybrid_allocator node over localhost DDS.

One short arc (20 s simulated, accommodation on and off) through the three node processes, as
``sim_trial`` runs it: the lock-step loop gives exactly the in-process trace (same classes, same
floating-point operations, the node equal to the core), so the bounds of test_sim_loop.py carry
over and are asserted here on the DDS run's own metrics. Nothing in the loop waits for a
fixed time (answers are matched to states by count between sync barriers, see
vehicle_node.py), so the equality holds on a loaded machine too; only the wall time grows.
The bag it records replays through ``replay_bag`` to the same setpoints. Ctrl-C on
``sim_trial`` leaves no node behind.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
import uuid

from hybrid_allocator_ros.process import find_executable, ros_environment
from hybrid_allocator_ros.sim import metrics, scenarios
from hybrid_allocator_ros.sim.loop import run_in_process
from hybrid_allocator_ros.sim.trial import run_dds, run_problems
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def arc_runs(tmp_path_factory):
    """Run arc_ccw for 20 s with accommodation on and off through the nodes."""
    out = tmp_path_factory.mktemp('sim_dds')
    sc = scenarios.get('arc_ccw', 20.0)
    runs = {acc: run_dds(sc, acc, out, env=ros_environment()) for acc in (True, False)}
    return sc, out, runs


def test_dds_trial_equals_in_process_loop(arc_runs):
    """State, wrench and setpoints over DDS are bit-identical to the in-process loop."""
    sc, _, runs = arc_runs
    for acc, (trace, info) in runs.items():
        ref = run_in_process(sc, acc)
        assert info['unexpected_answers'] == 0 and info['setpoint_mismatches'] == 0
        assert run_problems(info) == ''
        assert np.array_equal(trace.state, ref.state)
        assert np.array_equal(trace.wrench, ref.wrench)
        assert np.array_equal(trace.setpoints, ref.setpoints)


def test_dds_trial_on_a_vehicle_with_its_own_geometry(tmp_path):
    """Over DDS on work_class_x30 (N, FLU, 30-degree X): the in-process trace, bit for bit.

    The wrench in N is mirrored FLU -> FRD exactly; the bag replays to the same setpoints with
    the run's own parameter file.
    """
    sc = scenarios.get('square', 6.0, vehicle='work_class_x30', side=2.5)
    trace, info = run_dds(sc, True, tmp_path, env=ros_environment())
    ref = run_in_process(sc, True)
    assert run_problems(info) == ''
    assert np.array_equal(trace.state, ref.state)
    assert np.array_equal(trace.wrench, ref.wrench)
    assert np.array_equal(trace.setpoints, ref.setpoints)
    assert np.abs(trace.wrench).max() > 50.0
    params = tmp_path / 'logs' / 'work_class_x30_square_on_allocator.yaml'
    cmd = [find_executable('replay_bag'), info['bag'], '--output', str(tmp_path / 'replayed'),
           '--compare', info['bag'], '--params-file', str(params)]
    res = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_dds_arc_metrics_on_vs_off(arc_runs):
    """Accommodation on: within the bounds of test_sim_loop.py; off: 5x worse or more."""
    sc, _, runs = arc_runs
    m_on = metrics.compute(sc, runs[True][0])
    m_off = metrics.compute(sc, runs[False][0])
    assert m_on['radial_max'] < 0.02 and m_on['heading_max'] < 1.0
    assert m_off['radial_rms'] > 5.0 * m_on['radial_rms']
    assert m_off['heading_rms'] > 5.0 * m_on['heading_rms']
    assert np.all(runs[True][0].setpoints[:, 0] == 0)


def test_bag_holds_the_run_and_replays_to_the_same_setpoints(arc_runs, tmp_path):
    """The mcap bag: fault first, one wrench and one setpoints per step; replay_bag agrees."""
    sc, _, runs = arc_runs
    trace, info = runs[True]
    with AnyReader([Path(info['bag'])]) as reader:
        msgs = [(c.topic, t) for c, t, _ in reader.messages()]
        sp = [list(reader.deserialize(d, c.msgtype).data) for c, _, d in reader.messages()
              if c.topic == '/thruster_setpoints']
    assert msgs[0] == ('/thruster_faults', 0)
    topics = [m[0] for m in msgs]
    assert topics.count('/wrench_cmd') == sc.steps == topics.count('/thruster_setpoints')
    assert sp == trace.setpoints.tolist()
    # The same node configuration (config/sim_allocator.yaml; the fault comes from the bag).
    cmd = [find_executable('replay_bag'), info['bag'], '--output', str(tmp_path / 'replayed'),
           '--compare', info['bag'], '--params-file', str(ROOT / 'config' / 'sim_allocator.yaml')]
    res = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_sim_allocator_yaml_is_what_the_trial_runs_and_matches_the_model(tmp_path):
    """sim_trial's params file is config/sim_allocator.yaml (+ faults), believing the truth.

    The allocator's output stage must invert the simulated thrusters: reverse_ratio is the
    model's reverse/forward thrust, thrust_exponent 2 (thrust ~ setpoint^2), the same full
    scale, and the QoS depth is the sim nodes' history depth.
    """
    from hybrid_allocator_ros.node.parameters import load_file
    from hybrid_allocator_ros.sim.model import ROVParams
    from hybrid_allocator_ros.sim.ros_common import HISTORY_DEPTH
    from hybrid_allocator_ros.sim.trial import write_params
    path = tmp_path / 'trial.yaml'
    write_params(path, scenarios.get('arc_ccw'), False)
    assert load_file(ROOT / 'config' / 'sim_allocator.yaml') == load_file(path)
    cfg = load_file(path)
    truth = ROVParams()
    assert cfg['reverse_ratio'] == [truth.reverse_ratio] * 4 == [0.75] * 4
    assert cfg['thrust_exponent'] == 2.0 and cfg['full_scale'] == truth.full_scale
    for key in ('qos_overrides./wrench_cmd.subscription.depth',
                'qos_overrides./thruster_setpoints.publisher.depth'):
        assert cfg[key] == HISTORY_DEPTH


def _marked_pids(marker):
    pids = []
    for d in os.listdir('/proc'):
        if not d.isdigit():
            continue
        try:
            with open(f'/proc/{d}/environ', 'rb') as f:
                if marker.encode() in f.read():
                    pids.append(int(d))
        except OSError:
            continue
    return pids


def test_ctrl_c_stops_every_node(tmp_path):
    """SIGINT to sim_trial mid-run: exit 130, and none of its node processes survives."""
    marker = f'SIM_TEST_MARKER={uuid.uuid4().hex}'
    env = ros_environment()
    env[marker.split('=')[0]] = marker.split('=')[1]
    proc = subprocess.Popen(
        [sys.executable, '-m', 'hybrid_allocator_ros.sim.trial', 'arc_ccw', '--duration', '600',
         '--accommodation', 'on', '--output-dir', str(tmp_path)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    log = tmp_path / 'logs' / 'arc_ccw_on_vehicle.log'
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            if log.exists() and 'loop connected' in log.read_text():
                break
            time.sleep(0.2)
        else:
            pytest.fail('the trial never started its loop')
        children = [p for p in _marked_pids(marker) if p != proc.pid]
        assert len(children) >= 3
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        assert code == 130, proc.stdout.read().decode(errors='replace')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    time.sleep(0.2)
    assert _marked_pids(marker) == []
