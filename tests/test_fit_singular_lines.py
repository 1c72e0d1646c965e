"""A few lines whose noise covariance is singular are left out of the fit with a warning;
an FRF singular at most lines is refused as before."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.fit.weighting import singular_noise_lines
from cubli_sysid.io.frf_file import read_frf

DATA = Path(__file__).parent / "data"


def _singular_at(frf, lines):
    C = frf.cov_noise.copy()
    for k in lines:
        v = np.sqrt(np.real(np.diag(C[k])))
        C[k] = np.outer(v, v)  # rank one: every element's noise perfectly correlated
    return dataclasses.replace(frf, cov_noise=C)


def test_select_lines_cuts_every_per_line_array():
    frf = read_frf(DATA / "frf-v1-pole.h5")
    sub = frf.select_lines([0, 2, 5])
    np.testing.assert_array_equal(sub.f, frf.f[[0, 2, 5]])
    np.testing.assert_array_equal(sub.G, frf.G[:, :, [0, 2, 5]])
    np.testing.assert_array_equal(sub.cov_noise, frf.cov_noise[[0, 2, 5]])
    np.testing.assert_array_equal(sub.U_R, frf.U_R[:, :, [0, 2, 5]])
    assert sub.G_realizations.shape[-1] == 3 and sub.detection is frf.detection
    with pytest.raises(CubliError, match="no FRF line"):
        frf.select_lines([])


def test_a_singular_line_is_left_out_with_a_warning():
    frf = read_frf(DATA / "frf-v1-pole.h5")
    bad = _singular_at(frf, [0])
    assert singular_noise_lines(bad, [0, 1, 2]).tolist() == [0]
    assert singular_noise_lines(frf, [0, 1, 2]).size == 0
    res = fit_frf(bad, weight="noise", n_starts=1)
    ref = fit_frf(frf.select_lines(np.arange(1, frf.f.size)), weight="noise", n_starts=1)
    assert res.f.size == frf.f.size - 1
    assert any(f"{frf.f[0]:g} Hz left out" in w for w in res.warnings)
    for name in res.free:  # the fit of the other lines, exactly
        assert getattr(res.params, name) == pytest.approx(getattr(ref.params, name),
                                                          rel=1e-12)
    assert not any("left out" in w for w in ref.warnings)


def test_singular_at_most_lines_is_refused():
    frf = read_frf(DATA / "frf-v1-pole.h5")
    bad = _singular_at(frf, range(frf.f.size // 2 + 1))
    with pytest.raises(CubliError, match="singular at"):
        fit_frf(bad, weight="noise", n_starts=1)
