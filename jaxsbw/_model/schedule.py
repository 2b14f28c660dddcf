"""Eq. (48)'s scale factors scheduled by speed (docs/tuning.md, "Feel across speed").

The paper gives one factor set per surface. A steering engineer schedules the feel with speed
(light at parking speeds, firmer on the motorway): here a `FactorSchedule` holds, at a few
speeds (the knots), a dimensionless multiplier of each of `Params.a`, `Params.b`, `Params.c`,
interpolated in the vehicle speed `V`:

    a(V) = a g_a(V),   b(V) = b g_b(V),   c(V) = c g_c(V),

and Eq. (48) reads `I_E = a(V) X2 + b(V) delta_fw + c(V) tau_e`. Multipliers rather than
factors: `Params.a, b, c` keep their meaning (the factors where the multiplier is 1, and
`replace(b=...)` still acts), a table of ones is the paper's law, and the tuned unknowns are all
O(1) whatever the factors' units (A/cm, A/rad, A/(N m), which differ by orders of magnitude).

Each knot's multiplier is its own scalar leaf: `Params`' leaves are one scalar per scenario
(vmapped, stacked, padded and repeated as such by sweeps and the engine), and a table stored as
`K` scalars per factor goes through every one of those unchanged. The knots' speeds and the
interpolation are structure (static), like the tire.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

INTERPOLATIONS: tuple[str, ...] = ("linear", "monotone_cubic")
SCHEDULED_FACTORS: tuple[str, ...] = ("a", "b", "c")


def _multipliers(name, value, k):
    if value is None:
        return tuple(jnp.ones((), jnp.float64) for _ in range(k))
    if isinstance(value, jax.core.Tracer) or (isinstance(value, jax.Array) and value.ndim == 1):
        if jnp.shape(value) != (k,):
            raise ValueError(f"FactorSchedule.{name} has shape {jnp.shape(value)}; it must be ({k},), one "
                             "multiplier per knot")
        return tuple(value[i] for i in range(k))
    if isinstance(value, (tuple, list)):
        values = tuple(value)
    else:
        arr = np.asarray(value)
        if arr.ndim != 1:
            raise ValueError(f"FactorSchedule.{name}={value!r} is not allowed; give one multiplier (-) per knot")
        values = tuple(arr)
    if len(values) != k:
        raise ValueError(f"FactorSchedule.{name} has {len(values)} values; it must have {k}, one per knot of "
                         "speeds")
    out = []
    for v in values:
        if isinstance(v, jax.core.Tracer):
            out.append(v)
            continue
        if isinstance(v, (bool, str, bytes, np.bool_)):
            raise ValueError(f"FactorSchedule.{name}={value!r} is not allowed; the multipliers must be finite "
                             "numbers (-)")
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"FactorSchedule.{name}={value!r} is not allowed; the multipliers must be finite "
                             "numbers (-)") from None
        if arr.ndim == 0 and not np.isfinite(arr):
            raise ValueError(f"FactorSchedule.{name}={value!r} is not allowed; the multipliers must be finite "
                             "numbers (-)")
        out.append(v if isinstance(v, jax.Array) and v.dtype == jnp.float64 else jnp.asarray(v, jnp.float64))
    return tuple(out)


class FactorSchedule(eqx.Module):
    """Speed-dependent multipliers of Eq. (48)'s scale factors: `Params.feel_schedule`.

    At each knot `speeds[k]` (m/s) the factors are `(a g_a[k], b g_b[k], c g_c[k])`; between the
    knots the multipliers are interpolated in `V` (`"linear"`, or `"monotone_cubic"`: the
    piecewise cubic Hermite interpolant with Fritsch-Carlson slopes, as
    `scipy.interpolate.PchipInterpolator`, which never overshoots the knots' values); outside
    them they hold the nearest knot's value.

    **Arguments:**

    - `speeds`: the knots (m/s), at least 2, increasing, each >= 1 (the bicycle model's range).
    - `a`, `b`, `c`: one multiplier (-) per knot for each factor; an omitted one is all ones
      (that factor as in `Params`). Differentiable: each is a tuple of float64 scalar leaves.
    - `interpolation`: `"linear"` (default) or `"monotone_cubic"`.

    **Raises:** `ValueError` for knots that are not increasing numbers >= 1 m/s, a multiplier
    count that is not one per knot, or a non-finite multiplier.
    """

    a: tuple
    b: tuple
    c: tuple
    speeds: tuple[float, ...] = eqx.field(static=True)
    interpolation: str = eqx.field(static=True)

    def __init__(self, speeds, a=None, b=None, c=None, *, interpolation: str = "linear"):
        try:
            knots = np.asarray(speeds, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"FactorSchedule speeds={speeds!r} is not allowed; give increasing speeds (m/s)") from None
        if (knots.ndim != 1 or knots.size < 2 or not np.all(np.isfinite(knots)) or np.any(knots < 1.0)
                or np.any(np.diff(knots) <= 0)):
            raise ValueError(f"FactorSchedule speeds={speeds!r} is not allowed; give at least 2 strictly "
                             "increasing, finite speeds >= 1 (m/s)")
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation={interpolation!r} is not allowed; choose one of {INTERPOLATIONS}")
        self.speeds = tuple(float(v) for v in knots)
        self.interpolation = interpolation
        k = knots.size
        self.a = _multipliers("a", a, k)
        self.b = _multipliers("b", b, k)
        self.c = _multipliers("c", c, k)

    def table(self) -> dict:
        """The multipliers as arrays: `{"a": (..., K), "b": ..., "c": ...}` (-)."""
        return {name: jnp.stack(getattr(self, name), axis=-1) for name in SCHEDULED_FACTORS}

    def multipliers(self, V):
        """`(g_a, g_b, g_c)` (-) at the speeds `V` (m/s), each shaped as `V` broadcast with the
        multipliers' own batch shape."""
        xs = np.asarray(self.speeds)
        fn = _linear if self.interpolation == "linear" else _monotone_cubic
        return tuple(fn(xs, jnp.stack(getattr(self, name), axis=-1), V) for name in SCHEDULED_FACTORS)


def _clamped(xs, V):
    # Outside the knots the schedule holds its end values (a gain schedule does not extrapolate).
    return jnp.clip(jnp.asarray(V, jnp.float64), xs[0], xs[-1])


def _linear(xs, values, V):
    """Piecewise-linear interpolation of `values` `(..., K)` at `V` `(...)`: the hat basis."""
    v = _clamped(xs, V)
    k = xs.size
    basis = jnp.stack([jnp.interp(v, xs, np.eye(k)[i]) for i in range(k)], axis=-1)  # (..., K)
    return jnp.sum(basis * values, axis=-1)


def _safe_div(num, den):
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def pchip_slopes(xs, values):
    """Fritsch-Carlson slopes `(..., K)` of the monotone cubic through `(xs, values)`, as
    `scipy.interpolate.PchipInterpolator` computes them (weighted harmonic means inside, the
    three-point formula limited at the ends)."""
    h = np.diff(xs)  # (K-1,)
    delta = jnp.diff(values, axis=-1) / h  # (..., K-1)
    if xs.size == 2:
        return jnp.concatenate([delta, delta], axis=-1)
    d0, d1 = delta[..., :-1], delta[..., 1:]
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    same = (jnp.sign(d0) * jnp.sign(d1)) > 0
    harmonic = _safe_div(w1 + w2, _safe_div(w1, jnp.where(same, d0, 1.0)) + _safe_div(w2, jnp.where(same, d1, 1.0)))
    inner = jnp.where(same, harmonic, 0.0)

    def edge(h0, h1, m0, m1):
        d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        d = jnp.where(jnp.sign(d) != jnp.sign(m0), 0.0, d)
        return jnp.where((jnp.sign(m0) != jnp.sign(m1)) & (jnp.abs(d) > 3 * jnp.abs(m0)), 3 * m0, d)

    first = edge(h[0], h[1], delta[..., 0], delta[..., 1])
    last = edge(h[-1], h[-2], delta[..., -1], delta[..., -2])
    return jnp.concatenate([first[..., None], inner, last[..., None]], axis=-1)


def _monotone_cubic(xs, values, V):
    """The monotone piecewise cubic Hermite interpolant of `values` `(..., K)` at `V` `(...)`."""
    v = _clamped(xs, V)
    slopes = pchip_slopes(xs, values)
    out = jnp.zeros(jnp.broadcast_shapes(jnp.shape(v), values.shape[:-1]))
    for j in range(xs.size - 1):  # K is small: every interval's cubic, then the one V is in
        h = xs[j + 1] - xs[j]
        s = (v - xs[j]) / h
        s2, s3 = s * s, s * s * s
        y = ((2 * s3 - 3 * s2 + 1) * values[..., j] + (s3 - 2 * s2 + s) * h * slopes[..., j]
             + (-2 * s3 + 3 * s2) * values[..., j + 1] + (s3 - s2) * h * slopes[..., j + 1])
        inside = (v >= xs[j]) & ((v < xs[j + 1]) if j < xs.size - 2 else (v <= xs[j + 1]))
        out = jnp.where(inside, y, out)
    return out


def scheduled_factors(params):
    """Eq. (48)'s `(a [A/cm], b [A/rad], c [A/(N m)])` at the parameters' speed `params.V`: the
    `Params` fields themselves without a schedule (the paper's law, bit for bit), else times the
    schedule's multipliers at `V`."""
    # Anything with `a, b, c` (the real-time controller's factor holder) counts as unscheduled.
    schedule = getattr(params, "feel_schedule", None)
    if schedule is None:
        return params.a, params.b, params.c
    ga, gb, gc = schedule.multipliers(params.V)
    return params.a * ga, params.b * gb, params.c * gc


def check_schedule_values(schedule) -> None:
    """Refuse concrete non-finite multipliers (built by `eqx.tree_at`, which skips `__init__`)."""
    for name in SCHEDULED_FACTORS:
        for k, v in enumerate(getattr(schedule, name)):
            if isinstance(v, jax.core.Tracer):
                continue
            arr = np.asarray(v)
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"parameter feel_schedule.{name}[{k}]={arr.ravel()[~np.isfinite(arr.ravel())][0]!r} "
                                 "is not allowed; every multiplier must be finite (-)")

