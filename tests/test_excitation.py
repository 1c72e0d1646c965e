"""Multisine design (issue 3): spectra, phases, crest factors, amplitude files, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.design import design_multisine, interpolate_amplitudes, summarize_design
from cubli_sysid.excitation.lines import band_bins, select_lines
from cubli_sysid.excitation.multisine import crest_factor
from cubli_sysid.excitation.phases import _lp_objective, minimize_crest_factor, schroeder_phases
from cubli_sysid.io.amplitudes import read_amplitude_csv, read_amplitude_spectrum


def plain_multisine(lines, amplitudes, phases, N):
    """r[t] = sum_k A_k sin(2 pi k t / N + phi_k), one sine at a time (no FFT)."""
    t = np.arange(N)
    out = np.zeros(N)
    for k, a, p in zip(lines, amplitudes, phases, strict=True):
        out += a * np.sin(2 * np.pi * k * t / N + p)
    return out


@pytest.fixture(scope="module")
def minimized():
    return design_multisine(phases="minimized")


@pytest.fixture(scope="module")
def random_design():
    return design_multisine(phases="random")


# ------------------------------------------------------------------------ spectra


@pytest.mark.parametrize("lines", ["full", "odd", "random-odd"])
@pytest.mark.parametrize("phases", ["random", "schroeder"])
def test_fft_energy_only_on_lines_with_exact_amplitudes(lines, phases):
    with pytest.warns(CubliWarning) if phases == "schroeder" else _nullcontext():
        d = design_multisine(lines=lines, phases=phases, seed=3)
    r = d.r()
    N = d.samples_per_period
    X = np.fft.rfft(r, axis=-1)
    mag = np.abs(X)
    scale = mag.max()
    mask = np.zeros(N // 2 + 1, dtype=bool)
    mask[d.lines] = True
    assert np.all(mag[:, ~mask] <= 1e-12 * scale)
    want = np.broadcast_to(d.amplitudes, (4, d.lines.size))
    np.testing.assert_allclose(2 * mag[:, d.lines] / N, want, rtol=1e-12)
    # detection lines carry no energy
    if d.detection_lines.size:
        assert np.all(mag[:, d.detection_lines] <= 1e-12 * scale)
    # phase of bin k is phi - pi/2 (sine convention)
    ang = np.angle(X[:, d.lines] * np.exp(-1j * (d.phases - np.pi / 2)))
    assert np.max(np.abs(ang)) < 1e-9


def _nullcontext():
    import contextlib

    return contextlib.nullcontext()


def test_r_reproduces_from_amplitudes_and_phases(minimized):
    d = minimized
    r = d.r()
    for i in range(d.realizations):
        ref = plain_multisine(d.lines, d.amplitudes, d.phases[i], d.samples_per_period)
        np.testing.assert_allclose(r[i], ref, rtol=0, atol=1e-12)


def test_rms_of_whole_signal_is_exact():
    d = design_multisine(rms=0.23, lines="odd", seed=5)
    for i in range(d.realizations):
        x = d.r_full(i)
        assert x.size == 8 * 500
        assert abs(np.sqrt(np.mean(x**2)) - 0.23) < 1e-12
    # the flat default: every line the same amplitude sqrt(2 rms^2 / F)
    d = design_multisine()
    np.testing.assert_allclose(d.amplitudes, np.sqrt(2 * 0.15**2 / 50), rtol=1e-13)


def test_default_design_is_the_papers():
    d = design_multisine()
    assert d.fs == 50 and d.samples_per_period == 500
    np.testing.assert_array_equal(d.lines, np.arange(1, 51))
    np.testing.assert_allclose(d.f, np.arange(1, 51) * 0.1, rtol=1e-14)
    assert d.realizations == 4 and d.periods == 7 and d.transient_periods == 1
    assert d.detection_lines.size == 0
    assert d.seed == 0
    assert np.all((d.phases >= 0) & (d.phases < 2 * np.pi))
    s = summarize_design(d)
    assert s.samples_per_period == 500 and s.period_duration == 10.0
    assert s.duration == 4 * 8 * 10.0
    assert s.n_lines == 50 and s.f_low == pytest.approx(0.1) and s.f_high == pytest.approx(5.0)
    np.testing.assert_allclose(s.rms, 0.15, rtol=1e-12)
    np.testing.assert_allclose(s.crest, s.peak / s.rms, rtol=1e-14)
    np.testing.assert_allclose(s.peak, np.abs(d.r()).max(axis=1), rtol=0)


# ------------------------------------------------------------------------ line sets


def test_odd_lines():
    d = design_multisine(lines="odd", f_min=0.2, f_max=4.0)
    np.testing.assert_array_equal(d.lines, np.arange(3, 41, 2))
    np.testing.assert_array_equal(d.detection_lines, np.arange(2, 41, 2))


@pytest.mark.parametrize("group_size", [2, 3, 4])
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_random_odd_leaves_one_odd_line_out_per_group(group_size, seed):
    d = design_multisine(lines="random-odd", group_size=group_size, seed=seed)
    odd = np.arange(1, 51, 2)  # 25 odd lines of the default band
    excited = set(d.lines.tolist())
    assert excited <= set(odd.tolist())
    n_groups = odd.size // group_size
    for g in range(n_groups):
        group = odd[g * group_size:(g + 1) * group_size]
        assert sum(k in excited for k in group) == group_size - 1
    tail = odd[n_groups * group_size:]
    assert all(k in excited for k in tail)
    dropped = sorted(set(odd.tolist()) - excited)
    assert len(dropped) == n_groups
    # detection lines: every unexcited bin of the band (even ones and the dropped odd ones)
    np.testing.assert_array_equal(
        d.detection_lines, np.array(sorted(set(range(1, 51)) - excited)))
    assert d.extra["group_size"] == group_size


def test_random_odd_depends_on_seed_and_is_reproducible():
    a = design_multisine(lines="random-odd", seed=11)
    b = design_multisine(lines="random-odd", seed=11)
    c = design_multisine(lines="random-odd", seed=12)
    np.testing.assert_array_equal(a.lines, b.lines)
    np.testing.assert_array_equal(a.phases, b.phases)
    assert not np.array_equal(a.phases, c.phases[:, : a.phases.shape[1]]) or \
        not np.array_equal(a.lines, c.lines)


def test_select_lines_full_band():
    exc, det = select_lines(3, 9)
    np.testing.assert_array_equal(exc, np.arange(3, 10))
    assert det.size == 0


# ------------------------------------------------------------------------ phases


def test_schroeder_flat_matches_closed_form():
    with pytest.warns(CubliWarning, match="deterministic"):
        d = design_multisine(phases="schroeder")
    F = d.lines.size
    k = np.arange(1, F + 1)
    closed = -np.pi * k * (k - 1) / F + np.pi / 2  # cosine phases, +pi/2 for sines
    for i in range(d.realizations):
        diff = np.angle(np.exp(1j * (d.phases[i] - closed)))
        assert np.max(np.abs(diff)) < 1e-9
    # the cosine form as published: sum cos(2 pi k t/N - pi k (k-1)/F)
    t = np.arange(d.samples_per_period)
    cos_form = sum(d.amplitudes[j] * np.cos(2 * np.pi * d.lines[j] * t / 500
                                            - np.pi * k[j] * (k[j] - 1) / F) for j in range(F))
    np.testing.assert_allclose(d.r()[0], cos_form, rtol=0, atol=1e-12)
    assert crest_factor(d.r()[0]) == pytest.approx(1.72, abs=0.01)


def test_schroeder_general_amplitudes_plain_formula():
    rng = np.random.default_rng(4)
    a = rng.uniform(0.2, 2.0, 17)
    p = a**2 / np.sum(a**2)
    ref = np.empty(17)
    for kk in range(17):  # phi_k = -2 pi sum_{l<k} (k - l) p_l, 0-based k, l
        ref[kk] = -2 * np.pi * sum((kk - ll) * p[ll] for ll in range(kk)) + np.pi / 2
    diff = np.angle(np.exp(1j * (schroeder_phases(a) - ref)))
    assert np.max(np.abs(diff)) < 1e-12


def test_minimized_crest_factor_default_design(minimized, random_design):
    cf_min = crest_factor(minimized.r())
    cf_rand = crest_factor(random_design.r())
    assert np.all(cf_min <= 1.6), cf_min
    assert np.all(cf_min < cf_rand)
    assert np.all(cf_rand > 2.3)  # random phases: about 3
    # the amplitude spectrum is untouched
    np.testing.assert_array_equal(minimized.amplitudes, random_design.amplitudes)
    X = np.fft.rfft(minimized.r(), axis=-1)
    np.testing.assert_allclose(2 * np.abs(X[:, minimized.lines]) / 500,
                               np.broadcast_to(minimized.amplitudes, (4, 50)), rtol=1e-12)
    np.testing.assert_allclose(minimized.extra["crest_factors"], cf_min, rtol=1e-14)


def test_minimize_never_worse_and_non_flat_spectrum():
    lines = np.arange(2, 40, 3)
    amps = np.linspace(1.0, 0.2, lines.size)
    start = np.random.default_rng(9).uniform(0, 2 * np.pi, (3, lines.size))
    phi = minimize_crest_factor(lines, amps, start, 256)
    from cubli_sysid.excitation.multisine import multisine

    cf0 = crest_factor(multisine(lines, amps, start, 256))
    cf1 = crest_factor(multisine(lines, amps, phi, 256))
    assert phi.shape == start.shape
    assert np.all(cf1 <= cf0) and np.all(cf1 < 0.8 * cf0)
    # single realization (1-D phases) keeps its shape; no stages leaves the start as is
    one = minimize_crest_factor(lines, amps, start[0], 256, clip_iterations=0, p_schedule=())
    np.testing.assert_allclose(one, np.mod(start[0], 2 * np.pi), rtol=0, atol=0)


def test_lp_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    lines = np.arange(1, 21)
    amps = rng.uniform(0.5, 1.5, 20)
    phi = rng.uniform(0, 2 * np.pi, 2 * 20)
    for p in (4.0, 32.0):
        _, grad, _, _ = _lp_objective(phi, lines, amps, 128, 2, p)
        h = 1e-6
        num = np.empty_like(phi)
        for i in range(phi.size):
            e = np.zeros_like(phi)
            e[i] = h
            num[i] = (_lp_objective(phi + e, lines, amps, 128, 2, p)[0]
                      - _lp_objective(phi - e, lines, amps, 128, 2, p)[0]) / (2 * h)
        np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-8 * np.abs(num).max())


def test_same_seed_same_design_different_seed_differs():
    a = design_multisine(seed=42, phases="minimized", realizations=2)
    b = design_multisine(seed=42, phases="minimized", realizations=2)
    c = design_multisine(seed=43, phases="minimized", realizations=2)
    assert a.phases.tobytes() == b.phases.tobytes()
    assert a.r().tobytes() == b.r().tobytes()
    assert not np.array_equal(a.phases, c.phases)


# ------------------------------------------------------------------------ amplitude spectra


def test_amplitude_csv_linear_interpolation(tmp_path):
    p = tmp_path / "amps.csv"
    p.write_text("# more power at high frequency\nf,amplitude\n0.1, 1.0\n5.0, 2.0\n")
    f, a = read_amplitude_csv(p)
    np.testing.assert_array_equal(f, [0.1, 5.0])
    d = design_multisine(amplitude_spectrum=read_amplitude_spectrum(p), rms=0.2)
    fk = np.arange(1, 51) * 0.1
    shape = 1.0 + (fk - 0.1) / 4.9
    np.testing.assert_allclose(d.amplitudes / d.amplitudes[0], shape, rtol=1e-12)
    assert np.sqrt(np.sum(d.amplitudes**2) / 2) == pytest.approx(0.2, rel=1e-13)
    assert d.extra["amplitude_source"] == "amps.csv"
    assert len(d.extra["amplitude_sha256"]) == 64


def test_default_max_current_is_the_nominal_limit():
    from cubli_sysid.edge import NOMINAL
    from cubli_sysid.excitation.design import DEFAULT_MAX_CURRENT

    assert DEFAULT_MAX_CURRENT == NOMINAL.i_max


def test_amplitude_arrays_and_example_file():
    from cubli_sysid.io.files import data_path

    d = design_multisine(amplitude_spectrum=(np.array([0.0, 10.0]), np.array([3.0, 3.0])))
    np.testing.assert_allclose(d.amplitudes, np.sqrt(2 * 0.15**2 / 50), rtol=1e-13)
    ex = data_path("examples", "amplitudes-pole.csv")
    d = design_multisine(amplitude_spectrum=read_amplitude_spectrum(ex))
    i_pole = int(np.argmin(np.abs(d.f - 1.6)))
    assert d.amplitudes[i_pole] > 1.5 * d.amplitudes[-1]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("f,a\n0.1,1\n", "at least two rows"),
        ("0.1,1\n0.1,2\n", "increase"),
        ("0.1,1\n5,-1\n", ">= 0"),
        ("0.1,1\n5,x\n", "expected two numbers"),
        ("0.1,1,3\n5,1,3\n", "2 columns"),
        ("0.1,1\n5,nan\n", "finite"),
        ("0.5,1\n5,1\n", "covers 0.5 to 5 Hz"),
        ("0.1,0\n5,0\n", "amplitude is zero"),
    ],
)
def test_amplitude_csv_errors(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(CubliError, match=match) as ei:
        design_multisine(amplitude_spectrum=read_amplitude_spectrum(p))
    assert "bad.csv" in str(ei.value) and "\n" not in str(ei.value)


def test_amplitude_csv_missing(tmp_path):
    with pytest.raises(CubliError, match="--amplitudes file not found"):
        read_amplitude_spectrum(tmp_path / "nope.csv")


def test_interpolate_refuses_extrapolation():
    with pytest.raises(CubliError, match="no extrapolation"):
        interpolate_amplitudes(np.array([1.0, 2.0]), np.array([1.0, 1.0]), np.array([0.5, 1.5]))


# ------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"f_max": 25.0}, "--f-max must be below fs/2 = 25 Hz"),
        ({"f_max": 30.0}, "--f-max"),
        ({"f_min": 0.05}, "--f-min must be at least --df"),
        ({"df": 0.3}, "--df"),
        ({"fs": 50.0, "df": 0.7}, "not an integer"),
        ({"realizations": 1}, "--realizations"),
        ({"periods": 1}, "--periods"),
        ({"transient_periods": -1}, "--transient-periods"),
        ({"rms": 0.0}, "--rms"),
        ({"rms": -0.1}, "--rms"),
        ({"rms": float("nan")}, "--rms"),
        ({"fs": -5.0}, "--fs"),
        ({"df": 0.0}, "--df"),
        ({"f_min": 3.0, "f_max": 2.0}, "--f-max"),
        ({"lines": "even"}, "--lines"),
        ({"phases": "zero"}, "--phases"),
        ({"lines": "random-odd", "group_size": 1}, "--group-size"),
        ({"lines": "random-odd", "group_size": 40}, "--group-size"),
        ({"seed": -1}, "--seed"),
        ({"realizations": 2.5}, "--realizations"),
        ({"max_current": 0.0}, "--max-current"),
        ({"f_min": 0.11, "f_max": 0.19}, "no line"),
        ({"lines": "odd", "f_min": 0.2, "f_max": 0.2}, "no odd line"),
    ],
)
def test_bad_arguments_name_the_option(kwargs, option):
    with pytest.raises(CubliError, match=option) as ei:
        design_multisine(**kwargs)
    assert "\n" not in str(ei.value)


def test_max_current_names_the_peak():
    msg = r"peak 1\.\d+ A \(realization \d\) exceeds --max-current 1 A"
    with pytest.raises(CubliError, match=msg):
        design_multisine(rms=0.5, max_current=1.0)
    # default limit is the nominal i_max = 5 A
    with pytest.raises(CubliError, match="--max-current 5 A"):
        design_multisine(rms=2.0)
    d = design_multisine(rms=0.5, max_current=1.0, phases="minimized", realizations=2)
    assert np.abs(d.r()).max() <= 1.0


def test_band_bins_off_grid_edges():
    N, k0, k1 = band_bins(50.0, 0.15, 4.96, 0.1)
    assert (N, k0, k1) == (500, 2, 49)
    N, k0, k1 = band_bins(100.0, 0.25, 10.0, 0.25)
    assert (N, k0, k1) == (400, 1, 40)


@pytest.mark.slow
def test_minimized_crest_factor_over_many_seeds():
    """The <= 1.6 claim holds for every realization over 100 seeds, not just seed 0."""
    worst = 0.0
    for seed in range(100):
        rand = design_multisine(seed=seed)
        d = design_multisine(seed=seed, phases="minimized")
        cf = crest_factor(d.r())
        assert np.all(cf <= 1.6), (seed, cf)
        assert np.all(cf < crest_factor(rand.r()))
        worst = max(worst, cf.max())
    assert worst < 1.5  # measured: 1.43 at worst


@settings(max_examples=40, deadline=None)
@given(
    fs=st.sampled_from([20.0, 50.0, 100.0, 200.0]),
    df=st.sampled_from([0.1, 0.2, 0.25, 0.5, 1.0]),
    lo=st.integers(1, 5),
    width=st.integers(0, 30),
    kind=st.sampled_from(["full", "odd", "random-odd"]),
    group=st.integers(2, 4),
    rms=st.floats(0.01, 1.0),
    seed=st.integers(0, 2**32),
)
def test_property_lines_spectrum_and_rms(fs, df, lo, width, kind, group, rms, seed):
    N = round(fs / df)
    hi = min(lo + width, (N - 1) // 2)
    try:
        d = design_multisine(fs=fs, df=df, f_min=lo * df, f_max=hi * df, lines=kind,
                             group_size=group if kind == "random-odd" else None, rms=rms,
                             seed=seed, realizations=2, periods=2)
    except CubliError as exc:  # only legitimate refusals: no odd line / too few for a group
        assert "odd line" in str(exc) or "--group-size" in str(exc)
        return
    assert d.samples_per_period == N
    assert d.lines.min() >= lo and d.lines.max() <= hi
    X = np.fft.rfft(d.r(), axis=-1)
    mask = np.zeros(N // 2 + 1, dtype=bool)
    mask[d.lines] = True
    assert np.all(np.abs(X[:, ~mask]) <= 1e-12 * np.abs(X).max())
    np.testing.assert_allclose(2 * np.abs(X[:, d.lines]) / N,
                               np.broadcast_to(d.amplitudes, X[:, d.lines].shape), rtol=1e-11)
    np.testing.assert_allclose(np.sqrt(np.mean(d.r() ** 2, axis=-1)), rms, rtol=1e-12)
    band = set(range(lo, hi + 1))
    assert set(d.lines.tolist()) | set(d.detection_lines.tolist()) == band
    assert not set(d.lines.tolist()) & set(d.detection_lines.tolist())
