"""Plots of the kinds in the paper's Figs. 8, 9 and 11, from a batch of surface trajectories."""

import numpy as np

from ._io import save_figure


def _pyplot():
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
    plt = _pyplot()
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
    """Fig. 9a: handwheel angle and front-wheel angle (first trajectory of the batch)."""
    plt = _pyplot()
    label, i = _rows(traj, labels)[0]
    t = _get(traj, "t", i)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, np.degrees(_get(traj, "delta_sw", i)), label="handwheel angle delta_sw")
    ax.plot(t, np.degrees(_get(traj, "delta_fw", i)), label="front-wheel angle delta_fw")
    ax.plot(t, np.degrees(_get(traj, "delta_ref", i)), "--", lw=0.8, label="reference delta_sw / ratio")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("angle [deg]")
    ax.set_title(f"Steering wheel and front-wheel angle ({label})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left", framealpha=0.9)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def write_paper_figures(traj, labels, out_dir) -> list:
    """Write Figs. 8, 9a-c and 11 analogues as PNGs into `out_dir`; return their paths."""
    from pathlib import Path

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
