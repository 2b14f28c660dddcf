"""ISO 8608 roads: the measured PSD against the class line, the variance against its closed form."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

import jaxsbw

V, DT, T1 = 20.0, 5e-3, 500.0  # a 10 km road sampled every 0.1 m: Welch segments of 819 m


def _band_errors(road, road_class, dx, bands):
    """log10(measured / class) of the Welch PSD averaged over each log band (cycles/m)."""
    n, psd = scipy.signal.welch(road, fs=1.0 / dx, nperseg=2**13)
    errors = []
    for lo, hi in zip(bands[:-1], bands[1:]):
        inside = (n >= lo) & (n < hi)
        errors.append(math.log10(psd[inside].mean() / jaxsbw.iso8608_psd(n[inside], road_class).mean()))
    return np.array(errors)


@pytest.mark.parametrize("road_class", ["A", "D", "H"])
def test_welch_psd_follows_the_class_line(road_class):
    road = jaxsbw.iso8608_road(road_class, V=V, t1=T1, dt=DT, seed=3)
    assert road.shape == (round(T1 / DT) + 1,) and road.dtype == np.float64
    # Six log bands well inside the generated 0.011-2.83 cycles/m. Measured: at most 0.012 in
    # log10 (3%); the tolerance, 0.04 (10%), is far below a factor 2 in G_d(n0) (0.30: a class's
    # upper bound instead of its mean) or a missing factor 2 in the amplitudes.
    errors = _band_errors(road, road_class, V * DT, np.logspace(math.log10(0.02), math.log10(2.0), 7))
    assert np.max(np.abs(errors)) < 0.04, errors


def test_welch_psd_follows_another_waviness():
    road = jaxsbw.iso8608_road("C", V=V, t1=T1, dt=DT, seed=4, waviness=3.0)
    dx = V * DT
    n, psd = scipy.signal.welch(road, fs=1.0 / dx, nperseg=2**13)
    inside = (n > 0.05) & (n < 2.0)
    # The fitted log-log slope is -waviness (3, not the default 2).
    slope = np.polyfit(np.log10(n[inside]), np.log10(psd[inside]), 1)[0]
    assert abs(slope + 3.0) < 0.05, slope


@pytest.mark.parametrize("road_class, waviness", [("B", 2.0), ("F", 2.0), ("C", 1.0), ("C", 2.5)])
def test_variance_is_the_integral_of_the_psd_over_the_band(road_class, waviness):
    lo, hi = 0.011, 2.83
    closed = jaxsbw.iso8608_variance(road_class, waviness=waviness)
    numeric = scipy.integrate.quad(lambda n: jaxsbw.iso8608_psd(n, road_class, waviness=waviness), lo, hi,
                                   limit=200)[0]
    np.testing.assert_allclose(closed, numeric, rtol=1e-8)
    road = jaxsbw.iso8608_road(road_class, V=V, t1=T1, dt=DT, seed=5, waviness=waviness)
    # Each line carries its cell's exact share, so only the cross terms of lines that are not
    # whole periods over the record remain: measured 0.1%.
    np.testing.assert_allclose(np.var(road), closed, rtol=0.01)


def test_classes_are_a_factor_four_apart_from_16e_6():
    # ISO 8608's geometric means (not the upper bounds of the classes).
    assert jaxsbw.ISO8608_GD_N0["A"] == pytest.approx(16e-6)
    assert jaxsbw.ISO8608_GD_N0["H"] == pytest.approx(262144e-6)
    a = jaxsbw.iso8608_road("A", V=10.0, t1=20.0, seed=1)
    c = jaxsbw.iso8608_road("C", V=10.0, t1=20.0, seed=1)
    np.testing.assert_allclose(c, 4.0 * a, rtol=1e-12)  # same phases, 16 x the PSD


def test_seeds_reproduce_and_differ():
    a = jaxsbw.iso8608_road("C", V=15.0, t1=2.0, seed=7)
    np.testing.assert_array_equal(a, jaxsbw.iso8608_road("C", V=15.0, t1=2.0, seed=7))
    b = jaxsbw.iso8608_road("C", V=15.0, t1=2.0, seed=8)
    assert np.max(np.abs(a - b)) > 0.1 * np.std(a)


def test_the_sum_is_the_harmonic_superposition():
    # An independent evaluation: the cosines summed directly at the samples, on the line grid
    # and amplitudes the docstring states, with the same phases.
    V_, dt, t1, seed = 25.0, 0.02, 4.0, 11  # dx = 0.5 m: lines above the Nyquist 1 cycle/m alias
    road = jaxsbw.iso8608_road("D", V=V_, t1=t1, dt=dt, seed=seed)
    dx = V_ * dt
    from jaxsbw._simulation.roads import _fft_length

    M = _fft_length(max(road.size, math.ceil(8 / (0.011 * dx))))
    spacing = 1 / (M * dx)
    k = np.arange(1, math.ceil(2.83 / spacing) + 2)
    lo = np.clip((k - 0.5) * spacing, 0.011, 2.83)
    hi = np.clip((k + 0.5) * spacing, 0.011, 2.83)
    power = np.array([scipy.integrate.quad(lambda n: jaxsbw.iso8608_psd(n, "D"), a, b)[0] if b > a else 0.0
                      for a, b in zip(lo, hi)])
    k, amplitude = k[power > 0], np.sqrt(2 * power[power > 0])
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, size=k.size)
    x = dx * np.arange(road.size)
    direct = (amplitude[:, None] * np.cos(2 * np.pi * spacing * k[:, None] * x[None, :] + phase[:, None])).sum(0)
    np.testing.assert_allclose(road, direct, rtol=0, atol=1e-9 * np.max(np.abs(direct)))


def test_a_long_road_is_cheap():
    road = jaxsbw.iso8608_road("C", V=30.0, t1=600.0, dt=1e-3)
    assert road.shape == (600001,) and np.all(np.isfinite(road))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(road_class="I"), "road_class"),
        (dict(road_class="a"), "road_class"),
        (dict(road_class=3), "road_class"),
        (dict(V=0.0), "V"),
        (dict(V=-5.0), "V"),
        (dict(V=math.inf), "V"),
        (dict(V="20"), "V"),
        (dict(t1=0.0), "t1"),
        (dict(t1=math.nan), "t1"),
        (dict(t1=1.0005), "t1"),
        (dict(dt=0.0), "dt"),
        (dict(dt=2.0), "t1"),
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(seed=True), "seed"),
        (dict(waviness=0.0), "waviness"),
        (dict(waviness=math.inf), "waviness"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, name):
    args = dict(road_class="C", V=20.0, t1=1.0, dt=1e-3, seed=0) | kwargs
    road_class = args.pop("road_class")
    with pytest.raises(ValueError, match=rf"^{name}="):
        jaxsbw.iso8608_road(road_class, **args)


def test_experiment_smoke(tmp_path):
    from helpers import load_experiment

    result = load_experiment("iso8608_psd").main(out=tmp_path, smoke=True)
    assert (tmp_path / "iso8608_psd.png").is_file() and (tmp_path / "results.md").is_file()
    # A 50 s road (1 km), 82 m Welch segments: measured at most 0.043 RMS and 0.11 in one band
    # (log10), against 0.30 in every band for a class off by a factor 2.
    for row in result["classes"].values():
        assert row["rms_log10_error"] < 0.08 and row["max_abs_log10_error"] < 0.2
        assert abs(row["variance_over_closed_form"] - 1) < 0.05
