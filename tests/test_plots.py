"""Plot functions draw what they are given: figures from data, nothing estimated inside."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.figure import Figure

from cubli_sysid import plots
from cubli_sysid.frf.data import FRFData


def _data(seed: int = 0, F: int = 30):
    rng = np.random.default_rng(seed)
    f = np.arange(1, F + 1) * 0.1
    G = (1.0 + rng.standard_normal(F)) * np.exp(1j * np.linspace(0, 6 * np.pi, F))
    vn = rng.uniform(1e-4, 1e-3, F)
    vt = vn * rng.uniform(0.2, 5.0, F)
    return f, G, vt, vn


def _line(ax, label: str):
    hits = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(hits) == 1, [ln.get_label() for ln in ax.get_lines()]
    return hits[0]


def test_frf_figure_draws_fig8_quantities_in_db():
    f, G, vt, vn = _data()
    Gm = G * (1 + 0.01j)
    fig = plots.frf_figure(f, G, vt, vn, G_model=Gm, output="omega_h", unit="(rad/s)/A")
    assert isinstance(fig, Figure)
    mag, phase, ratio = fig.axes[:3]
    # dB of amplitude and of the standard deviations, computed here independently
    np.testing.assert_allclose(_line(mag, r"$|\hat G|$ measured").get_ydata(),
                               [20 * np.log10(abs(g)) for g in G], rtol=1e-12)
    np.testing.assert_allclose(_line(mag, r"$\hat\sigma_G$ total std").get_ydata(),
                               [20 * np.log10(np.sqrt(v)) for v in vt], rtol=1e-12)
    np.testing.assert_allclose(_line(mag, r"$\hat\sigma_{G,n}$ noise std").get_ydata(),
                               [20 * np.log10(np.sqrt(v)) for v in vn], rtol=1e-12)
    np.testing.assert_allclose(_line(mag, "fitted model").get_ydata(),
                               20 * np.log10(np.abs(Gm)), rtol=1e-12)
    np.testing.assert_allclose(_line(mag, r"$|\hat G - G_{model}|$").get_ydata(),
                               20 * np.log10(np.abs(G) * 0.01), rtol=1e-9)
    np.testing.assert_allclose(_line(mag, r"$|\hat G|$ measured").get_xdata(), f)
    assert mag.get_xscale() == "log"
    assert "rad/s" in mag.get_ylabel()
    ph = _line(phase, r"$\hat G$").get_ydata()
    np.testing.assert_allclose(ph, np.degrees(np.angle(G)), atol=1e-12)
    assert np.all(np.abs(ph) <= 180)
    assert "omega_h" in fig.get_suptitle()


def test_frf_figure_without_model_has_no_model_or_error():
    f, G, vt, vn = _data()
    fig = plots.frf_figure(f, G, vt, vn)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert len(labels) == 3
    assert "fitted model" not in labels


def test_model_phase_line_is_broken_at_wraps():
    f, G, vt, vn = _data()
    fig = plots.frf_figure(f, G, vt, vn, G_model=G)
    y = np.asarray(_line(fig.axes[1], "model").get_ydata(), dtype=float)
    wraps = np.abs(np.diff(np.degrees(np.angle(G)))) > 180
    assert wraps.sum() >= 2
    assert np.isnan(y).sum() == wraps.sum()
    d = np.diff(y)
    assert np.all(np.abs(d[np.isfinite(d)]) < 180)  # no line drawn across a wrap


def test_variance_ratio_shows_negative_nonlinear_variance():
    f, G, vt, vn = _data(seed=3)
    neg = vt < vn
    assert 0 < neg.sum() < neg.size
    fig = plots.frf_figure(f, G, vt, vn, band=(0.5, 2.0))
    ax = fig.axes[2]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    low = next(v for k, v in lines.items() if k.startswith("total < noise"))
    high = lines[r"$\hat\sigma^2_G / \hat\sigma^2_{G,n}$"]
    assert f"({neg.sum()} of {neg.size})" in low.get_label()
    np.testing.assert_allclose(low.get_ydata(), 10 * np.log10(vt[neg] / vn[neg]), rtol=1e-12)
    np.testing.assert_allclose(high.get_ydata(), 10 * np.log10(vt[~neg] / vn[~neg]),
                               rtol=1e-12)
    assert np.all(np.asarray(low.get_ydata()) < 0)
    assert np.all(np.asarray(high.get_ydata()) >= 0)
    # the no-distortion band is drawn at its dB limits
    (span,) = [p for p in ax.patches]
    ys = span.get_transform().transform(span.get_path().vertices)[:, 1]
    lo_px, hi_px = ax.transData.transform([(1.0, 10 * np.log10(0.5)), (1.0, 10 * np.log10(2))])
    assert min(ys) == pytest.approx(lo_px[1], abs=1e-6)
    assert max(ys) == pytest.approx(hi_px[1], abs=1e-6)


def test_zero_noise_variance_does_not_break_the_figure():
    f, G, vt, vn = _data()
    vn = vn.copy()
    vn[3] = 0.0
    G = G.copy()
    G[5] = 0.0
    fig = plots.frf_figure(f, G, vt, vn)
    y = np.asarray(_line(fig.axes[0], r"$|\hat G|$ measured").get_ydata(), dtype=float)
    assert np.isnan(y[5]) and np.isfinite(np.delete(y, 5)).all()
    r = np.asarray(fig.axes[2].get_lines()[1].get_ydata(), dtype=float)
    assert np.isnan(r).sum() <= 1
    import io

    fig.savefig(io.BytesIO(), format="png")  # draws without error


def test_plot_frf_takes_frfdata_by_output_name():
    f, G, vt, vn = _data()
    F = f.size
    Gm = np.vstack([G, 2 * G])
    frf = FRFData(fs=50.0, samples_per_period=500, realizations=4, periods=7,
                  outputs=("theta_h", "omega_h"), lines=np.arange(1, F + 1), f=f,
                  G=Gm[:, None], var_total=np.vstack([vt, vt])[:, None],
                  var_noise=np.vstack([vn, vn])[:, None],
                  cov_total=np.zeros((F, 2, 2), complex), cov_noise=np.zeros((F, 2, 2), complex),
                  U_R=np.ones((1, 1, F), complex), Y_R=Gm[:, None])
    fig = plots.plot_frf(frf, "omega_h")
    np.testing.assert_allclose(_line(fig.axes[0], r"$|\hat G|$ measured").get_ydata(),
                               20 * np.log10(2 * np.abs(G)), rtol=1e-12)
    from cubli_sysid.errors import CubliError

    with pytest.raises(CubliError, match="omega_w"):
        plots.plot_frf(frf, "omega_w")


def test_time_figure_one_axis_per_signal():
    n, fs = 200, 50.0
    t = np.arange(n) / fs
    sig = {"r": np.sin(t), "u": np.cos(t), "theta_h": 0.01 * t}
    fig = plots.time_figure(t, sig, {"r": "A", "u": "A", "theta_h": "rad"}, transient_end=1.0,
                            period=1.0)
    assert len(fig.axes) == 3
    for ax, (name, x) in zip(fig.axes, sig.items(), strict=True):
        (trace,) = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == n]
        np.testing.assert_array_equal(trace.get_ydata(), x)
        np.testing.assert_array_equal(trace.get_xdata(), t)
        assert ax.get_ylabel().startswith(name)
    assert "rad" in fig.axes[2].get_ylabel()
    assert fig.axes[-1].get_xlabel() == "time [s]"


def test_correlation_figure_shows_the_matrix():
    C = np.array([[1.0, -0.9, 0.2], [-0.9, 1.0, 0.0], [0.2, 0.0, 1.0]])
    fig = plots.correlation_figure(["a", "b", "c"], C)
    ax = fig.axes[0]
    (im,) = ax.get_images()
    np.testing.assert_array_equal(im.get_array(), C)
    assert im.get_clim() == (-1.0, 1.0)
    texts = sorted(t.get_text() for t in ax.texts)
    assert texts == sorted(f"{v:.2f}" for v in C.ravel())
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b", "c"]


def test_library_leaves_no_pyplot_state():
    code = (
        "import sys, numpy as np\n"
        "from cubli_sysid import plots, report\n"
        "f = np.arange(1, 6) * 0.1\n"
        "plots.frf_figure(f, f + 1j, f**2, f**2 / 2)\n"
        "plots.correlation_figure(['a'], np.eye(1))\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
