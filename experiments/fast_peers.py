"""The strongest peers of `jaxsbw.sweep` a performance-minded Python user would write.

Every peer here runs the model of `experiments/peers.py` (the sampled-data loop of docs/engine.md,
written from the equations, sharing no code with the package; its matrices come from
`peers.plant_matrix`):

- `lean_rhs`: the continuous loop of `peers.ContinuousLoop` (the controller running
  continuously) as the leanest right-hand side for `scipy.integrate.solve_ivp`: the 14 x 14
  system matrix, the sine's and the road's columns and the controller's gains precomputed, the
  rest plain `math` (the reference a user starts from).
- `NumpyLoop`: the exact discretisation batched over scenarios at its best in NumPy: the
  transition's blocks (steering 9 rows over the 9 states and the held voltage; quarter car 4
  rows over its 4 states and the road oscillator), one product each a step over all
  scenarios, the controller and the metrics' signals as precomputed gain rows, the inputs'
  table computed up front.
- `numba_linear`: the same discretisation as one `numba.njit(parallel=True)` function,
  `prange` over scenarios, every product written out over the blocks.
- `numba_brush`: the brush tire's loop by Cox and Matthews' ETDRK4 with the linear-tire
  plant as its linear part (docs/engine.md): the phi functions from one scipy `expm` of the
  augmented matrix per scenario, then one Numba function, `prange` over scenarios.

`antiwindup` (`"none"`: the rectangle rule always; `"clamp"`, conditional integration: the
error integral is held while the unclipped voltage `v_k` is beyond `v_max` and `ki e_k v_k > 0`)
selects the integral's update in the NumPy and Numba loops; by default the scenarios'
`Params.ctrl_antiwindup` where `Params` has that field, else `"none"`.

Inputs covered: sine or step steering, sine or flat road. Metrics: those of `jaxsbw.METRICS`,
over the samples `0, Ts, ..., t1` (`METRIC_NAMES`, in that order).
"""

import math

import numba
import numpy as np
from _load import sibling
from scipy.linalg import expm

peers = sibling("peers")

METRIC_NAMES = ("peak_feedback_torque", "rms_feedback_torque", "peak_tau_e", "peak_x2", "tracking_rms_error",
                "peak_motor_voltage", "peak_motor_current_incl_start")
ANTIWINDUP = ("none", "clamp")
_STEER_CODES = dict(sine=0, step=1)
_STEP_EDGE = 1e-12  # s: a step that falls on a sample counts as at that sample, as in the engine

# Flops a step each loop executes (multiply and add counted apart), counted from the code below.
# Linear: steering 9 x 10 and quarter car 4 x 6 products, 2 rotations, the voltage's 6-term
# gain row and clip, the integral, the signals' rows (tau_e 3 terms, feedback torque 3) and 7
# metric updates.
LINEAR_FLOPS_PER_STEP = 2 * 9 * 10 + 2 * 4 * 6 + 2 * 6 + 2 * 6 + 4 + 2 * 3 + 2 * 3 + 2 + 7 * 2
# Brush (ETDRK4): the 2 x 10 slip rows 3 times, 2 x 3 forcing rows 4 times, the 9 x 10 and three
# 9 x 3 products, 4 brush evaluations of about 3 x 12 flops, and the linear loop's remainder.
BRUSH_FLOPS_PER_STEP = (3 * 2 * 2 * 10 + 4 * 2 * 2 * 3 + 2 * 9 * 10 + 3 * 2 * 9 * 3 + 4 * 36
                        + 2 * 4 * 6 + 2 * 6 + 2 * 6 + 4 + 36 + 2 + 7 * 2)


def antiwindup_of(params):
    """The controller's anti-windup law of `params` (`"none"` where `Params` has no such field)."""
    return getattr(params, "ctrl_antiwindup", "none")


def check_antiwindup(antiwindup):
    if antiwindup not in ANTIWINDUP:
        raise ValueError(f"antiwindup={antiwindup!r} is not allowed; choose one of {ANTIWINDUP}")
    return ANTIWINDUP.index(antiwindup)


