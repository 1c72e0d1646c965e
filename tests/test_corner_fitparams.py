"""The corner fit parameters and their map into the physical parameters."""

import numpy as np
import pytest

from cubli_sysid.corner.fitparams import (
    FIT_PARAM3D_INFO,
    FIT_PARAMETERS3D,
    as_dict3d,
    value3d,
    with_values3d,
)
from cubli_sysid.corner.model import linearize3d
from cubli_sysid.corner.params import NOMINAL3D
from cubli_sysid.errors import CubliError


def test_names_and_units():
    assert len(FIT_PARAMETERS3D) == 18 and set(FIT_PARAM3D_INFO) == set(FIT_PARAMETERS3D)
    assert FIT_PARAMETERS3D[:6] == ("Theta_11", "Theta_22", "Theta_33",
                                    "Theta_12", "Theta_13", "Theta_23")


def test_values_round_trip_and_others_kept():
    d = as_dict3d(NOMINAL3D)
    # independent: eq. (16) sum by hand for one entry and c
    p = NOMINAL3D
    c = p.m_h * p.r_h + sum(p.m_w[i] * p.r_w[i] for i in range(3))
    assert d["c_2"] == pytest.approx(c[1], rel=1e-14)
    rh = p.r_h
    t11 = p.Theta_h[0, 0] + p.m_h * (rh[1] ** 2 + rh[2] ** 2)
    for i in range(3):
        r = p.r_w[i]
        t11 += (p.Theta_w[i] if i == 0 else p.Theta_w_t[i]) + p.m_w[i] * (r[1] ** 2 + r[2] ** 2)
    assert d["Theta_11"] == pytest.approx(t11, rel=1e-14)
    new = {"Theta_12": d["Theta_12"] * 0.97, "Theta_11": d["Theta_11"] * 1.1,
           "c_1": d["c_1"] * 1.05, "Theta_w_2": 6.0e-4, "C_w_3": 7e-5, "K_m_1": 0.03}
    q = with_values3d(NOMINAL3D, new)
    got = as_dict3d(q)
    for k, v in d.items():
        assert got[k] == pytest.approx(new.get(k, v), rel=1e-12, abs=1e-18), k
    assert q.Theta[1, 0] == q.Theta[0, 1]
    assert np.array_equal(q.m_w, p.m_w) and np.array_equal(q.r_w, p.r_w)


def test_linearisation_depends_only_on_fit_parameters():
    # two bodies with different masses/positions but the same fit parameters: same A, B
    p = NOMINAL3D
    other = p.replace(m_h=0.9, r_w=np.asarray(p.r_w) * 0.95, Theta_w_t=[2e-4, 3e-4, 4e-4])
    q = with_values3d(other, as_dict3d(p))
    a, b = linearize3d(p), linearize3d(q)
    np.testing.assert_allclose(b.A, a.A, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b.B, a.B, rtol=1e-10, atol=1e-12)


def test_errors():
    with pytest.raises(CubliError, match="unknown corner parameter 'Theta_14'"):
        value3d(NOMINAL3D, "Theta_14")
    with pytest.raises(CubliError, match="no physical body"):
        with_values3d(NOMINAL3D, {"Theta_12": 0.05})
    with pytest.raises(CubliError, match="finite"):
        with_values3d(NOMINAL3D, {"c_1": float("nan")})
