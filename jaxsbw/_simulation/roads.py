"""Random road profiles of the ISO 8608 roughness classes, sampled in time under the wheel.

ISO 8608:2016 classifies a road by the displacement power spectral density (PSD) of its
longitudinal profile, a straight line on log-log axes:

$$G_d(n) = G_d(n_0) (n / n_0)^{-w}, \\qquad n_0 = 0.1 \\text{ cycles/m}, \\quad w = 2,$$

`n` the spatial frequency (cycles/m) and `G_d(n_0)` (m^3) the class's unevenness index.
Classes A to H are a factor of 4 apart in `G_d(n_0)`; the generator uses each class's geometric
mean (16e-6 m^3 for A up to 262144e-6 m^3 for H), not its upper bound.

The profile is the harmonic superposition of Tyan et al. (2009) and Múčka (2018),

$$h(x) = \\sum_i A_i \\cos(2 \\pi n_i x + \\varphi_i), \\qquad A_i = \\sqrt{2 G_d(n_i) \\Delta n},$$

with phases `phi_i` uniform on `[0, 2 pi)`, evaluated exactly (not approximated) by one FFT:
on a uniform grid of lines `n_i = i / (M dx)` and sample points `x_j = j dx`, the sum is the
real part of an inverse discrete Fourier transform of length `M` (see `iso8608_road`).

NumPy, not JAX: the road is an exogenous input, drawn once and never differentiated, and
`numpy.random.Generator` gives a reproducible stream of phases for a seed without tracing or
compiling anything.
"""

import math

import jax.numpy as jnp
import numpy as np

from .validation import check_int, is_traced, refuse_tracers

ROAD_CLASSES: tuple[str, ...] = ("A", "B", "C", "D", "E", "F", "G", "H")

# Geometric mean of each class's band of G_d(n0) (m^3), ISO 8608:2016 Table 1: 16e-6 for A,
# times 4 per class.
ISO8608_GD_N0: dict[str, float] = {c: 16e-6 * 4.0**i for i, c in enumerate(ROAD_CLASSES)}

N0 = 0.1  # cycles/m: the reference spatial frequency of ISO 8608
BAND = (0.011, 2.83)  # cycles/m: the spatial band the road is generated in

# The lines are spaced at most this finely apart whatever the road's length, so that the
# band's lowest octave (0.011-0.022 cycles/m, which carries most of the variance when
# w = 2) holds at least 8 lines: a short road is then a piece of a long one rather than a sum
# of a few cosines (the road's period, 1 / spacing, is then >= 727 m).
_MAX_LINE_SPACING = BAND[0] / 8  # cycles/m


def iso8608_psd(n, road_class: str, *, waviness: float = 2.0):
    """The ISO 8608 displacement PSD `G_d(n) = G_d(n_0) (n / n_0)^-waviness` (m^3) of a class
    at spatial frequencies `n` (cycles/m), `n_0 = 0.1` cycles/m; `G_d(n_0)` is the class's
    geometric mean (`jaxsbw.ISO8608_GD_N0`, m^3)."""
    _check_class(road_class)
    _check_waviness(waviness)
    if is_traced(n):  # inside jit, vmap or grad: the formula alone (its values cannot be checked here)
        return ISO8608_GD_N0[road_class] * (jnp.asarray(n, dtype=jnp.float64) / N0) ** (-waviness)
    n = np.asarray(n, dtype=np.float64)
    if not np.all(np.isfinite(n) & (n > 0)):
        raise ValueError(f"n holds {float(n[~(np.isfinite(n) & (n > 0))].flat[0])!r}, which is not allowed; spatial "
                         "frequencies must be finite and > 0 (cycles/m)")
    return ISO8608_GD_N0[road_class] * (n / N0) ** (-waviness)


def iso8608_variance(road_class: str, *, waviness: float = 2.0, band=BAND) -> float:
    """The road's variance (m^2): the closed-form integral of `jaxsbw.iso8608_psd` over the
    spatial `band` (cycles/m; default 0.011-2.83, the band `jaxsbw.iso8608_road` generates)."""
    refuse_tracers("iso8608_variance", (waviness, band), "it returns a Python float; inside jit integrate "
                   "jaxsbw.iso8608_psd, which takes traced values")
    _check_class(road_class)
    _check_waviness(waviness)
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise ValueError(f"band={band!r} is not allowed; give (low, high) in cycles/m") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"band={band!r} is not allowed; it must be finite with 0 < low < high (cycles/m)")
    return float(_psd_integral(np.float64(lo), np.float64(hi), road_class, waviness))


