"""The grey-box fit of the corner model to a MIMO FRF: an off-nominal truth with cross
couplings recovered within 3 std (FRFs synthesised from the model plus noise through the
MIMO estimator; slow: a simulated corner experiment), the refusals, the command."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from cubli_sysid.corner.fitparams import FIT_PARAMETERS3D, THETA_ENTRIES, as_dict3d
from cubli_sysid.corner.params import NOMINAL3D, params3d_from_mapping
from cubli_sysid.corner.plant import CORNER_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.estimator import fit_frf, params_from_fit
from cubli_sysid.frf.mimo import mimo_frf_from_spectra
from cubli_sysid.io.fit_json import read_fit_json
from cubli_sysid.io.frf_file import write_frf

FS, N = 50.0, 250


def truth():
    """Off nominal with cross couplings (the Monte Carlo's truth of
    benchmarks/mc_corner_fit.py): every inertia entry, c, a wheel and two dampings."""
    d = as_dict3d(NOMINAL3D)
    ch = {"Theta_11": 1.03, "Theta_22": 0.98, "Theta_33": 1.02, "Theta_12": 1.06,
          "Theta_13": 0.95, "Theta_23": 1.04, "c_1": 1.04, "c_2": 0.97, "c_3": 1.02,
          "Theta_w_2": 1.03, "C_w_1": 1.2, "C_w_3": 0.8}
    return CORNER_MODEL.with_values(NOMINAL3D, {k: d[k] * v for k, v in ch.items()})


def synthetic_frf(p, seed: int, R: int = 4, P: int = 8, noise: float = 0.05,
                  bins=np.arange(1, 26)):
    """The MIMO FRF estimate (period scatter, :func:`mimo_frf_from_spectra`) of an
    orthogonal 3-input experiment on the corner model ``p``: period spectra ``U = diag(a
    exp(j phi_r)) W`` (plus 1 % input noise) and ``Y = G U`` plus output noise correlated
    over the outputs, ``noise`` times each output's amplitude per period."""
    rng = np.random.default_rng(seed)
    f = bins * FS / N
    G = CORNER_MODEL.frf(p, f, FS)  # (8, 3, F)
    F = bins.size
    W = np.exp(2j * np.pi * np.outer(np.arange(3), np.arange(3)) / 3)
    phi = rng.uniform(0, 2 * np.pi, (R, 3, F))
    U = np.exp(1j * phi)[:, :, :, None] * np.moveaxis(W, 0, 0)[None, :, None, :]
    U = np.moveaxis(U, -1, 1)  # (R, E, nu, F): U[r, e, i] = exp(j phi_ri) W[i, e]
    Y = np.einsum("oif,reif->reof", G, U)
    amp = np.sqrt(np.mean(np.abs(G) ** 2, axis=(1, 2)))  # (8,)
    mix = np.eye(8) + 0.4 * rng.standard_normal((8, 8))

    def cn(*shape):
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)

    Z = np.zeros((R, 3, P, 11, F), dtype=complex)
    Z[:, :, :, :3] = U[:, :, None] + 0.01 * cn(R, 3, P, 3, F)
    ny = np.einsum("ab,repbf->repaf", mix, cn(R, 3, P, 8, F)) / np.sqrt(np.diag(mix @ mix.T))[
        :, None]
    Z[:, :, :, 3:] = Y[:, :, None] + noise * amp[:, None] * ny
    return mimo_frf_from_spectra(Z, FS, N, bins, ("u1", "u2", "u3"), CORNER_MODEL.outputs,
                                 reference=U)


@pytest.fixture(scope="module")
def fitted():
    frf = synthetic_frf(truth(), seed=3)
    return frf, fit_frf(frf, model="corner", n_starts=1)


def test_fit_recovers_an_off_nominal_truth_with_cross_couplings(fitted):
    frf, res = fitted
    t = truth()
    assert res.converged and res.free == CORNER_MODEL.default_free
    z = {n: (CORNER_MODEL.value(res.params, n) - CORNER_MODEL.value(t, n)) / res.std[n]
         for n in res.free}
    assert max(abs(v) for v in z.values()) < 3.0, z
    for n in ("Theta_12", "Theta_13", "Theta_23"):
        shift = CORNER_MODEL.value(res.params, n) - CORNER_MODEL.value(NOMINAL3D, n)
        assert abs(shift) > 3 * res.std[n], (n, shift, res.std[n])
    assert res.verdict == "consistent", (res.cost, res.expected_cost, res.cost_std)
    assert abs(res.cost - res.expected_cost) < 3 * res.cost_std