def n_samples(t1, ctrl_period):
    return int(math.floor(t1 / ctrl_period * (1 + 1e-12))) + 1


# ---------------------------------------------------------------------------------------------
# The discretisation: blocks of expm(M Ts), gains, signal rows, inputs (one row per scenario)
# ---------------------------------------------------------------------------------------------


def discretise(params_list):
    """Everything the loops need, stacked over scenarios (`B` first)."""
    P = [peers.values(p) for p in params_list]
    Ts = P[0]["ctrl_period"]
    if any(q["ctrl_period"] != Ts for q in P):
        raise ValueError("every scenario of one batch must share ctrl_period")
    laws = {antiwindup_of(p) for p in params_list}
    if len(laws) != 1 or not laws <= set(ANTIWINDUP):
        raise ValueError(f"ctrl_antiwindup {sorted(laws)}: the fast peers take one of {ANTIWINDUP} per batch")
    for p in params_list:
        if getattr(p, "steer_fade_time", 0.0) != 0.0:
            raise ValueError("steer_fade_time must be 0 for the fast peers (the sine from its full rate at t = 0)")
        if p.steer_input not in _STEER_CODES or p.road_input not in ("sine", "flat"):
            raise ValueError(f"steer_input={p.steer_input!r}, road_input={p.road_input!r}: the fast peers "
                             f"take sine or step steering and a sine or flat road")
    B = len(P)
    steer = np.zeros((B, 9, 10))
    quarter = np.zeros((B, 4, 6))
    gains = np.zeros((B, 8))  # voltage: ref, rate_ref, delta_fw (z6), z5, I; v_max; Ts * ki sign; Ts
    rows = np.zeros((B, 8))  # tau_e over z6, z7, z8; feedback torque over z6, tau_e, x2; 1/Lwa; Kwm
    rot = np.zeros((B, 4))  # steering (cos, sin), road (cos, sin) of the phase advance per period
    inputs = np.zeros((B, 6))  # steer_amp/ratio, w_s, t0, road amplitude, steer code, 1/ratio
    for b, (p, q) in enumerate(zip(params_list, P)):
        M, tau = peers.plant_matrix(p)
        Phi = expm(M * Ts)
        steer[b, :, :9], steer[b, :, 9] = Phi[:9, :9], Phi[:9, 13]
        quarter[b] = Phi[9:13][:, [9, 10, 11, 12, 14, 15]]
        ff = q["ctrl_ff"] * q["Kwm"] / (q["Gr"] * q["Gmr"])
        gains[b] = [q["ctrl_kp"], ff + q["ctrl_kd"], -q["ctrl_kp"], -q["ctrl_kd"] / q["Jt"], q["ctrl_ki"],
                    q["v_max"], Ts * np.sign(q["ctrl_ki"]), Ts]
        Kwm = q["Kwm"]
        rows[b] = [tau[6], tau[7], tau[8], Kwm * q["b"], Kwm * q["c"], Kwm * 100 * q["a"], 1 / q["Lwa"], Kwm]
        ws = 2 * np.pi * q["steer_freq"]
        wr = 2 * np.pi * q["road_freq"] if p.road_input == "sine" else 0.0
        rot[b] = [np.cos(ws * Ts), np.sin(ws * Ts), np.cos(wr * Ts), np.sin(wr * Ts)]
        road_amp = q["w_amp"] if p.road_input == "sine" else 0.0
        inputs[b] = [q["steer_amp"] / q["steering_ratio"], ws, q["steer_t0"], road_amp,
                     _STEER_CODES[p.steer_input], 1 / q["steering_ratio"]]
    return dict(steer=steer, quarter=quarter, gains=gains, rows=rows, rot=rot, inputs=inputs, Ts=Ts, P=P,
                antiwindup=laws.pop())


