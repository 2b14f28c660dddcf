"""What jaxsbw is compared with, written here from the equations of docs/engine.md and docs/choices.md, sharing no code with the package.

- `plant_matrix`, `handwheel`, `sampled_loop`: the sampled-data loop of the linear tire as a
  NumPy loop over samples with scipy's matrix exponential: the tests' independent reference.
- `NumpySampledSweep`: the same discretisation as a NumPy user would batch it over scenarios,
  one `einsum` a step, with the sweep's metrics accumulated as it goes: the speed peer of
  `jaxsbw.sweep`.
- `ContinuousLoop`: the loop with the position controller running continuously, the model a
  user of `scipy.integrate.solve_ivp` would integrate in one call (linear or brush tire): the
  other speed peer. It is a different model from the sampled-data loop (which it approaches
  as the controller's period goes to zero), so its accuracy is measured against itself.

Only parameter values come from jaxsbw (`Params.describe()` names).
"""

import math

import numpy as np
from scipy.linalg import expm

PLANT = 16  # actuator 7, beta, r, quarter car 4, held voltage, w_amp sin, w_amp cos
SIGNALS = ("delta_sw", "delta_fw", "beta", "yaw_rate", "tau_e", "x1", "x2", "w", "motor_voltage",
           "motor_current", "road_feel_current", "feedback_torque")


def values(params) -> dict:
    """Every numeric parameter as a float (the controller's period included)."""
    return {name: float(getattr(params, name)) for name in params.describe()}


def _slip_rows(P, n):
    af = np.zeros(n)
    af[[6, 7, 8]] = [1.0, -1.0, -P["lf"] / P["V"]]  # Eq. (17)
    ar = np.zeros(n)
    ar[[7, 8]] = [-1.0, P["lr"] / P["V"]]  # Eq. (18)
    return af, ar


def plant_matrix(params, road_trace=False):
    """`(M, tau)`: `dz/dt = M z` for the linear-tire plant with the voltage held, state
    `z = (actuator 7, beta, r, quarter car 4, voltage, w_amp sin(w_r t), w_amp cos(w_r t))`,
    and the aligning moment's row over `z` (Eq. 31). With `road_trace` the last two states are
    a sampled road's height and the slope of its straight line over the period."""
    P = values(params)
    R, L, K, Jm, Bm, Cm = P["Rwa"], P["Lwa"], P["Kwm"], P["Jwm"], P["Bwm"], P["Cwm"]
    G, Mr, Br, Gr, Ct, Jt, Bt = P["Gmr"], P["Mr"], P["Br"], P["Gr"], P["Ctr"], P["Jt"], P["Bt"]
    m, V, lf, lr, Iz = P["m"], P["V"], P["lf"], P["lr"], P["Iz"]
    k1, k2, m1, m2, b1, b2 = P["k1"], P["k2"], P["m1"], P["m2"], P["b1"], P["b2"]
    wr = 2 * np.pi * P["road_freq"] if params.road_input == "sine" else 0.0
    af, ar = _slip_rows(P, PLANT)
    tau = P["Cf"] * (P["tp"] + P["tm"]) * af
    M = np.zeros((PLANT, PLANT))
    M[0, [0, 1, 13]] = [-R / L, -K / Jm, 1]  # Eqs. (3)-(9): the bond graph, state by state
    M[1, [0, 1, 2]] = [K / L, -Bm / Jm, -1 / Cm]
    M[2, [1, 3]] = [1 / Jm, -1 / (G * Mr)]
    M[3, [2, 3, 4]] = [1 / (G * Cm), -Br / Mr, -Gr / Ct]
    M[4, [3, 5]] = [Gr / Mr, -1 / Jt]
    M[5, [4, 5]] = [1 / Ct, -Bt / Jt]
    M[5] -= tau  # the road torque of Eq. (13)
    M[6, 5] = 1 / Jt
    M[7] = (P["Caf"] * af + P["Car"] * ar) / (m * V)  # Eqs. (19)-(23)
    M[7, 8] -= 1
    M[8] = (lf * P["Caf"] * af - lr * P["Car"] * ar) / Iz
    M[9, 10] = 1  # Eqs. (32)-(33)
    M[10, [9, 10, 11, 12]] = [-k1 / m1, -b1 / m1, k1 / m1, b1 / m1]
    M[11, 12] = 1
    M[12, [9, 10, 11, 12, 14, 15]] = [k1 / m2, b1 / m2, -(k1 + k2) / m2, -(b1 + b2) / m2, k2 / m2, b2 * wr / m2]
    M[14, 15], M[15, 14] = wr, -wr
    if road_trace:  # w' = s, s' = 0; the tire's damping sees the slope
        M[12, 15] = b2 / m2
        M[14, 15], M[15, 14] = 1.0, 0.0
    return M, tau


