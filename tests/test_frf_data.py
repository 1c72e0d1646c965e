"""The FRF data model: ny outputs x nu inputs, vec(G) order, schema 2, version-1 files."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.frf_file import FRF_SCHEMA_VERSION, read_frf, write_frf
from cubli_sysid.workflows.fit import run_fit

DATA = Path(__file__).parent / "data"


def _mimo(ny: int = 2, nu: int = 3, F: int = 4, R: int = 3, seed: int = 5) -> FRFData:
    rng = np.random.default_rng(seed)

    def c(*shape):
        return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)

    n = ny * nu
    return FRFData(
        fs=100.0, samples_per_period=200, realizations=R, periods=4,
        outputs=tuple(f"y{i}" for i in range(ny)), lines=np.arange(3, 3 + F),
        f=np.arange(3, 3 + F) * 0.5, G=c(ny, nu, F), var_total=rng.random((ny, nu, F)),
        var_noise=rng.random((ny, nu, F)), cov_total=c(F, n, n), cov_noise=c(F, n, n),
        U_R=c(nu, nu, F), Y_R=c(ny, nu, F), G_realizations=c(R, ny, nu, F),
        inputs=tuple(f"u{j}" for j in range(nu)), quality={"note": "mimo"},
        spectra_cov_noise=c(F, nu, nu + ny, nu + ny),
        spectra_cov_total=c(F, nu, nu + ny, nu + ny),
    )


def test_vec_is_column_major_element_i_j_at_i_plus_ny_j():
    frf = _mimo()
    V = frf.vec("G")
    assert V.shape == (frf.ny * frf.nu, frf.f.size)
    for i in range(frf.ny):
        for j in range(frf.nu):  # loop-by-loop against the reshape
            k = frf.vec_index(i, j)
            assert k == i + frf.ny * j
            np.testing.assert_array_equal(V[k], frf.G[i, j])
            np.testing.assert_array_equal(frf.vec("G_realizations")[:, k],
                                          frf.G_realizations[:, i, j])
            assert frf.vec_labels[k] == f"y{i}/u{j}"
    # numpy's Fortran-order vec of each line's matrix is the same thing
    for k in range(frf.f.size):
        np.testing.assert_array_equal(V[:, k], frf.G[:, :, k].reshape(-1, order="F"))


def test_shapes_are_checked_with_a_clear_message():
    frf = _mimo()
    with pytest.raises(CubliError, match=r"G: shape \(2, 4\), expected \(2, 3, 4\)"):
        FRFData(**{**frf.__dict__, "G": frf.G[:, 0]})
    with pytest.raises(CubliError, match="cov_total"):
        FRFData(**{**frf.__dict__, "cov_total": frf.cov_total[:, :3, :3]})
    with pytest.raises(CubliError, match="3 inputs"):
        frf.input  # noqa: B018
    assert frf.input_index("u2") == 2
    with pytest.raises(CubliError, match="it has u0, u1, u2"):
        frf.input_index("u")


def test_mimo_round_trip_schema_2(tmp_path):
    frf = _mimo()
    p = write_frf(tmp_path / "m.h5", frf)
    with h5py.File(p) as fh:
        assert int(fh.attrs["schema_version"]) == FRF_SCHEMA_VERSION == 2
        assert [s.decode() if isinstance(s, bytes) else s for s in fh["frf"].attrs["inputs"]] \
            == ["u0", "u1", "u2"]
        assert fh["frf/cov_noise"].shape == (4, 6, 6)
    back = read_frf(p)
    assert back.inputs == frf.inputs and back.outputs == frf.outputs
    for name in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R",
                 "G_realizations", "spectra_cov_noise", "spectra_cov_total"):
        np.testing.assert_array_equal(getattr(back, name), getattr(frf, name))
    assert back.quality == {"note": "mimo"}


def test_wrong_shape_in_a_file_is_refused(tmp_path):
    p = write_frf(tmp_path / "m.h5", _mimo())
    with h5py.File(p, "r+") as fh:
        x = fh["frf/var_noise"][()]
        del fh["frf/var_noise"]
        fh["frf/var_noise"] = x[:, :2]
    with pytest.raises(CubliError, match="var_noise"):
        read_frf(p)
    with h5py.File(p, "r+") as fh:
        fh.attrs["schema_version"] = 7
    with pytest.raises(CubliError, match="schema_version 7"):
        read_frf(p)


def test_version_1_file_reads_in_version_2_shapes():
    """A file written by release 0.1.0 (schema 1: no input axis) reads as nu = 1."""
    with h5py.File(DATA / "frf-v1-pole.h5") as fh:
        assert int(fh.attrs["schema_version"]) == 1
        G1 = fh["frf/G"][()]
        C1 = fh["frf/cov_total"][()]
        U1 = fh["frf/U_R"][()]
    frf = read_frf(DATA / "frf-v1-pole.h5")
    assert frf.inputs == ("u",) and frf.nu == 1 and frf.ny == 3
    np.testing.assert_array_equal(frf.G[:, 0], G1)
    np.testing.assert_array_equal(frf.cov_total, C1)
    np.testing.assert_array_equal(frf.U_R[0, 0], U1)
    assert frf.spectra_cov_noise is None and frf.detection is not None


def test_version_1_file_fits_as_before(tmp_path):
    """The fit of the version-1 fixture equals the one release 0.1.0 wrote (1e-12)."""
    old = json.loads((DATA / "fit-v1-pole.json").read_text())
    res = fit_frf(read_frf(DATA / "frf-v1-pole.h5"))
    assert res.free == tuple(old["settings"]["free"])
    for name in res.free:
        assert getattr(res.params, name) == pytest.approx(old["parameters"][name]["value"],
                                                          rel=1e-12, abs=0)
        assert res.std[name] == pytest.approx(old["parameters"][name]["std"], rel=1e-9)
    assert res.cost == pytest.approx(old["cost"], rel=1e-12)
    out = run_fit(DATA / "frf-v1-pole.h5", tmp_path / "fit.json")
    doc = json.loads((tmp_path / "fit.json").read_text())
    assert doc["model_name"] == "edge" and out.verdict == old["verdict"]