def brush_discretise(params_list, d=None):
    """ETDRK4's constants for the brush tire (the engine's formulation, docs/engine.md), from
    one scipy `expm` per scenario of `[[hL/2, hW/2, 0, 0], [0, 0, I, 0], [0, 0, 0, I], 0]`."""
    d = discretise(params_list) if d is None else d
    h = d["Ts"]
    B = len(params_list)
    etd = np.zeros((B, 3 * 2 * 10 + 2 * 2 * 3 + 3 * 9 * 3))  # packed per scenario
    tire = np.zeros((B, 8))  # mu Fzf, mu Fzr, Caf, Car, Cf, 3 tp, tm, (tp + tm) Cf
    for b, (p, q) in enumerate(zip(params_list, d["P"])):
        if p.tire != "brush":
            raise ValueError(f"tire={p.tire!r}: numba_brush runs the brush tire")
        M, _ = peers.plant_matrix(p)
        L = np.zeros((10, 10))
        L[:9, :9], L[:9, 9] = M[:9, :9], M[:9, 13]
        mV = q["m"] * q["V"]
        W = np.zeros((10, 3))
        W[5, 0] = -1.0
        W[7, 1] = W[7, 2] = 1 / mV
        W[8, 1], W[8, 2] = q["lf"] / q["Iz"], -q["lr"] / q["Iz"]
        Pm = np.zeros((2, 10))
        Pm[0, [6, 7, 8]] = [1.0, -1.0, -q["lf"] / q["V"]]
        Pm[1, [7, 8]] = [-1.0, q["lr"] / q["V"]]
        X = np.zeros((19, 19))
        X[:10, :10], X[:10, 10:13] = h * L, h * W
        X[10:13, 13:16], X[13:16, 16:19] = np.eye(3), np.eye(3)
        half = expm(X / 2)
        full = half @ half
        Eh, Q, E = half[:10, :10], half[:10, 10:13], full[:10, :10]
        phi1, phi2, phi3 = full[:10, 10:13], full[:10, 13:16], full[:10, 16:19]
        d["steer"][b] = E[:9]  # the same as expm(L h) to rounding
        F1, F2, F3 = (phi1 - 3 * phi2 + 4 * phi3)[:9], (2 * phi2 - 4 * phi3)[:9], (4 * phi3 - phi2)[:9]
        etd[b] = np.concatenate([(Pm @ Eh).ravel(), (Pm @ E).ravel(), Pm.ravel(), (Pm @ Q).ravel(),
                                 (Pm @ Eh @ Q).ravel(), F1.ravel(), F2.ravel(), F3.ravel()])
        Lw = q["lf"] + q["lr"]
        Fzf, Fzr = q["m"] * q["g"] * q["lr"] / Lw, q["m"] * q["g"] * q["lf"] / Lw
        tire[b] = [q["mu"] * Fzf, q["mu"] * Fzr, q["Caf"], q["Car"], q["Cf"], 3 * q["tp"], q["tm"],
                   q["Cf"] * (q["tp"] + q["tm"])]
    return d, etd, tire


# ---------------------------------------------------------------------------------------------
# Numba loops
# ---------------------------------------------------------------------------------------------


@numba.njit
def _reference(inp, osc_s, osc_c, t):
    """Front-wheel reference and its rate (rad, rad/s) at time t."""
    if inp[4] == 0.0:  # sine, carried by the rotation: osc = (sin, cos) of w_s t
        return inp[0] * osc_s, inp[0] * inp[1] * osc_c
    return (inp[0] if t >= inp[2] - _STEP_EDGE else 0.0), 0.0


@numba.njit
def _voltage(g, ref, rate, z6, z5, integral):
    v = g[0] * ref + g[1] * rate + g[2] * z6 + g[3] * z5 + g[4] * integral
    return v, min(max(v, -g[5]), g[5])


@numba.njit
def _integral(g, integral, err, v, clamp):
    if clamp and abs(v) > g[5] and g[6] * err * v > 0.0:  # winding further into the limit: hold
        return integral
    return integral + g[7] * err


