"""The handwheel side's modes on the sampled model: the current loop with the column free, and
the whole loop with the road wheel (docs/choices.md, "The handwheel side's damping").

    .venv/bin/python experiments/handwheel_modes.py [--smoke]

Below both voltage limits the sampled loop with `handwheel="actuator"` is `x_{k+1} = T x_k`
(`jaxsbw.closed_loop_transition`, friction left out). Each eigenvalue `z` is read as
`s = ln(z) / Ts` (natural frequency `|s| / 2 pi`, damping ratio `-Re(s) / |s|`). Printed:

1. the current loop alone, with the column held (the two states `i`, `I` of the PI loop);
2. the handwheel side alone, the column free and the road-feel command at zero (Eq. 48's
   factors `a = b = c = 0`, so the handwheel side does not see the road wheel): every
   oscillatory mode and the slowest real one, for each driver (`"angle"`: the handwheel held
   by the robot; `"torque"`: hands off; `"hands"`: the arms), without the active damping and
   with the defaults;
3. the whole loop, `preset="sbw"` on dry: the least damped mode of the handwheel side and of
   its coupling with the road wheel (`Trajectory.limits.handwheel_mode`, the modes the
   road-wheel loop alone does not have) at V = 3-40 m/s, without and with the active damping;
4. the 4 N m driver-torque step at 40 m/s (hands then off the rim but for that torque), dry,
   flat road: the handwheel's peak and its peak-to-peak in each second, without and with the
   active damping, with and without the road wheel's voltage limit.
"""

import argparse

import numpy as np

import jaxsbw

SPEEDS = (3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
DRIVERS = ("angle", "torque", "hands")
WITHOUT = dict(fm_active_damping=0.0, fm_active_damping_slope=0.0)  # the design before


def modes(T, Ts):
    """`(f [Hz], zeta)` of every oscillatory eigenvalue (one of each pair) and of the slowest
    real one, sorted by frequency."""
    z = np.linalg.eigvals(T).astype(complex)
    z = z[np.abs(z) > 1e-9]
    s = np.log(z) / Ts
    osc = [(abs(x) / (2 * np.pi), -x.real / abs(x)) for x in s if x.imag > 1e-9]
    real = [x.real for x in s if abs(x.imag) <= 1e-9]
    slow = [(0.0, max(real))] if real else []
    return sorted(osc) + slow


def fmt(ms):
    return ", ".join(f"{f:.2f} Hz / {zeta:.3f}" if f else f"real s = {zeta:.2f} 1/s" for f, zeta in ms)


def current_loop_held(p):
    """The PI current loop with the column held: states `(i, I)` over one period."""
    Ts, R, L = float(p.ctrl_period), float(p.fm_resistance), float(p.fm_inductance)
    a = np.exp(-R * Ts / L)
    b = (1 - a) / R  # current per volt held over one period
    kp, ki = float(p.fm_kp), float(p.fm_ki)
    # i_{k+1} = a i_k + b u_k, u_k = kp (0 - i_k) + ki I_k, I_{k+1} = I_k - Ts i_k
    return np.array([[a - b * kp, b * ki], [-Ts, 1.0]])


def handwheel_alone(driver, V, **overrides):
    p = jaxsbw.paper_params("dry", preset="sbw", V=V, driver=driver, a=0.0, b=0.0, c=0.0, **overrides)
    T = np.asarray(jaxsbw.closed_loop_transition(p))
    names = jaxsbw.state_names(True, "actuator")
    rows = list(range(names.index("hw_angle"), names.index("driver_slope") + 1))  # the handwheel side
    return modes(T[np.ix_(rows, rows)], float(p.ctrl_period))


def coupled(driver, speeds, **overrides):
    return np.stack([np.asarray(jaxsbw.simulate(jaxsbw.paper_params("dry", preset="sbw", V=V, driver=driver,
                                                                    **overrides), t1=0.01).limits.handwheel_mode)
                     for V in speeds])


def step(t1, **overrides):
    p = jaxsbw.paper_params("dry", preset="sbw", V=40.0, driver="torque", steer_input="step", steer_torque_amp=4.0,
                            road_input="flat", **overrides)
    traj = jaxsbw.simulate(p, t1=t1, dt=0.01)
    t, d = np.asarray(traj.t), np.degrees(np.asarray(traj.delta_sw))
    per_second = [float(np.ptp(d[(t >= s) & (t < s + 1)])) for s in range(int(t1))]
    return float(np.abs(d).max()), float(d[-1]), per_second


def main(smoke=False, speeds=None, step_t1=None, drivers=DRIVERS):
    """Print the four sections; return `{(driver, "without" | "defaults"): least damped mode per
    speed}` and, under `"step"`, `{label: (peak, final (deg), peak-to-peak per second)}` of the
    driver-torque step. `smoke`: two speeds and a 2-s step; `speeds`, `step_t1` (s) and
    `drivers` (sections 2 and 3) override."""
    speeds = ((10.0, 40.0) if smoke else SPEEDS) if speeds is None else tuple(speeds)
    p = jaxsbw.paper_params("dry", preset="sbw")
    print("1. current loop, column held: eigenvalues", np.round(np.linalg.eigvals(current_loop_held(p)), 4),
          "->", fmt(modes(current_loop_held(p), float(p.ctrl_period))))
    print("\n2. the handwheel side alone (column free, road-feel command 0): oscillatory modes f / zeta, slowest real")
    for driver in drivers:
        for V in (10.0, 40.0):
            print(f"  {driver:6s} V = {V:4.0f}  without active damping: {fmt(handwheel_alone(driver, V, **WITHOUT))}")
            print(f"  {driver:6s} V = {V:4.0f}  defaults (c_ad {0.5 + 0.06 * V:.2f}):    "
                  f"{fmt(handwheel_alone(driver, V))}")
    print("\n3. whole loop (sbw, dry): least damped mode of the handwheel side and its coupling, f (Hz) / zeta")
    out = {}
    for driver in drivers:
        for label, over in (("without", WITHOUT), ("defaults", {})):
            m = coupled(driver, speeds, **over)
            out[driver, label] = m
            cells = "  ".join(f"{V:g}: {f:.2f}/{z:.3f}" for V, (r, f, z, g, lin) in zip(speeds, m))
            print(f"  {driver:6s} {label:8s} {cells}")
    print("\n4. 4 N m driver-torque step at 40 m/s, dry, flat road: handwheel peak, final (deg), p-p per second")
    t1 = (2.0 if smoke else 8.0) if step_t1 is None else float(step_t1)
    steps = {}
    for label, over in (("without active damping", WITHOUT), ("without, no voltage limit", dict(WITHOUT, v_max=1e5)),
                        ("defaults", {})):
        peak, final, pp = step(t1, **over)
        steps[label] = (peak, final, pp)
        print(f"  {label:26s} peak {peak:7.1f}  final {final:6.2f}  p-p {[round(x, 2) for x in pp]}")
    out["step"] = steps
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="two speeds and a 2-s step (a test's size)")
    main(parser.parse_args().smoke)
