"""PNG plot of a replay comparison: golden and new setpoints per thruster over bag time.

``replay_bag --plot`` draws it from what it collected while replaying; ``replay_suite
--plot-dir`` draws it afterwards, for regressing cases only, from the case's output bag and its
golden (:func:`bag_plot_data`), so a passing case costs no plotting at all.
"""

from itertools import zip_longest

import numpy as np


def _series(values, n):
    """Stack setpoint tuples into (len, n), NaN where a side has no output (or a shorter one)."""
    out = np.full((len(values), n), np.nan)
    for k, v in enumerate(values):
        if v is not None:
            m = min(n, len(v))
            out[k, :m] = v[:m]
    return out


def plot_comparison(data, path, tolerance=0):
    """
    Write ``path`` (PNG): one panel per thruster, golden vs new, mismatches marked.

    ``data``: dict with 'times' (ns), 'golden' and 'new' (setpoint tuples or None, aligned),
    'faults' [(time ns, fault state in force)] and 'start_ns'. Fault changes are shaded.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    times = (np.asarray(data['times'], dtype=np.int64) - data['start_ns']) * 1e-9
    sizes = [len(v) for v in data['golden'] + data['new'] if v is not None]
    n = max(sizes) if sizes else 1
    golden = _series(data['golden'], n)
    new = _series(data['new'], n)
    with np.errstate(invalid='ignore'):
        bad = (np.abs(new - golden) > tolerance) | (np.isnan(new) != np.isnan(golden))
    fig, axes = plt.subplots(n, 1, sharex=True, figsize=(10, 1.9 * n + 1.0), squeeze=False)
    # Shade each interval between fault changes with its own tone, so steps stand out.
    faults = [((t - data['start_ns']) * 1e-9, s) for t, s in data['faults']]
    end = times[-1] if times.size else 0.0
    for i, ax in enumerate(axes[:, 0]):
        for k, (t0, state) in enumerate(faults):
            t1 = faults[k + 1][0] if k + 1 < len(faults) else end
            s_i = state[i] if i < len(state) else 1.0
            if s_i < 1.0:
                ax.axvspan(t0, t1, color='tab:red', alpha=0.08 + 0.22 * (1.0 - s_i), lw=0)
            ax.axvline(t0, color='tab:red', lw=0.6, ls=':')
        ax.step(times, golden[:, i], where='post', color='0.3', lw=2.2, alpha=0.6,
                label='golden')
        ax.step(times, new[:, i], where='post', color='tab:blue', lw=0.9, label='new')
        mask = bad[:, i]
        if mask.any():
            y = np.where(np.isnan(new[mask, i]), golden[mask, i], new[mask, i])
            ax.plot(times[mask], np.nan_to_num(y), 'x', color='tab:red', ms=5,
                    label=f'mismatch (> {tolerance})')
        ax.set_ylabel(f'HT{i + 1}')
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc='upper right', fontsize=8, ncol=3)
    axes[0, 0].set_title(f'thruster setpoints: golden vs new ({int(bad.any(axis=1).sum())} '
                         'mismatching messages; shaded: fault bounds < 1)')
    axes[-1, 0].set_xlabel('bag time [s]')
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def bag_plot_data(new_path, golden_path, topic_map, accepts=None):
    """
    Return ``plot_comparison``'s data for an output bag of ``replay_bag`` and its golden.

    The same pairs ``replay_bag --plot`` draws: the new bag's setpoints grouped by the wrench
    that caused them (``compare.causal_groups``: replay_bag stamps every answer with its
    wrench's log time), against the golden's by cause, or in order when the golden has no
    wrench topic. ``topic_map`` (topics.TopicMap of the case's remaps and prefix) finds the
    golden's topics; the output bag holds the node-side names. Fault shading comes from the
    node's echo (thruster_faults_in_force) in the output bag. ``accepts`` as for
    ``causal_groups`` (default: the node's check at unit scales; it only decides outputs that
    share a timestamp with several wrenches).
    """
    from .bagio import deserialize, FLOAT64_ARRAY, INT16_ARRAY
    from .compare import accepts_wrench, causal_groups, ordered_outputs
    from .reader import open_input_bag
    from ..node.messages import FAULTS_IN_FORCE_TOPIC, SETPOINTS_TOPIC, WRENCH_TOPIC

    accepts = accepts_wrench if accepts is None else accepts
    times, golden_out, new_out, faults = [], [], [], []

    def add(time_ns, golden, new):
        for g, n in zip_longest(golden, new):
            times.append(time_ns)
            golden_out.append(g)
            new_out.append(n)

    with open_input_bag(new_path) as new, open_input_bag(golden_path) as golden:
        groups = causal_groups(new, topic_map.node_topic(WRENCH_TOPIC),
                               topic_map.node_topic(SETPOINTS_TOPIC), INT16_ARRAY, accepts)
        g_setpoints = topic_map.find(golden.topics, SETPOINTS_TOPIC)
        g_wrench = topic_map.find(golden.topics, WRENCH_TOPIC)
        if g_wrench is not None:
            expected = causal_groups(golden, g_wrench, g_setpoints, INT16_ARRAY, accepts)
            for n, g in zip_longest(groups, expected):
                add((n or g).time_ns, g.outputs if g else [], n.outputs if n else [])
        else:
            ordered = (value for _, value in ordered_outputs(golden, g_setpoints, INT16_ARRAY))
            for n in groups:
                add(n.time_ns, [v for _, v in zip(n.outputs, ordered)], n.outputs)
        in_force = topic_map.node_topic(FAULTS_IN_FORCE_TOPIC)
        if in_force in new.topics:
            for _, t, raw in new.messages([in_force]):
                msg = deserialize(raw, FLOAT64_ARRAY, f'{new_path} t={t}')
                faults.append((t, tuple(msg.data.tolist())))
        start_ns = new.start_time
    return {'times': times, 'golden': golden_out, 'new': new_out, 'faults': faults,
            'start_ns': start_ns}