def handwheel(params, t, P=None):
    """Handwheel angle (rad) and its exact rate (rad/s) at the times `t` (`P`: `values(params)`)."""
    P = values(params) if P is None else P
    a, t0, T = P["steer_amp"], P["steer_t0"], P["steer_ramp_time"]
    if params.steer_input == "sine":
        w = 2 * np.pi * P["steer_freq"]
        # The raised-cosine fade-in over steer_fade_time (none when it is 0).
        T = P["steer_fade_time"]
        t = np.asarray(t, dtype=float)
        inside = (t < T) if T > 0 else np.zeros(t.shape, bool)
        h = np.where(inside, 0.5 * (1 - np.cos(np.pi * t / (T if T > 0 else 1.0))), 1.0)
        dh = np.where(inside, 0.5 * np.pi / (T if T > 0 else 1.0) * np.sin(np.pi * t / (T if T > 0 else 1.0)), 0.0)
        return h * a * np.sin(w * t), h * a * w * np.cos(w * t) + dh * a * np.sin(w * t)
    if params.steer_input == "step":
        return np.where(t >= t0, a, 0.0), np.zeros_like(t)
    s = (t - t0) / T
    return a * np.clip(s, 0, 1), np.where((s > 0) & (s < 1), a / T, 0.0)


def _voltage(P, ref, rref, z, integral):
    u = (P["ctrl_ff"] * P["Kwm"] / (P["Gr"] * P["Gmr"]) * rref + P["ctrl_kp"] * (ref - z[..., 6])
         + P["ctrl_ki"] * integral + P["ctrl_kd"] * (rref - z[..., 5] / P["Jt"])
         - P["ctrl_kt"] * z[..., 4] - P["ctrl_kc"] * z[..., 0] / P["Lwa"])
    return u


def _clip(P, v):
    return np.clip(v, -P["v_max"], P["v_max"])


def _next_integral(params, P, integral, err, v):
    """The error integral's update by the anti-windup law (docs/choices.md)."""
    law = params.ctrl_antiwindup
    if law == "none":
        return integral + P["ctrl_period"] * err
    if law == "clamp":
        hold = (np.abs(v) > P["v_max"]) & (P["ctrl_ki"] * err * v > 0)
        return integral + P["ctrl_period"] * np.where(hold, 0.0, err)
    # back-calculation: the clipped part fed back through the tracking time
    return integral + P["ctrl_period"] * (err + (_clip(P, v) - v) / (P["ctrl_ki"] * P["ctrl_tracking_time"]))