@numba.njit(parallel=True)
def _linear_loop(steer, quarter, gains, rows, rot, inputs, n, clamp, out):
    for b in numba.prange(steer.shape[0]):
        S, Qm, g, r, inp = steer[b], quarter[b], gains[b], rows[b], inputs[b]
        cs, ss, cr, sr = rot[b, 0], rot[b, 1], rot[b, 2], rot[b, 3]
        y = np.zeros(10)
        y2 = np.zeros(9)
        q = np.zeros(4)
        q2 = np.zeros(4)
        osc_s, osc_c = 0.0, 1.0  # steering oscillator (sin, cos), unit amplitude
        road_s, road_c = 0.0, inp[3]  # road oscillator w_amp (sin, cos)
        integral = 0.0
        pk_fb = sq_fb = pk_tau = pk_x2 = sq_err = pk_u = pk_i = 0.0
        for k in range(n):
            ref, rate = _reference(inp, osc_s, osc_c, k * g[7])
            err = ref - y[6]
            v, u = _voltage(g, ref, rate, y[6], y[5], integral)
            y[9] = u
            tau = r[0] * y[6] + r[1] * y[7] + r[2] * y[8]
            fb = r[3] * y[6] + r[4] * tau + r[5] * q[2]
            pk_fb = max(pk_fb, abs(fb))
            sq_fb += fb * fb
            pk_tau = max(pk_tau, abs(tau))
            pk_x2 = max(pk_x2, abs(q[2]))
            sq_err += err * err
            pk_u = max(pk_u, abs(u))
            pk_i = max(pk_i, abs(y[0] * r[6]))
            if k == n - 1:
                break
            integral = _integral(g, integral, err, v, clamp)
            for i in range(9):
                acc = 0.0
                for j in range(10):
                    acc += S[i, j] * y[j]
                y2[i] = acc
            for i in range(4):
                q2[i] = (Qm[i, 0] * q[0] + Qm[i, 1] * q[1] + Qm[i, 2] * q[2] + Qm[i, 3] * q[3]
                         + Qm[i, 4] * road_s + Qm[i, 5] * road_c)
            y[:9] = y2
            q[:] = q2
            osc_s, osc_c = osc_s * cs + osc_c * ss, osc_c * cs - osc_s * ss
            road_s, road_c = road_s * cr + road_c * sr, road_c * cr - road_s * sr
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = pk_fb, math.sqrt(sq_fb / n), pk_tau, pk_x2
        out[b, 4], out[b, 5], out[b, 6] = math.sqrt(sq_err / n), pk_u, pk_i


@numba.njit
def _brush_force(alpha, muFz, C):
    theta = C * math.tan(alpha) / (3.0 * muFz)
    if abs(theta) < 1.0:
        return 3.0 * muFz * (theta - theta * abs(theta) + theta**3 / 3.0)
    return muFz * (1.0 if alpha > 0 else (-1.0 if alpha < 0 else 0.0))


@numba.njit
def _brush_moment(alpha, muFz, C, a):
    theta = C * math.tan(alpha) / (3.0 * muFz)
    if abs(theta) < 1.0:
        return muFz * a * theta * (1.0 - abs(theta)) ** 3
    return 0.0


@numba.njit
def _tau_e(af, tr):
    return _brush_moment(af, tr[0], tr[4], tr[5]) + tr[6] * _brush_force(af, tr[0], tr[4])


@numba.njit
def _excess(af, ar, tr, g):
    """The brush tire's (tau_e, Fy_f, Fy_r) minus the linear tire's, into g."""
    g[0] = _tau_e(af, tr) - tr[7] * af
    g[1] = _brush_force(af, tr[0], tr[2]) - tr[2] * af
    g[2] = _brush_force(ar, tr[1], tr[3]) - tr[3] * ar


@numba.njit
def _rows2(A, off, y, n):
    """The two rows `A[off : off + 2n]` (row-major 2 x n) times y."""
    a = 0.0
    c = 0.0
    for j in range(n):
        a += A[off + j] * y[j]
        c += A[off + n + j] * y[j]
    return a, c


