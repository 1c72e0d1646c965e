"""`simulate --params FILE`: the file's Coulomb friction is the plant's, zero included."""

from __future__ import annotations

import pytest

from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import DEFAULT_COULOMB
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.io.hdf5 import read_experiment, write_design
from cubli_sysid.io.params import write_params


def test_params_file_friction_is_used_as_written(cli, tmp_path):
    d = write_design(tmp_path / "d.h5", design_multisine(
        fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=2))
    fitted = write_params(tmp_path / "fitted.toml", NOMINAL.replace(C_w=6e-4, C_c=0.0))
    rough = write_params(tmp_path / "rough.toml", NOMINAL.replace(C_c=2e-4))
    cases = [((), DEFAULT_COULOMB), (("--params", fitted), 0.0), (("--params", rough), 2e-4),
             (("--params", rough, "--coulomb", "1e-4"), 1e-4)]
    for i, (extra, want) in enumerate(cases):
        out = tmp_path / f"e{i}.h5"
        r = cli("simulate", d, "-o", out, *extra)
        assert r.code == 0, r.stderr
        assert read_experiment(out).metadata["true_params"]["C_c"] == want, extra


def test_params_file_without_friction_key_keeps_the_default(cli, tmp_path):
    d = write_design(tmp_path / "d.h5", design_multisine(
        fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=2))
    km = tmp_path / "km.toml"
    km.write_text("[parameters]\nK_m = 0.0251\n")
    r = cli("simulate", d, "-o", tmp_path / "e.h5", "--params", km)
    assert r.code == 0, r.stderr
    assert read_experiment(tmp_path / "e.h5").metadata["true_params"]["C_c"] == DEFAULT_COULOMB


def test_absurd_delay_is_refused_quickly(cli, tmp_path):
    d = write_design(tmp_path / "d.h5", design_multisine(
        fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=2))
    for delay in ("100", "1e9"):
        r = cli("simulate", d, "-o", tmp_path / "e.h5", "--delay", delay)
        assert r.code == 2 and "at most 100 samples" in r.stderr, r.stderr


def test_coulomb_equivalent_damping_is_the_bussgang_gain():
    """Against closed forms: for Gaussian speeds of std s the gain of C sign(w) is
    C sqrt(2/pi) / s; the smoothed C tanh(w/eps) gives E[C tanh(w/eps) w] / s^2, which
    Stein's lemma turns into C/eps E[sech^2(w/eps)], integrated here by quadrature."""
    import numpy as np
    from scipy import integrate

    from cubli_sysid.edge.simulation import coulomb_equivalent_damping

    rng = np.random.default_rng(0)
    s, C = 1.3, 6e-4
    w = rng.normal(0.0, s, 2_000_000)
    sharp = coulomb_equivalent_damping(w, C, 1e-6)
    assert sharp == pytest.approx(C * np.sqrt(2 / np.pi) / s, rel=3e-3)
    eps = 0.5
    pdf = lambda x: np.exp(-x * x / (2 * s * s)) / (s * np.sqrt(2 * np.pi))  # noqa: E731
    stein = C / eps * integrate.quad(lambda x: pdf(x) / np.cosh(x / eps) ** 2, -20, 20)[0]
    assert coulomb_equivalent_damping(w, C, eps) == pytest.approx(stein, rel=3e-3)
    assert coulomb_equivalent_damping(w, 0.0, eps) == 0.0