def iso8608_road(road_class: str, *, V: float, t1: float, dt: float = 1e-3, seed: int = 0,
                 waviness: float = 2.0) -> np.ndarray:
    """A random road of an ISO 8608 class: its height (m) under a wheel moving at speed `V`.

    The profile has the displacement PSD $G_d(n) = G_d(n_0) (n / n_0)^{-w}$ (m^3),
    $n_0 = 0.1$ cycles/m, over the spatial band 0.011-2.83 cycles/m, and is sampled at
    $x = V t$ on the time grid $t = 0, dt, \\dots, t_1$. As `simulate(..., road=)` takes it,
    `dt` is the controller's period `params.ctrl_period` (not the output interval: a trace
    is read at every controller sample, and a longer one is cut). ISO 8608:2016 gives the classes; the generator is the harmonic
    superposition of Tyan et al. (2009) and Múčka (2018),

    $$h(x) = \\sum_i A_i \\cos(2 \\pi n_i x + \\varphi_i),$$

    with lines $n_i = i \\Delta n$ on a uniform grid and phases $\\varphi_i$ uniform on
    $[0, 2\\pi)$, drawn by `numpy.random.default_rng(seed)`. Each line carries the PSD's exact
    integral over its cell, $A_i = \\sqrt{2 \\int_{cell} G_d \\, dn}$ (the cells are cut at the
    band's edges), so the road's variance is the band's closed form
    ([`jaxsbw.iso8608_variance`][]) for any spacing. The spacing is $\\Delta n = 1/(M V dt)$
    with $M$ at least the number of samples (the road does not repeat within `t1`) and
    $\\Delta n \\le 0.011/8$ cycles/m (at least 8 lines in the band's lowest octave). On
    this grid the sum at the samples is the real part of one inverse FFT of length $M$,
    computed exactly in $O(M \\log M)$ time and $O(M)$ memory: no matrix of samples by lines
    (a 600 s road at 30 m/s and 1 ms takes a few tenths of a second). Lines above the
    sampling's Nyquist frequency $1/(2 V dt)$ alias as they would on sampling the continuous
    road, so keep $V dt < 0.18$ m to see the whole band.

    The road has zero mean and does not start at zero; a simulation from rest (the loop at
    rest with $w = 0$) sees a step of $h(0)$ at $t = 0$. The same arguments give the same
    road; another seed another road; another `t1`, `V` or `dt` another line grid and so
    another road (not a prefix of a longer one).

    **Arguments:**

    - `road_class`: `"A"` (very good) to `"H"` (very poor), `jaxsbw.ROAD_CLASSES`.
    - `V`: vehicle speed (m/s), finite and > 0.
    - `t1`: duration (s), finite, > 0 and a whole multiple of `dt` (to within 1e-9 relative),
      so that the grid ends exactly at `t1` as `jaxsbw.simulate`'s does.
    - `dt`: sample interval (s), finite and > 0; default 1 ms, the default `ctrl_period`.
    - `seed`: integer >= 0 selecting the phases.
    - `waviness`: the PSD's slope `w` (-), finite and > 0; ISO 8608 uses 2.

    **Returns:** a `(n + 1,)` float64 NumPy array of road heights (m), `n = round(t1 / dt)`.

    **Raises:** `ValueError` naming the argument, its value and what is allowed.
    """
    _check_class(road_class)
    for name, value in (("V", V), ("t1", t1), ("dt", dt), ("waviness", waviness)):
        refuse_tracers(f"iso8608_road's {name}", value, "the road is drawn by NumPy before the simulation: "
                       "generate it with concrete numbers and pass it to simulate(..., road=) (its heights "
                       "may then be traced)")
    V = _positive("V", V, "m/s")
    t1 = _positive("t1", t1, "s")
    dt = _positive("dt", dt, "s")
    seed = check_int("seed", seed, 0)
    _check_waviness(waviness)
    steps = round(t1 / dt)
    if steps < 1 or abs(t1 / dt - steps) > 1e-9 * max(steps, 1):
        raise ValueError(
            f"t1={t1!r} is not allowed with dt={dt!r}; it must be a whole multiple of dt (and >= dt), "
            "so that the grid ends at t1 (s)"
        )
    num_samples = steps + 1
    dx = V * dt  # m between samples
    M = _fft_length(max(num_samples, math.ceil(1.0 / (_MAX_LINE_SPACING * dx))))
    spacing = 1.0 / (M * dx)  # cycles/m between lines
    lo, hi = BAND
    lines = np.arange(math.floor(lo / spacing + 0.5), math.ceil(hi / spacing - 0.5) + 1)
    lines = lines[lines >= 1]
    edges_lo = np.clip((lines - 0.5) * spacing, lo, hi)
    edges_hi = np.clip((lines + 0.5) * spacing, lo, hi)
    power = _psd_integral(edges_lo, edges_hi, road_class, waviness)  # m^2 per line
    keep = power > 0
    lines, amplitude = lines[keep], np.sqrt(2.0 * power[keep])
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=lines.size)
    # h(x_j) = Re sum_i A_i e^{i phi_i} e^{2 pi i (line_i mod M) j / M}: lines above the grid's
    # length fold onto their alias, which is what sampling the continuous sum gives.
    coefficients = amplitude * np.exp(1j * phase)
    spectrum = np.zeros(M, dtype=np.complex128)
    np.add.at(spectrum, lines % M, coefficients)
    road = np.fft.ifft(spectrum).real[:num_samples] * M
    return np.ascontiguousarray(road, dtype=np.float64)


def _psd_integral(lo, hi, road_class, waviness):
    """Closed-form integral of G_d from `lo` to `hi` (cycles/m), m^2."""
    gd0 = ISO8608_GD_N0[road_class]
    if waviness == 1.0:
        return gd0 * N0 * np.log(hi / lo)
    e = 1.0 - waviness
    return gd0 * N0**waviness * (hi**e - lo**e) / e


def _fft_length(n: int) -> int:
    """The smallest 2^a 3^b 5^c >= n (lengths numpy's FFT handles fastest)."""
    best = 1 << max(n - 1, 0).bit_length()
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _check_class(road_class) -> None:
    if not isinstance(road_class, str) or road_class not in ROAD_CLASSES:
        raise ValueError(f"road_class={road_class!r} is not allowed; choose one of {ROAD_CLASSES}")


def _check_waviness(waviness) -> None:
    _positive("waviness", waviness, "-")


def _positive(name: str, value, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number > 0 ({unit})")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is not allowed; it must be finite and > 0 ({unit})")
    return value