@numba.njit(parallel=True)
def _brush_loop(steer, quarter, gains, rows, rot, inputs, etd, tire, n, clamp, out):
    for b in numba.prange(steer.shape[0]):
        S, Qm, g, r, inp, e, tr = steer[b], quarter[b], gains[b], rows[b], inputs[b], etd[b], tire[b]
        cs, ss, cr, sr = rot[b, 0], rot[b, 1], rot[b, 2], rot[b, 3]
        y = np.zeros(10)
        y2 = np.zeros(9)
        q = np.zeros(4)
        q2 = np.zeros(4)
        gu = np.zeros(3)
        ga = np.zeros(3)
        gb = np.zeros(3)
        gc = np.zeros(3)
        tmp = np.zeros(3)
        osc_s, osc_c = 0.0, 1.0
        road_s, road_c = 0.0, inp[3]
        integral = 0.0
        pk_fb = sq_fb = pk_tau = pk_x2 = sq_err = pk_u = pk_i = 0.0
        # packed: PEh (0), PE (20), P (40), PQ (60), PEhQ (66), F1 (72), F2 (99), F3 (126)
        for k in range(n):
            ref, rate = _reference(inp, osc_s, osc_c, k * g[7])
            err = ref - y[6]
            v, u = _voltage(g, ref, rate, y[6], y[5], integral)
            y[9] = u
            af, ar = _rows2(e, 40, y, 10)
            tau = _tau_e(af, tr)
            fb = r[3] * y[6] + r[4] * tau + r[5] * q[2]
            pk_fb = max(pk_fb, abs(fb))
            sq_fb += fb * fb
            pk_tau = max(pk_tau, abs(tau))
            pk_x2 = max(pk_x2, abs(q[2]))
            sq_err += err * err
            pk_u = max(pk_u, abs(u))
            pk_i = max(pk_i, abs(y[0] * r[6]))
            if k == n - 1:
                break
            integral = _integral(g, integral, err, v, clamp)
            _excess(af, ar, tr, gu)
            h0, h1 = _rows2(e, 0, y, 10)  # P E^{1/2} y
            a0, a1 = _rows2(e, 60, gu, 3)
            _excess(h0 + a0, h1 + a1, tr, ga)
            a0, a1 = _rows2(e, 60, ga, 3)
            _excess(h0 + a0, h1 + a1, tr, gb)
            f0, f1 = _rows2(e, 20, y, 10)
            c0, c1 = _rows2(e, 66, gu, 3)
            for i in range(3):
                tmp[i] = 2.0 * gb[i] - gu[i]
            a0, a1 = _rows2(e, 60, tmp, 3)
            _excess(f0 + c0 + a0, f1 + c1 + a1, tr, gc)
            for i in range(9):
                acc = 0.0
                for j in range(10):
                    acc += S[i, j] * y[j]
                for j in range(3):
                    acc += e[72 + 3 * i + j] * gu[j] + e[99 + 3 * i + j] * (ga[j] + gb[j]) + e[126 + 3 * i + j] * gc[j]
                y2[i] = acc
            for i in range(4):
                q2[i] = (Qm[i, 0] * q[0] + Qm[i, 1] * q[1] + Qm[i, 2] * q[2] + Qm[i, 3] * q[3]
                         + Qm[i, 4] * road_s + Qm[i, 5] * road_c)
            y[:9] = y2
            q[:] = q2
            osc_s, osc_c = osc_s * cs + osc_c * ss, osc_c * cs - osc_s * ss
            road_s, road_c = road_s * cr + road_c * sr, road_c * cr - road_s * sr
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = pk_fb, math.sqrt(sq_fb / n), pk_tau, pk_x2
        out[b, 4], out[b, 5], out[b, 6] = math.sqrt(sq_err / n), pk_u, pk_i


def _metrics(out):
    return {name: out[:, i].copy() for i, name in enumerate(METRIC_NAMES)}


