"""The notebook API: summary(), _repr_html_() and plot() of FRFData and FitResult."""

from __future__ import annotations

import ast
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from cubli_sysid.edge.model import frf_sampled
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.fit import fit_frf
from cubli_sysid.frf.data import FRFData

ROOT = Path(__file__).resolve().parents[1]
FS, N = 50.0, 500
LINES = np.arange(5, 250, 10)
F_HZ = LINES * FS / N


@pytest.fixture(scope="module")
def frf() -> FRFData:
    rng = np.random.default_rng(4)
    G = frf_sampled(NOMINAL.replace(C_w=0.3e-3), F_HZ, FS)[:, None, :]
    var = (0.02 * np.abs(G)) ** 2
    G = G + np.sqrt(var / 2) * (rng.standard_normal(G.shape) + 1j * rng.standard_normal(G.shape))
    vt = var * rng.uniform(0.5, 2.0, var.shape)
    F = F_HZ.size
    cov = np.zeros((F, 3, 3), complex)
    cov[:, np.arange(3), np.arange(3)] = var[:, 0, :].T
    return FRFData(fs=FS, samples_per_period=N, realizations=4, periods=7,
                   outputs=("theta_h", "omega_h", "omega_w"), lines=LINES, f=F_HZ, G=G,
                   var_total=vt, var_noise=var, cov_total=cov * 1.2, cov_noise=cov,
                   U_R=np.ones((1, 1, F), complex), Y_R=G.copy())


@pytest.fixture(scope="module")
def result(frf):
    return fit_frf(frf, n_starts=1, n_boot=200)


class _Tags(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.text = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)

    def handle_data(self, data):
        self.text.append(data)


def test_frf_summary_counts_and_medians(frf):
    s = frf.summary()
    text = str(s)
    assert "R, periods P: 4, 7" in text and f"{F_HZ.size}, 0.5 to 24.5 Hz" in text
    rows = {r[0]: r for r in s.rows}
    assert list(rows) == ["theta_h/u", "omega_h/u", "omega_w/u"]
    i = 1  # omega_h, computed here by hand
    snr = 10 * np.log10(np.abs(frf.G[i, 0]) ** 2 / frf.var_total[i, 0])
    assert rows["omega_h/u"][2] == f"{np.median(snr):.1f}"
    neg = int(np.sum(frf.var_total[i, 0] < frf.var_noise[i, 0]))
    assert rows["omega_h/u"][5] == f"{neg} of {F_HZ.size}"
    p = _Tags()
    p.feed(frf._repr_html_())
    assert p.tags.count("table") == 2 and "omega_w/u" in p.text


def test_fit_summary_is_the_parameter_table(result):
    s = result.summary()
    rows = {r[0]: r for r in s.rows}
    assert [r[0] for r in s.rows][:len(result.free)] == list(result.free)
    t95 = result.uncertainty.get("t95", 1.96)
    for name in result.free:
        v, sd = getattr(result.params, name), result.std[name]
        assert rows[name][1] == f"{v:.4g}" and rows[name][2] == f"{sd:.4g}"
        assert rows[name][4] == f"[{v - t95 * sd:.4g}, {v + t95 * sd:.4g}]"
    assert rows["K_m"][2] == "fixed"
    text = str(s)
    assert result.verdict in text and f"{result.cost:.1f}" in text
    assert "C_w" in result._repr_html_()


def test_plots_return_figures(frf, result):
    fig = frf.plot()
    assert isinstance(fig, Figure) and len(fig.axes) == 6  # 3 elements x (magnitude, phase)
    one = frf.plot("omega_h")
    assert isinstance(one, Figure) and len(one.axes) == 3  # paper Fig. 8
    line = one.axes[0].get_lines()[0]  # |G_hat| in dB, the data given
    np.testing.assert_allclose(line.get_ydata(), 20 * np.log10(np.abs(frf.G[1, 0])))
    fit_fig = result.plot()
    assert len(fit_fig.axes) == 2 * len(result.outputs)
    model_line = [ln for ln in fit_fig.axes[0].get_lines() if ln.get_label() == "fitted model"]
    np.testing.assert_allclose(model_line[0].get_ydata(),
                               20 * np.log10(np.abs(result.G_model[0])))
    assert len(result.plot("residuals").axes) == len(result.outputs)
    assert len(result.plot("correlation").axes) == 2  # heat map and colour bar
    from cubli_sysid.errors import CubliError

    with pytest.raises(CubliError, match="residuals"):
        result.plot("nonsense")


def test_maths_layer_does_not_load_matplotlib():
    """The .plot() methods import plots lazily: loading the maths leaves matplotlib out
    (the import-linter exception in pyproject.toml covers exactly these lazy imports)."""
    code = ("import sys, cubli_sysid.frf, cubli_sysid.fit, cubli_sysid.fit.statespace;"
            "print('matplotlib' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT.parent)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
    for rel in ("cubli_sysid/frf/data.py", "cubli_sysid/fit/result.py"):
        tree = ast.parse((ROOT / rel).read_text())
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        assert not any("plots" in ast.unparse(n) or "matplotlib" in ast.unparse(n)
                       for n in top), rel