def sampled_loop(params, t1, steering=None, road=None):
    """`(t, signals)`: every signal of `SIGNALS` at every controller sample `0, Ts, ..., t1`.

    `steering`, `road`: sampled traces on that grid in place of the analytic inputs: the
    rate the controller reads is the backward difference (zero at the first sample), and the
    road is held first-order between samples."""
    P = values(params)
    Ts = P["ctrl_period"]
    n = int(math.floor(t1 / Ts * (1 + 1e-12))) + 1
    M, tau = plant_matrix(params, road_trace=road is not None)
    Phi = expm(M * Ts)
    t = np.arange(n) * Ts
    if steering is None:
        dsw, rate = handwheel(params, t)
    else:
        dsw = np.asarray(steering, dtype=float)[:n]
        rate = np.diff(dsw, prepend=dsw[0]) / Ts
    ref, rref = dsw / P["steering_ratio"], rate / P["steering_ratio"]
    z = np.zeros(PLANT)
    if road is not None:
        road = np.asarray(road, dtype=float)[:n]
        z[14] = road[0]
    elif params.road_input == "sine":
        z[15] = P["w_amp"]
    integral = 0.0
    out = {k: np.zeros(n) for k in SIGNALS}
    for k in range(n):
        v = _voltage(P, ref[k], rref[k], z, integral)
        z[13] = _clip(P, v)  # clipped, held over the period
        te = tau @ z
        current = P["a"] * 100 * z[11] + P["b"] * z[6] + P["c"] * te  # Eq. (48), X2 in cm
        sample = dict(delta_sw=dsw[k], delta_fw=z[6], beta=z[7], yaw_rate=z[8], tau_e=te, x1=z[9], x2=z[11],
                      w=z[14], motor_voltage=z[13], motor_current=z[0] / P["Lwa"], road_feel_current=current,
                      feedback_torque=P["Kwm"] * current)
        for name, value in sample.items():
            out[name][k] = value
        integral = _next_integral(params, P, integral, ref[k] - z[6], v)  # the forward rectangle rule
        if road is not None and k + 1 < n:
            z[14], z[15] = road[k], (road[k + 1] - road[k]) / Ts
        z = Phi @ z
    return t, out


class NumpySampledSweep:
    """The sampled-data loop of a batch of linear-tire scenarios (sine steering, sine or flat
    road) as a NumPy user would write it: per scenario one transition matrix from scipy's
    `expm`, then one `einsum` a step over the batch, the metrics of `jaxsbw.METRICS` kept as
    running peaks and sums."""

    def __init__(self, params_list):
        self.P = [values(p) for p in params_list]
        self.params0 = params_list[0]
        mats = [plant_matrix(p) for p in params_list]
        self.Ts = self.P[0]["ctrl_period"]
        self.Phi = np.stack([expm(M * self.Ts) for M, _ in mats])  # (B, 16, 16)
        col = lambda k: np.array([P[k] for P in self.P])  # noqa: E731
        self.col = col
        # Rows over z of the signals the metrics reduce: feedback torque (Eqs. 48-49),
        # tau_e, x2, motor current.
        rows = []
        for (M, tau), P in zip(mats, self.P):
            e = np.eye(PLANT)
            current = 100 * P["a"] * e[11] + P["b"] * e[6] + P["c"] * tau
            rows.append(np.stack([P["Kwm"] * current, tau, e[11], e[0] / P["Lwa"]]))
        self.C = np.stack(rows)  # (B, 4, 16)
        self.z0 = np.zeros((len(params_list), PLANT))
        self.z0[:, 15] = [P["w_amp"] if p.road_input == "sine" else 0.0 for P, p in zip(self.P, params_list)]
        self.ws = 2 * np.pi * col("steer_freq")

    def run(self, n):
        """Metrics over the samples `0 .. n - 1`: name -> `(B,)`."""
        P = {k: self.col(k) for k in self.P[0]}
        z, integral = self.z0.copy(), np.zeros(len(self.P))
        peak = np.zeros((z.shape[0], 4))  # |feedback torque|, |tau_e|, |x2|, |current|
        sq_fb = np.zeros(z.shape[0])
        sq_err = np.zeros(z.shape[0])
        peak_u = np.zeros(z.shape[0])
        amp = P["steer_amp"] / P["steering_ratio"]
        for k in range(n):
            t = k * self.Ts
            ref, rref = amp * np.sin(self.ws * t), amp * self.ws * np.cos(self.ws * t)
            v = _voltage(P, ref, rref, z, integral)
            z[:, 13] = u = _clip(P, v)
            s = np.einsum("bkj,bj->bk", self.C, z)
            np.maximum(peak, np.abs(s), out=peak)
            sq_fb += s[:, 0] ** 2
            err = ref - z[:, 6]
            sq_err += err**2
            np.maximum(peak_u, np.abs(u), out=peak_u)
            integral = _next_integral(self.params0, P, integral, err, v)
            z = np.einsum("bij,bj->bi", self.Phi, z)
        return dict(peak_feedback_torque=peak[:, 0], rms_feedback_torque=np.sqrt(sq_fb / n), peak_tau_e=peak[:, 1],
                    peak_x2=peak[:, 2], tracking_rms_error=np.sqrt(sq_err / n), peak_motor_voltage=peak_u,
                    peak_motor_current_incl_start=peak[:, 3])


