"""``sim_trial``: the paper's section 4 trials in closed loop, through the real allocator node.

One command per scenario::

    sim_trial arc_ccw                  # fault accommodation on and off, table + plots + bags
    sim_trial square --accommodation on
    sim_trial --demo                   # short versions of all three (the README's main job)

For every run it starts three processes with `NodeProcess` (loopback-only DDS, a private domain,
``use_sim_time``): ``hybrid_allocator`` (the real node, config/sim_allocator.yaml plus the fault
belief of the run), ``sim_controller`` and ``sim_vehicle``. The vehicle steps in lock-step with
them (see vehicle_node.py), this process records the run, and all three are stopped when it is
over, on failure and on Ctrl-C (SIGINT, then SIGTERM, then SIGKILL: no orphans).

HT1 is dead on the vehicle in every run. Fault accommodation *on*: the allocator is told
s_1 = 0 (``fault_bounds`` parameter, and a latched ``thruster_faults`` message, which the bag
records so that ``replay_bag`` reproduces the run with the default parameters plus
config/sim_allocator.yaml). *Off*: it believes all four thrusters are healthy.

Output (``--output-dir``, default out/sim): ``metrics.txt`` (the on/off table), ``metrics.json``,
``<scenario>.png`` (on and off side by side), ``bags/<scenario>_<on|off>/`` (mcap),
``logs/`` (each node's output).
"""

import argparse
import contextlib
import json
import math
import os
from pathlib import Path
import sys
import time

from . import metrics
from . import scenarios
from . import vehicles
from .loop import run_in_process
from ..process import (domain_id_argument, interrupted, NoPrivateDomain, PrivateDomain,
                       ros_environment, signals_as_exceptions)

#: Scenarios of ``--demo`` (s of simulated time, and changes): a quarter of each arc, and the
#: whole square on 2.5 m sides (all four legs and back to WP0). Long enough for the fault to
#: show, short enough for two slow cores, on two vehicles.
DEMO_DURATIONS = {'arc_ccw': 30.0, 'arc_cw': 30.0, 'square': 56.0}
DEMO_CHANGES = {'square': {'side': 2.5}}
#: The vehicles ``--demo`` flies: the paper's normalised X, then one with its own geometry
#: (config/vehicles/work_class_x30.yaml: newtons, FLU, thrust stronger forward than reverse).
DEMO_VEHICLES = (vehicles.PAPER, 'work_class_x30')


def allocator_parameters(scenario, accommodation):
    """Return the hybrid_allocator parameters of a run (sim.vehicles: vehicle + sim + faults)."""
    return vehicles.run_parameters(scenario, accommodation)


def launch_setup(scenario, duration, health, accommodation, vehicle, params_dir):
    """Return (allocator params file, sim node parameters, health) of sim_trial.launch.py.

    The launch arguments as given (strings, read as YAML as ros2 launch reads them):
    ``duration`` 0 for the scenario's length, ``health`` empty for the first thruster dead
    (whatever the vehicle's n, as ``sim_trial``), ``vehicle`` empty for the paper's X. The
    allocator's params file is the one ``sim_trial --vehicle`` writes (:func:`write_params`),
    under ``params_dir``. Raises ValueError naming the argument.
    """
    import yaml

    def parse(name, text):
        try:
            return yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise ValueError(f'{name}:={text}: not YAML ({exc})') from exc

    duration, health = parse('duration', duration), parse('health', health)
    accommodation, vehicle = parse('accommodation', accommodation), vehicle.strip()
    if not isinstance(accommodation, bool):
        raise ValueError(f'accommodation:={accommodation!r}: true or false')
    if duration is not None and (isinstance(duration, bool)
                                 or not isinstance(duration, (int, float)) or duration < 0):
        raise ValueError(f'duration:={duration!r}: seconds >= 0 (0: the scenario length)')
    if vehicle:
        vehicles.geometry(vehicle)   # names the known vehicles when there is no such file
    overrides = {'vehicle': vehicle}
    if health is not None:
        if not isinstance(health, list) or not all(
                isinstance(h, (int, float)) and not isinstance(h, bool) for h in health):
            raise ValueError(f'health:={health!r}: a list of numbers, one per thruster')
        overrides['health'] = tuple(float(h) for h in health)
    sc = scenarios.get(scenario, float(duration) if duration else None, **overrides)
    tag = (f'{vehicle}_' if vehicle else '') + f'{sc.name}_{"on" if accommodation else "off"}'
    path = os.path.join(params_dir, f'{tag}_allocator.yaml')
    write_params(path, sc, accommodation)
    sim = {'scenario': sc.name, 'duration': float(sc.duration), 'use_sim_time': True,
           'vehicle': vehicle}
    return path, sim, [float(h) for h in sc.health]