def test_fit_json_document(fitted, tmp_path):
    from cubli_sysid.io.fit_json import write_fit_json

    _, res = fitted
    path = write_fit_json(tmp_path / "fit3.json", res)
    doc = read_fit_json(path)
    assert doc["model_name"] == "corner"
    assert set(doc["parameters"]) == set(FIT_PARAMETERS3D)
    e = doc["parameters"]["Theta_12"]
    assert e["free"] and e["unit"] == "kg m^2" and e["std"] > 0
    assert doc["parameters"]["K_m_1"]["free"] is False
    assert len(doc["residuals"]["normalized_re"]) == 24
    assert len(doc["outputs"]) == 24 and doc["outputs"][0] == "beta/u1"
    q = params_from_fit(doc)
    for n in THETA_ENTRIES:
        assert CORNER_MODEL.value(q, n) == pytest.approx(doc["parameters"][n]["value"],
                                                         rel=1e-12)


def test_poorly_determined_parameters_are_named():
    # C_w from a band that starts at 1 Hz (the friction corner is at 0.014 Hz)
    frf = synthetic_frf(truth(), seed=5, bins=np.arange(5, 26))
    res = fit_frf(frf, model="corner", n_starts=1)
    assert any("poorly determined" in w and "C_w" in w for w in res.warnings), res.warnings


def test_refusals():
    frf = synthetic_frf(NOMINAL3D, seed=1, bins=np.arange(1, 11))
    with pytest.raises(CubliError, match="common factor"):
        fit_frf(frf, model="corner", free=list(FIT_PARAMETERS3D))
    with pytest.raises(CubliError, match="unknown or unfittable"):
        fit_frf(frf, model="corner", free=["Theta"])
    with pytest.raises(CubliError, match="none is a model output"):
        fit_frf(frf, model="edge")


def test_command_writes_the_fit_and_a_parameter_file_simulate_reads(fitted, tmp_path, cli):
    frf, res = fitted
    path = tmp_path / "frf3.h5"
    write_frf(path, frf)
    out, toml = tmp_path / "fit3.json", tmp_path / "corner-fitted.toml"
    r = cli("fit", str(path), "-o", str(out), "--params-out", str(toml), "--starts", "1")
    assert r.code == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["model_name"] == "corner"
    assert doc["parameters"]["Theta_12"]["value"] == pytest.approx(
        CORNER_MODEL.value(res.params, "Theta_12"), rel=1e-9)
    from cubli_sysid.io.params import read_params3d

    q = read_params3d(toml)
    p = params3d_from_mapping(tomllib.loads(toml.read_text()))
    for n in FIT_PARAMETERS3D:
        assert CORNER_MODEL.value(q, n) == pytest.approx(doc["parameters"][n]["value"],
                                                         rel=1e-12, abs=1e-15)
        assert CORNER_MODEL.value(p, n) == CORNER_MODEL.value(q, n)
    # bad input: one line, exit 2
    r = cli("fit", str(path), "-o", str(tmp_path / "k.json"), "--free",
            ",".join(FIT_PARAMETERS3D))
    assert r.code == 2 and "common factor" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = cli("fit", str(path), "-o", str(tmp_path / "e.json"), "--model", "edge")
    assert r.code == 2 and "none is a model output" in r.stderr


@pytest.mark.slow
def test_fit_of_a_simulated_corner_experiment(tmp_path):
    """simulate --mode corner (off-nominal truth, nominal LQR) -> estimate -> fit."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import mc_corner_fit as mc

    mc.generate(tmp_path, [0])
    res = mc.fit_run(tmp_path / "frf-0.h5", n_starts=1)
    t = mc.truth()
    for n, v in res["values"].items():
        assert abs(v - CORNER_MODEL.value(t, n)) < 3 * res["std"][n], n
    for n in ("Theta_12", "Theta_13", "Theta_23"):
        shift = res["values"][n] - CORNER_MODEL.value(NOMINAL3D, n)
        assert abs(shift) > 3 * res["std"][n]
    assert res["verdict"] == "consistent"


@pytest.mark.slow
def test_monte_carlo_of_the_corner_fit(tmp_path):
    """50 simulated corner experiments (benchmarks/mc_corner_fit.py, about 10 s each): honest
    std, no bias, cost at its expectation, no false alarms (issue 19's goals)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import mc_corner_fit as mc

    runs = list(range(50))
    mc.generate(tmp_path, runs)
    fits = [mc.fit_run(tmp_path / f"frf-{r}.h5", n_starts=1) for r in runs]
    st = mc.statistics(fits, mc.truth())
    for n, r in st["parameters"].items():
        # the std ratio of 50 runs scatters by about 0.1: 0.85-1.15 is the goal, a
        # real mistake (a factor sqrt(2) or a wrong dof correction) is far outside 0.75-1.3
        assert 0.75 < r["std_ratio"] < 1.3, (n, r)
        assert abs(r["bias_over_std"]) < 0.2 + 2 * r["bias_se"], (n, r)
    assert abs(st["cost_over_expected"] - 1) < 0.05
    assert st["false_alarms"] < 0.02 + 1e-12