def brush(alpha, mu, Fz, C, half_length=None):
    """The brush tire (docs/tires.md): lateral force (N), or with `half_length` the aligning
    moment (N m), at slip `alpha` (rad)."""
    theta = C * np.tan(alpha) / (3 * mu * Fz)
    inside = abs(theta) < 1
    if half_length is None:
        return 3 * mu * Fz * theta * (1 - abs(theta) + theta**2 / 3) if inside else mu * Fz * np.sign(alpha)
    return mu * Fz * half_length * theta * (1 - abs(theta)) ** 3 if inside else 0.0


class ContinuousLoop:
    """The 14-state loop with the position controller running continuously:
    `dy/dt = f(y, clip(k y + v_ref(t)), t)`, the integral of the error as state 13 (linear or
    brush tire, sine or step steering, sine or flat road)."""

    def __init__(self, params):
        self.params, self.P = params, values(params)
        self.M, _ = plant_matrix(params)
        self.tire = params.tire
        if self.tire not in ("linear", "brush"):
            raise ValueError("the NumPy continuous loop implements the linear and brush tires")
        P = self.P
        L = P["lf"] + P["lr"]
        self.Fzf, self.Fzr = P["m"] * P["g"] * P["lr"] / L, P["m"] * P["g"] * P["lf"] / L
        self.af, self.ar = _slip_rows(P, 14)

    def forces(self, y):
        """`(Fy_f, Fy_r, tau_e)` (N, N, N m)."""
        P, af, ar = self.P, self.af @ y, self.ar @ y
        if self.tire == "linear":
            return P["Caf"] * af, P["Car"] * ar, P["Cf"] * (P["tp"] + P["tm"]) * af
        Fyf = brush(af, P["mu"], self.Fzf, P["Caf"])
        Fyr = brush(ar, P["mu"], self.Fzr, P["Car"])
        tau = brush(af, P["mu"], self.Fzf, P["Cf"], 3 * P["tp"]) + P["tm"] * brush(af, P["mu"], self.Fzf, P["Cf"])
        return Fyf, Fyr, tau

    def rhs(self, t, y):
        P = self.P
        dsw, rate = handwheel(self.params, np.asarray(t), P)
        ref, rref = dsw / P["steering_ratio"], rate / P["steering_ratio"]
        z = np.zeros(PLANT)
        z[:13] = y[:13]
        z[13] = _clip(P, _voltage(P, ref, rref, y, y[13]))
        if self.params.road_input == "sine":
            wr = 2 * np.pi * P["road_freq"]
            z[14], z[15] = P["w_amp"] * np.sin(wr * t), P["w_amp"] * np.cos(wr * t)
        dz = self.M @ z
        if self.tire != "linear":
            # The linear tire's forces are in M; swap them for the brush tire's.
            Fyf, Fyr, tau = self.forces(y)
            af, ar = self.af @ y, self.ar @ y
            dF, dR = Fyf - P["Caf"] * af, Fyr - P["Car"] * ar
            dz[5] -= tau - P["Cf"] * (P["tp"] + P["tm"]) * af
            dz[7] += (dF + dR) / (P["m"] * P["V"])
            dz[8] += (P["lf"] * dF - P["lr"] * dR) / P["Iz"]
        return np.append(dz[:13], ref - y[6])

    def signals(self, ys):
        """`delta_fw`, `tau_e` and `x2` of states `(14, n)`."""
        tau = np.array([self.forces(y)[2] for y in ys.T])
        return dict(delta_fw=ys[6], tau_e=tau, x2=ys[11])
