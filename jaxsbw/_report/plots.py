"""Plots of the kinds in the paper's Figs. 8, 9 and 11, from a batch of surface trajectories."""

from pathlib import Path

import numpy as np

from .._files import save_figure


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    # Imported here, not at the top: the backend must be chosen before pyplot loads, and
    # matplotlib (about 0.7 s to import) is needed only by the plots, not by `import jaxsbw`.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rows(traj, labels):
    """Yield `(label, index)` for a batched trajectory, or `(label, None)` for a single one."""
    if np.ndim(traj.t) == 1:
        return [(labels[0], None)]
    return [(label, i) for i, label in enumerate(labels)]


def _get(traj, name, i):
    value = np.asarray(getattr(traj, name))
    return value if i is None else value[i]


def plot_signal(traj, labels, name, ylabel, title, path, scale=1.0):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for label, i in _rows(traj, labels):
        ax.plot(_get(traj, "t", i), scale * _get(traj, name, i), label=label, lw=1.2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_steering(traj, labels, path):
    """Fig. 9a: the handwheel angle, the front-wheel angle against its reference on their own
    scale (1/steering_ratio of the handwheel's), and the tracking error (first trajectory)."""
    plt = pyplot()
    label, i = _rows(traj, labels)[0]
    t = _get(traj, "t", i)
    fig, (hand, wheel, error) = plt.subplots(3, 1, figsize=(7, 6), sharex=True,
                                             gridspec_kw=dict(height_ratios=[1, 1, 0.7]))
    hand.plot(t, np.degrees(_get(traj, "delta_sw", i)), "C0", label="handwheel angle delta_sw")
    hand.set_ylabel("handwheel [deg]")
    fig.suptitle(f"Steering wheel and front-wheel angle ({label})", fontsize=11)
    wheel.plot(t, np.degrees(_get(traj, "delta_ref", i)), color="0.55", lw=2.6, alpha=0.6,
               label="reference delta_sw / ratio")
    wheel.plot(t, np.degrees(_get(traj, "delta_fw", i)), "C3", lw=0.9, label="front-wheel angle delta_fw")
    wheel.set_ylabel("front wheel [deg]")
    error.plot(t, np.degrees(_get(traj, "delta_ref", i) - _get(traj, "delta_fw", i)), "C2", lw=0.9,
               label="tracking error delta_ref - delta_fw")
    error.set_ylabel("error [deg]")
    error.set_xlabel("time [s]")
    for ax in (hand, wheel, error):
        ax.grid(alpha=0.3)
        # Above the curves, outside the axes: a legend inside covered the troughs.
        ax.legend(fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False,
                  borderaxespad=0.1)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def write_paper_figures(traj, labels, out_dir) -> list:
    """Write Figs. 8, 9a-c and 11 analogues as PNGs into `out_dir`; return their paths."""

    out = Path(out_dir)
    figures = [
        (out / "fig8_road_profiles.png", "w", "road height [cm]", "Road profiles (Fig. 8)", 100.0),
        (out / "fig9b_vertical_displacement.png", "x2", "front axle X2 [cm]", "Vertical displacement (Fig. 9b)", 100.0),
        (out / "fig9c_aligning_moment.png", "tau_e", "tau_e [N m]", "Self-aligning moment (Fig. 9c)", 1.0),
        (out / "fig11_feedback_torque.png", "feedback_torque", "T_fb [N m]", "Feedback torque by surface (Fig. 11)", 1.0),
    ]
    for path, name, ylabel, title, scale in figures:
        plot_signal(traj, labels, name, ylabel, title, path, scale)
    steering = out / "fig9a_steering.png"
    plot_steering(traj, labels, steering)
    return [steering] + [f[0] for f in figures]


def plot_losses(histories: dict, path, *, title: str = "") -> None:
    """Plot training curves: MSE (A^2, log scale) against iteration and against wall time.

    **Arguments:**

    - `histories`: label -> [`jaxsbw.TrainHistory`][] (from [`jaxsbw.train_mlp`][]); each
      gives a train curve and, where it has one, a dashed validation curve.
    - `path`: the PNG file to write (atomically; its folder is created).
    - `title`: the figure's title.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for label, h in histories.items():
        for ax, xs in zip(axes, (h.iteration, h.wall_time)):
            ax.semilogy(xs, h.train_mse, label=f"{label} train")
            if np.any(np.isfinite(h.val_mse)):
                ax.semilogy(xs, h.val_mse, "--", label=f"{label} validation")
    axes[0].set_xlabel("iteration")
    axes[1].set_xlabel("wall time (s, compile excluded)")
    for ax in axes:
        ax.set_ylabel("MSE (A$^2$)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_currents(t, target, network, path, *, title: str = "") -> None:
    """Plot a road-feel network against its target, as the paper's Fig. 10: the Eq. (48)
    current and the network's over time, and their difference below.

    **Arguments:**

    - `t`: `(n,)` sample times (s), e.g. `Trajectory.t`.
    - `target`, `network`: `(n,)` currents (A): Eq. (48)'s and the network's, e.g. the
      `road_feel_current` of a simulation without and with `road_feel=`.
    - `path`: the PNG file to write (atomically; its folder is created).
    - `title`: the figure's title.
    """
    plt = pyplot()
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax.plot(t, target, label="target, Eq. (48)")
    ax.plot(t, network, "--", label="network")
    ax.set_ylabel("current (A)")
    ax.legend()
    ax_err.plot(t, np.asarray(network) - np.asarray(target))
    ax_err.set_ylabel("error (A)")
    ax_err.set_xlabel("t (s)")
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_fit_torque(before, after, target, surfaces, path, *, target_label: str = "target") -> None:
    """The feedback torque (N m) with the initial and the fitted scale factors of Eq. (48),
    one row per surface, each against the fitted target: `target` is `(len(surfaces), n)` (a
    torque target, the same for both columns), or a pair `(on_before, on_after)` of such arrays
    where the target depends on the trajectory (the feel objective's reference torque), or
    `None`; `before` and `after` are batched trajectories, one row per surface."""
    plt = pyplot()
    if target is None:
        targets = (None, None)
    elif isinstance(target, tuple):
        targets = target
    else:
        targets = (target, target)
    fig, axes = plt.subplots(len(surfaces), 2, figsize=(9, 2.4 * len(surfaces)), squeeze=False)
    for i, s in enumerate(surfaces):
        t = np.asarray(after.t[i])
        for j, (traj, colour, label) in enumerate(((before, "0.3", "initial factors"), (after, "C3", "fitted factors"))):
            ax = axes[i, j]
            if targets[j] is not None:
                # Wide and pale under the simulated torque, so both show where they coincide.
                ax.plot(t, np.asarray(targets[j][i]), color="C0", lw=2.6, alpha=0.45, label=target_label, zorder=1)
            ax.plot(t, np.asarray(traj.feedback_torque[i]), color=colour, lw=0.9, label=label, zorder=2)
            ax.set_ylabel(f"{s}: torque [N m]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right", framealpha=0.85)
    axes[0, 0].set_title("initial factors", fontsize=9)
    axes[0, 1].set_title("fitted factors", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.tight_layout()
    save_figure(fig, path, dpi=80)
    plt.close(fig)


# At most this many tick labels per heat-map axis; more swept values are labelled every k-th.
MAX_TICK_LABELS = 12


def _label_cells(axis, values) -> None:
    """Ticks at the centres of equal cells, labelled with the swept values themselves."""
    positions = np.arange(len(values))
    step = max(1, int(np.ceil(len(values) / MAX_TICK_LABELS)))
    shown = positions[::step]
    axis.set_ticks(shown)
    axis.set_ticklabels([f"{values[i]:g}" for i in shown])


def heatmap_figure(data, row_values, column_values, *, row_label: str, column_label: str, value_label: str,
                   title: str = ""):
    """A heat map of `data` (`(len(row_values), len(column_values))`; `nan` left blank) with
    one equal cell per grid point, however unevenly the values are spaced, and the swept
    values as tick labels (every k-th where there are more than `MAX_TICK_LABELS`).

    **Returns:** the matplotlib `Figure` (the caller saves and closes it).
    """
    plt = pyplot()
    data = np.asarray(data, dtype=np.float64)
    rows, columns = np.asarray(row_values), np.asarray(column_values)
    if data.shape != (len(rows), len(columns)):
        raise ValueError(f"data has shape {data.shape}; the values give ({len(rows)}, {len(columns)})")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    image = ax.imshow(np.ma.masked_invalid(data), origin="lower", aspect="auto", cmap="viridis",
                      interpolation="nearest")
    fig.colorbar(image, ax=ax, label=value_label)
    _label_cells(ax.xaxis, columns)
    _label_cells(ax.yaxis, rows)
    if max(len(f"{v:g}") for v in columns) * min(len(columns), MAX_TICK_LABELS) > 40:
        ax.tick_params(axis="x", labelrotation=45)
    ax.set_xlabel(column_label)
    ax.set_ylabel(row_label)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def write_heatmaps(result, grid: dict, out) -> list:
    """One PNG per metric of a grid sweep into `out`: a heat map over the first two swept
    names (rows: the first; a line plot for one name); further swept names are fixed at their
    first value. `result` is the `SweepResult` of `grid` (name -> values, in grid order).

    **Returns:** the paths written.
    """

    plt = pyplot()
    units = result.units()
    names = list(grid)
    values = {k: np.asarray(v) for k, v in grid.items()}
    shape = tuple(len(v) for v in values.values())
    paths = []
    for metric, data in result.metrics.items():
        cube = np.asarray(data).reshape(shape)
        while cube.ndim > 2:
            cube = cube[..., 0]
        fixed = ", ".join(f"{k}={values[k][0]:g}" for k in names[2:])
        title = metric + (f" ({fixed})" if fixed else "") + "; blank = failed"
        if cube.ndim == 1:
            fig, ax = plt.subplots(figsize=(6, 4.5))
            ax.plot(values[names[0]], cube, "o-")
            ax.set_xlabel(f"{names[0]} [{units[names[0]]}]")
            ax.set_ylabel(f"{metric} [{units[metric]}]")
            ax.set_title(title)
            fig.tight_layout()
        else:
            fig = heatmap_figure(cube, values[names[0]], values[names[1]], row_label=f"{names[0]} [{units[names[0]]}]",
                                 column_label=f"{names[1]} [{units[names[1]]}]",
                                 value_label=f"{metric} [{units[metric]}]", title=title)
        path = Path(out) / f"heatmap_{metric}.png"
        save_figure(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_bode(freqs, panels: dict, title: str, path) -> None:
    """Bode plot: magnitude (dB of the gain in its unit) and phase (deg) over frequency (Hz, log
    axis), one column per panel. `panels`: panel title -> {curve label (with the gain's unit)
    -> complex gains `(len(freqs),)`}, e.g. from `jaxsbw.frequency_response`; writes a PNG to
    `path` (what `jaxsbw response` draws per surface)."""
    plt = pyplot()
    fig, axes = plt.subplots(2, len(panels), figsize=(5.5 * len(panels), 6), sharex=True, squeeze=False)
    for column, (panel, curves) in enumerate(panels.items()):
        magnitude, phase = axes[0, column], axes[1, column]
        for label, gains in curves.items():
            gains = np.asarray(gains)
            magnitude.semilogx(freqs, 20 * np.log10(np.abs(gains)), label=label)
            # Unwrapped, so a phase that keeps falling is drawn as it falls, not folded.
            phase.semilogx(freqs, np.degrees(np.unwrap(np.angle(gains))), label=label)
        magnitude.set_title(panel)
        magnitude.set_ylabel("magnitude [dB re 1 unit/unit]")
        phase.set_ylabel("phase [deg]")
        phase.set_xlabel("frequency [Hz]")
        for ax in (magnitude, phase):
            ax.grid(True, which="both", alpha=0.3)
        magnitude.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