def write_params(path, scenario, accommodation):
    """Write the hybrid_allocator params file of a run (keyed /**, as sim_trial gives it)."""
    import yaml
    with open(path, 'w') as f:
        yaml.safe_dump({'/**': {
            'ros__parameters': allocator_parameters(scenario, accommodation)}}, f)


class TrialError(RuntimeError):
    """A run that could not complete (a node died, the loop never connected)."""


def _tail(path, lines=15):
    try:
        with open(path, errors='replace') as f:
            return ''.join(f.readlines()[-lines:])
    except OSError:
        return ''


def run_dds(scenario, accommodation, out_dir, env=None, progress=None, bag=True,
            timeout=None):
    """Run one scenario through the three node processes; return (trace, info dict).

    ``progress(state_row)`` is called about every 10 s of simulated time. Raises TrialError if
    a node exits early or the run does not finish within ``timeout`` wall-clock seconds.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from ..process import NodeProcess
    from .record import Recorder, RecordError

    env = ros_environment() if env is None else env
    tag = (f'{scenario.vehicle}_' if scenario.vehicle else '') + \
        f'{scenario.name}_{"on" if accommodation else "off"}'
    out_dir = Path(out_dir)
    (out_dir / 'logs').mkdir(parents=True, exist_ok=True)
    params_path = out_dir / 'logs' / f'{tag}_allocator.yaml'
    write_params(params_path, scenario, accommodation)
    sim_args = ['-p', f'scenario:={scenario.name}', '-p', f'duration:={scenario.duration!r}',
                '-p', 'use_sim_time:=true']
    if scenario.vehicle:
        sim_args += ['-p', f'vehicle:={scenario.vehicle}']
    if scenario.side != scenarios.get(scenario.name).side:
        sim_args += ['-p', f'side:={scenario.side!r}']
    health = '[' + ', '.join(repr(float(h)) for h in scenario.health) + ']'
    procs = [
        NodeProcess('hybrid_allocator', ros_args=['--params-file', str(params_path)], env=env,
                    log_path=out_dir / 'logs' / f'{tag}_allocator.log'),
        NodeProcess('sim_controller', ros_args=sim_args, env=env,
                    log_path=out_dir / 'logs' / f'{tag}_controller.log'),
        NodeProcess('sim_vehicle', ros_args=sim_args + ['-p', f'health:={health}',
                                                        '-p', 'wait_for_go:=true',
                                                        '-p', 'exit_when_done:=false'], env=env,
                    log_path=out_dir / 'logs' / f'{tag}_vehicle.log'),
    ]
    # This process's own DDS participant must be in the nodes' domain.
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    own_context = not rclpy.ok()
    if own_context:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f'sim_trial_recorder_{os.getpid()}')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    fault_msg = scenario.allocator_fault_bounds(True) if accommodation else None
    rec = Recorder(node, fault_msg)
    wall0 = time.monotonic()
    timeout = timeout if timeout is not None else 120.0 + 2.0 * scenario.duration
    try:
        with contextlib.ExitStack() as stack:
            for p in procs:
                stack.enter_context(p)
            next_report = 0.0
            went = False
            # The vehicle stays up after its last step (exit_when_done false) so that its
            # writer can still deliver whatever the recorder has not taken yet.
            while not rec.complete(scenario.steps):
                executor.spin_once(timeout_sec=0.05)
                if not went and rec.ready():
                    rec.send_go()
                    went = True
                for p in procs:
                    if not p.running():
                        raise TrialError(f'{p.executable} exited early (code {p.proc.poll()}):'
                                         f'\n{_tail(p.log_path)}')
                if time.monotonic() - wall0 > timeout:
                    raise TrialError(f'{tag} did not finish within {timeout:g} s')
                row = rec.latest()
                if progress is not None and row is not None and row[1] >= next_report:
                    progress(row)
                    next_report = row[1] + 10.0
        try:
            trace = rec.trace(scenario, accommodation)
        except RecordError as exc:
            raise TrialError(f'{tag}: the recording is not one message per step: {exc}') \
                from exc
        info = {'unexpected_answers': rec.unexpected,
                'setpoint_mismatches': rec.check_setpoints(trace),
                'wall_time': time.monotonic() - wall0, 'steps': scenario.steps}
        if bag:
            bag_path = out_dir / 'bags' / tag
            bag_path.parent.mkdir(parents=True, exist_ok=True)
            if bag_path.exists():
                import shutil
                shutil.rmtree(bag_path)
            rec.write_bag(bag_path, trace)
            info['bag'] = str(bag_path)
        return trace, info
    finally:
        rec.close()
        executor.remove_node(node)
        node.destroy_node()
        if own_context:
            rclpy.shutdown()


def run_problems(info):
    """Return why a DDS run's trace cannot be trusted ('' if it can).

    Setpoints the vehicle applied that differ from what the allocator published, or answers the
    vehicle received when none was owed, mean the one-answer-per-state lock-step was broken:
    the trace may be shifted against its commands and is not the repeatable run.
    """
    out = []
    if info.get('setpoint_mismatches'):
        out.append(f'{info["setpoint_mismatches"]} step(s) where the vehicle applied other '
                   'setpoints than the allocator published for that step')
    if info.get('unexpected_answers'):
        out.append(f'{info["unexpected_answers"]} thruster_setpoints message(s) the vehicle '
                   'did not ask for (another publisher on the loop topics?)')
    return '; '.join(out)


def _progress_printer(tag):
    def show(row):
        t, x, y, psi = row[1], row[2], row[3], row[4]
        sp = [int(v) for v in row[9:13]]
        print(f'  [{tag}] t = {t:5.1f} s   x = {x:6.2f} m  y = {y:6.2f} m  '
              f'heading = {math.degrees(psi) % 360.0:5.1f} deg   setpoints HT1..HT4 = '
              f'{sp}', flush=True)
    return show


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _duration(text):
    """``--duration``: finite and > 0 simulated seconds (nan, inf, 0, negative: exit 2)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'{text!r}: must be a finite number of seconds > 0')
    return value