def numba_linear(d, t1, antiwindup=None):
    """Metrics (name -> `(B,)`) of the linear-tire loop over `[0, t1]`; `d` from `discretise`;
    `antiwindup`: that of the scenarios' `Params` unless given."""
    clamp = check_antiwindup(d["antiwindup"] if antiwindup is None else antiwindup) == 1
    out = np.zeros((d["steer"].shape[0], len(METRIC_NAMES)))
    _linear_loop(d["steer"], d["quarter"], d["gains"], d["rows"], d["rot"], d["inputs"], n_samples(t1, d["Ts"]),
                 clamp, out)
    return _metrics(out)


def numba_brush(bd, t1, antiwindup=None):
    """Metrics of the brush tire's loop by ETDRK4; `bd` from `brush_discretise`."""
    d, etd, tire = bd
    clamp = check_antiwindup(d["antiwindup"] if antiwindup is None else antiwindup) == 1
    out = np.zeros((d["steer"].shape[0], len(METRIC_NAMES)))
    _brush_loop(d["steer"], d["quarter"], d["gains"], d["rows"], d["rot"], d["inputs"], etd, tire,
                n_samples(t1, d["Ts"]), clamp, out)
    return _metrics(out)


# ---------------------------------------------------------------------------------------------
# NumPy at its best
# ---------------------------------------------------------------------------------------------


class NumpyLoop:
    """The linear-tire loop batched over scenarios in NumPy, at its best by measurement: the
    scenarios on the last axis, per step one `einsum` of the steering block `(9, 10, B)`, one of
    the quarter car's `(4, 6, B)` and one of the signals' and voltage's gain rows `(3, 9, B)`
    (a batched `matmul` of `(B, 9, 10)` blocks ran at about half the rate in a micro-benchmark
    on this machine); the inputs' table precomputed, in-place updates."""

    def __init__(self, d):
        self.d = d
        self.S = np.ascontiguousarray(d["steer"].transpose(1, 2, 0))  # (9, 10, B)
        self.Q = np.ascontiguousarray(d["quarter"].transpose(1, 2, 0))  # (4, 6, B)
        B = d["steer"].shape[0]
        rows = np.zeros((3, 9, B))  # tau_e, the feedback torque but its x2 term, the voltage's state terms
        rows[0, [6, 7, 8]] = d["rows"][:, :3].T
        rows[1] = d["rows"][:, 4] * rows[0]
        rows[1, 6] += d["rows"][:, 3]
        rows[2, 5], rows[2, 6] = d["gains"][:, 3], d["gains"][:, 2]
        self.rows = rows

    def inputs(self, n):
        """The front-wheel reference and its rate at every sample, `(n, B)` each."""
        inp = self.d["inputs"].T
        t = np.arange(n)[:, None] * self.d["Ts"]
        sine = inp[4] == 0
        ref = np.where(sine, inp[0] * np.sin(inp[1] * t), np.where(t >= inp[2] - _STEP_EDGE, inp[0], 0.0))
        rate = np.where(sine, inp[0] * inp[1] * np.cos(inp[1] * t), 0.0)
        return ref, rate

    def run(self, t1, antiwindup=None):
        clamp = check_antiwindup(self.d["antiwindup"] if antiwindup is None else antiwindup) == 1
        d = self.d
        g, r = d["gains"].T, d["rows"].T
        n = n_samples(t1, d["Ts"])
        B = self.S.shape[2]
        ref_all, rate_all = self.inputs(n)
        y = np.zeros((10, B))
        q = np.zeros((6, B))
        q[5] = d["inputs"][:, 3]
        cr, sr = d["rot"][:, 2], d["rot"][:, 3]
        integral = np.zeros(B)
        pk_fb, pk_tau, pk_x2, pk_i, pk_u = (np.zeros(B) for _ in range(5))
        sq_fb, sq_err = np.zeros(B), np.zeros(B)
        vmax, Ts, ki_sign = g[5], d["Ts"], g[6]
        g0, g1, g4, r5, r6 = g[0], g[1], g[4], r[5], r[6]
        S, Q, rows = self.S, self.Q, self.rows
        for k in range(n):
            ref, rate = ref_all[k], rate_all[k]
            sig = np.einsum("ijb,jb->ib", rows, y[:9])
            fb = sig[1] + r5 * q[2]
            v = g0 * ref + g1 * rate + sig[2] + g4 * integral
            u = np.minimum(np.maximum(v, -vmax), vmax)
            err = ref - y[6]
            np.maximum(pk_fb, np.abs(fb), out=pk_fb)
            np.maximum(pk_tau, np.abs(sig[0]), out=pk_tau)
            np.maximum(pk_x2, np.abs(q[2]), out=pk_x2)
            np.maximum(pk_i, np.abs(r6 * y[0]), out=pk_i)
            np.maximum(pk_u, np.abs(u), out=pk_u)
            sq_fb += fb * fb
            sq_err += err * err
            if k == n - 1:
                break
            if clamp:
                integral += np.where((np.abs(v) > vmax) & (ki_sign * err * v > 0), 0.0, Ts * err)
            else:
                integral += Ts * err
            y[9] = u
            y[:9] = np.einsum("ijb,jb->ib", S, y)
            q[:4] = np.einsum("ijb,jb->ib", Q, q)
            q[4], q[5] = q[4] * cr + q[5] * sr, q[5] * cr - q[4] * sr
        return dict(peak_feedback_torque=pk_fb, rms_feedback_torque=np.sqrt(sq_fb / n), peak_tau_e=pk_tau,
                    peak_x2=pk_x2, tracking_rms_error=np.sqrt(sq_err / n), peak_motor_voltage=pk_u,
                    peak_motor_current_incl_start=pk_i)


# ---------------------------------------------------------------------------------------------
# scipy: the leanest right-hand side of the continuous loop
# ---------------------------------------------------------------------------------------------


def lean_rhs(params):
    """`f(t, y)` of `peers.ContinuousLoop(params).rhs` (linear tire) for `solve_ivp`, lean:
    one 14 x 14 matrix product with the controller's gains folded into the voltage column,
    the sine's and the road's columns, the clip by `min`/`max`, the sines by `math`."""
    if params.tire != "linear" or params.steer_input != "sine":
        raise ValueError("lean_rhs takes the linear tire and the sine steering")
    P = peers.values(params)
    M, _ = peers.plant_matrix(params)
    A = np.zeros((14, 14))
    A[:13, :13] = M[:13, :13]
    A[13, 6] = -1.0  # d I / dt = ref - delta_fw
    bu = M[:13, 13].copy()  # voltage column
    # v = kp (ref - y6) + ki y13 + kd (rate - y5/Jt) + ff Kwm/(Gr Gmr) rate
    kv = np.zeros(14)
    kv[6], kv[13], kv[5] = -P["ctrl_kp"], P["ctrl_ki"], -P["ctrl_kd"] / P["Jt"]
    amp = P["steer_amp"] / P["steering_ratio"]
    ws = 2 * math.pi * P["steer_freq"]
    c_ref, c_rate = P["ctrl_kp"] * amp, (P["ctrl_ff"] * P["Kwm"] / (P["Gr"] * P["Gmr"]) + P["ctrl_kd"]) * amp * ws
    sine_road = params.road_input == "sine"
    wr = 2 * math.pi * P["road_freq"]
    road_sin = np.zeros(14)
    road_cos = np.zeros(14)
    road_sin[:13], road_cos[:13] = M[:13, 14] * P["w_amp"], M[:13, 15] * P["w_amp"]
    e13 = np.zeros(14)
    e13[13] = amp
    vmax = P["v_max"]
    bu14 = np.append(bu, 0.0)
    sin, cos = math.sin, math.cos

    def f(t, y):
        s, c = sin(ws * t), cos(ws * t)
        v = c_ref * s + c_rate * c + kv @ y
        v = vmax if v > vmax else (-vmax if v < -vmax else v)
        dy = A @ y + v * bu14 + s * e13
        if sine_road:
            dy += sin(wr * t) * road_sin + cos(wr * t) * road_cos
        return dy

    return f