def build_parser():
    """Return the command-line parser."""
    p = argparse.ArgumentParser(
        prog='sim_trial', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    # No argparse choices: with nargs='*' Python 3.11 rejects the empty default against them.
    p.add_argument('scenario', nargs='*',
                   help=f'scenario(s) to run: {", ".join(scenarios.NAMES)} or all '
                   '(default: all; --demo: all, shortened)')
    p.add_argument('--demo', action='store_true',
                   help='short versions of all scenarios, with progress (the README main job)')
    p.add_argument('--accommodation', choices=('on', 'off', 'both'), default='both',
                   help='fault accommodation on, off or both (default both)')
    p.add_argument('--duration', type=_duration, default=None,
                   help='simulated seconds per run (default: the scenario length)')
    p.add_argument('--output-dir', default='out/sim', help='where results go (default out/sim)')
    p.add_argument('--in-process', action='store_true',
                   help='call the allocation core directly instead of the nodes (no DDS; fast)')
    p.add_argument('--vehicle', default=None,
                   help='a config/vehicles/ name to fly instead of the normalised paper X '
                   '(default: the paper X; --demo: both it and work_class_x30)')
    p.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    p.add_argument('--no-bag', action='store_true', help='do not record bags')
    p.add_argument('--domain-id', type=domain_id_argument, default=None, metavar='0..101',
                   help='ROS_DOMAIN_ID for the nodes (default: a private domain no other run '
                   'on this machine holds, never $ROS_DOMAIN_ID: the simulated vehicle must not '
                   'meet a real one)')
    return p


def main(argv=None):
    """Run the trials; exit 0 on success, 1 if a run failed, 2 bad usage, 130 on a signal."""
    # The stack holds the private domain's lock and the signal handlers for the whole run.
    with contextlib.ExitStack() as stack:
        return _main(argv, stack)


def _main(argv, stack):
    parser = build_parser()
    args = parser.parse_args(argv)
    for n in args.scenario:
        if n not in scenarios.NAMES + ('all',):
            parser.error(f'unknown scenario {n!r}; choose from {", ".join(scenarios.NAMES)}, all')
    if args.vehicle:
        from ..node.parameters import vehicle_file
        try:
            vehicle_file(args.vehicle)
        except ValueError as exc:
            parser.error(f'--vehicle: {exc}')
    names = [n for n in args.scenario if n != 'all'] or list(scenarios.NAMES)
    if 'all' in args.scenario:
        names = list(scenarios.NAMES)
    accs = {'on': [True], 'off': [False], 'both': [True, False]}[args.accommodation]
    out_dir = Path(args.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # SIGTERM/SIGHUP unwind like Ctrl-C (Terminated is a KeyboardInterrupt): nodes stopped.
    stack.enter_context(signals_as_exceptions())
    env = None
    if not args.in_process:
        domain = args.domain_id
        if domain is None:
            try:
                domain = stack.enter_context(PrivateDomain()).domain_id
            except NoPrivateDomain as exc:
                print(f'sim_trial: {exc}', file=sys.stderr)
                return 2
        env = ros_environment(domain)
    fleet = list(DEMO_VEHICLES) if args.demo and args.vehicle is None else [args.vehicle or '']
    if args.demo:
        print('Closed-loop demo (Omerdic et al. 2019, section 4): a 3.5 t work-class ROV with '
              'its front-left\nthruster HT1 dead. Fault accommodation ON: the allocator node is '
              'told s_1 = 0 and\nre-allocates to HT2..HT4 (HT1 gets setpoint 0). OFF: it '
              'believes HT1 is healthy and keeps\ncommanding it; HT1 produces nothing. '
              'Same controller, same scenario, simulated time.\nFirst on the paper vehicle '
              '(the normalised X), then on config/vehicles/' + DEMO_VEHICLES[1] + '.yaml (the '
              'same hull with\nits own thruster geometry: newtons, FLU, 30-degree X, '
              'reverse weaker than forward).\n', flush=True)
    rows, results = [], {}
    traces = {}
    runs = {}
    failures = []
    try:
        for vehicle in fleet:
            for name in names:
                dur = args.duration if args.duration is not None else (
                    DEMO_DURATIONS[name] if args.demo else None)
                changes = DEMO_CHANGES.get(name, {}) if args.demo else {}
                sc = scenarios.get(name, dur, vehicle=vehicle, **changes)
                label = f'{vehicle}/{name}' if vehicle else name
                runs[label] = sc
                for acc in accs:
                    tag = f'{label.replace("/", "_")}_{"on" if acc else "off"}'
                    print(f'{tag}: {sc.duration:g} s simulated ({sc.steps} steps), '
                          + ('in process' if args.in_process else
                             'via hybrid_allocator over DDS') + '...', flush=True)
                    if args.in_process:
                        t0 = time.monotonic()
                        trace = run_in_process(sc, acc)
                        info = {'wall_time': time.monotonic() - t0, 'steps': sc.steps}
                    else:
                        trace, info = run_dds(sc, acc, out_dir, env=env, bag=not args.no_bag,
                                              progress=_progress_printer(tag) if args.demo
                                              else None)
                    m = metrics.compute(sc, trace)
                    rows.append((label, 'on' if acc else 'off', m))
                    results[tag] = {'metrics': m, **info}
                    traces[(label, acc)] = (sc, trace)
                    bad = run_problems(info)
                    if bad:
                        failures.append(f'{tag}: {bad}')
                    print(f'{tag}: done in {info["wall_time"]:.1f} s wall'
                          + (f'  INVALID: {bad}' if bad else ''), flush=True)
    except KeyboardInterrupt:
        print('interrupted: nodes stopped', file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: B902 - see process.interrupted
        if interrupted(exc):
            print('interrupted: nodes stopped', file=sys.stderr)
            return 130
        if not isinstance(exc, (TrialError, ValueError)):
            raise
        print(f'sim_trial: {exc}', file=sys.stderr)
        return 1
    lines = ['', 'Fault accommodation (FA) on vs off, HT1 dead on the vehicle:']
    for kind in ('arc', 'square'):
        part = [r for r in rows if runs[r[0]].kind == kind]
        if part:
            lines += ['', metrics.format_table(part)]
    lines.append('')
    for label in runs:
        prefix = label.replace('/', '_')
        on = results.get(f'{prefix}_on')
        off = results.get(f'{prefix}_off')
        if on and off:
            r = metrics.ratios(on['metrics'], off['metrics'])
            key = 'radial_rms' if 'radial_rms' in r else 'cross_track_rms'
            lines.append(f'{label}: off/on = {r[key]:.1f}x ({key}), '
                         f'{r["heading_rms"]:.1f}x (heading_rms)')
    text = '\n'.join(lines)
    print(text)
    (out_dir / 'metrics.txt').write_text(text + '\n')
    with open(out_dir / 'metrics.json', 'w') as f:
        # NaN (a metric without samples) is not JSON: null.
        json.dump(_json_safe(results), f, indent=2, sort_keys=True)
    if not args.no_plots:
        from . import plots
        for label in runs:
            pair = {acc: traces[(label, acc)] for acc in accs if (label, acc) in traces}
            path = plots.plot_scenario(pair, out_dir / f'{label.replace("/", "_")}.png')
            print(f'wrote {path}')
    print(f'wrote {out_dir / "metrics.txt"} and {out_dir / "metrics.json"}'
          + ('' if args.in_process or args.no_bag else f'; bags in {out_dir / "bags"}'))
    if failures:
        # The numbers above are written for diagnosis, but they are not the trial's.
        for f in failures:
            print(f'sim_trial: run not valid: {f}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
