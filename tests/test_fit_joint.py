"""The joint fit of the three edge FRFs (and a corner FRF) to the 3D parameters.

The edge experiments are simulated with the project's nonlinear closed-loop edge simulator
on the edge model of an off-nominal 3D plant (``edge_params(true3d, k)``, LQR from the
nominal 3D parameters' edge model) and estimated with the project's estimator. The checks
are against things the joint fit was not derived from: finite differences of
``edge_params``, the three single-edge fits of the same FRFs (the edges-only joint problem
is an exact reparameterisation of three independent edge fits), the closed form
``c_k^2 = sum_j |c_perp,j|^2 / 2 - |c_perp,k|^2`` with its delta-method std, and the truth.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cubli_sysid.corner.fitparams import value3d, values3d, with_values3d
from cubli_sysid.corner.model import edge_params
from cubli_sysid.corner.params import NOMINAL3D
from cubli_sysid.edge.simulation import SimSettings, simulate_edge_batch
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.fit.joint import (
    EDGE_NAMES,
    corner_term,
    edge_jacobian,
    edge_term,
    fit_joint,
)
from cubli_sysid.frf.data import FRFData
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.models import MODELS

#: Off-nominal true plant with cross couplings (the edge controllers are nominal).
TRUE = with_values3d(NOMINAL3D, {
    "Theta_11": 0.0250, "Theta_22": 0.0238, "Theta_33": 0.0247, "Theta_12": -0.0098,
    "Theta_13": -0.0088, "Theta_23": -0.0096, "c_1": 0.1176, "c_2": 0.1097, "c_3": 0.1154,
    "Theta_w_1": 0.55e-3, "Theta_w_2": 0.59e-3, "C_w_1": 0.06e-3, "C_w_3": 0.04e-3,
})
EDGE_FREE = ("Theta_11", "Theta_22", "Theta_33", "c_1", "c_2", "c_3", "Theta_w_1",
             "Theta_w_2", "Theta_w_3", "C_w_1", "C_w_2", "C_w_3")


def simulate_edges(true=TRUE, seed: int = 10) -> list[FRFData]:
    """One experiment on each edge (default design: 0.1-5 Hz, R = 4, P = 7; no Coulomb
    friction), estimated with the defaults of estimate_frf."""
    design = design_multisine(seed=1)
    out = []
    for k in range(3):
        sim = simulate_edge_batch(design, [seed + k], edge_params(true, k),
                                  controller_params=edge_params(NOMINAL3D, k),
                                  settings=SimSettings(coulomb=0.0))[0]
        out.append(estimate_frf(design, sim.experiment.realizations))
    return out


@pytest.fixture(scope="module")
def edges():
    return simulate_edges()


@pytest.fixture(scope="module")
def joint(edges):
    return fit_joint([edge_term(f, k + 1) for k, f in enumerate(edges)], start=NOMINAL3D,
                     n_starts=1)


# --------------------------------------------------------------------------- the map


def test_edge_map_is_exact_and_its_jacobian_matches_finite_differences():
    names = ("Theta_11", "Theta_22", "Theta_12", "c_1", "c_2", "c_3", "Theta_w_2", "C_w_2",
             "K_m_2")
    for edge in (1, 2, 3):
        ep = edge_params(TRUE, edge - 1)
        c = np.asarray(TRUE.c)
        # the gravity moment is g0 |c_perp| with |c_perp|^2 = |c|^2 - c_k^2
        assert ep.mgl == pytest.approx(TRUE.g0 * math.sqrt(c @ c - c[edge - 1] ** 2),
                                       rel=1e-12)
        J = edge_jacobian(TRUE, edge, names)
        for j, n in enumerate(names):
            h = 1e-6 * abs(value3d(TRUE, n))
            lo = edge_params(with_values3d(TRUE, {n: value3d(TRUE, n) - h}), edge - 1)
            hi = edge_params(with_values3d(TRUE, {n: value3d(TRUE, n) + h}), edge - 1)
            fd = [(getattr(hi, m) - getattr(lo, m)) / (2 * h) for m in EDGE_NAMES]
            np.testing.assert_allclose(J[:, j], fd, rtol=1e-6, atol=1e-9, err_msg=(edge, n))


def test_information_is_the_inverse_of_the_frfs_cramer_rao_bound(edges):
    from cubli_sysid.fit.crb import crb_from_frf, information_from_frf

    frf = edges[0]
    _, dG = MODELS["edge"].frf_sensitivity(edge_params(TRUE, 0), frf.f, frf.fs, EDGE_NAMES[1:])
    J = np.moveaxis(dG[:, :, 0, :], (0, 1, 2), (2, 1, 0))  # (F, m, n)
    S, N = frf.cov_total, frf.cov_noise
    info = information_from_frf(J, S, N, frf.realizations - 1)
    np.testing.assert_allclose(info @ crb_from_frf(J, S, N, frf.realizations - 1), np.eye(4),
                               atol=1e-8)


# --------------------------------------------------------------------------- edges alone


def test_edges_recover_the_truth_within_3_std(joint):
    assert joint.free == EDGE_FREE
    assert joint.converged
    for n in joint.free:
        z = (value3d(joint.params, n) - value3d(TRUE, n)) / joint.std[n]
        assert abs(z) < 3, (n, z)
    # what the edges cannot see is held, and said so
    for n in ("Theta_12", "Theta_13", "Theta_23"):
        assert value3d(joint.params, n) == pytest.approx(value3d(NOMINAL3D, n), rel=1e-12)
    assert any("off-diagonal" in t for t in joint.notes)
    assert joint.verdict == "consistent"
    # a correct model: the summed cost within 3 std of its expectation
    assert abs(joint.cost_z) < 3


def test_edges_alone_are_three_independent_edge_fits(edges, joint):
    """With three edges and 12 parameters the joint problem is the three edge fits
    reparameterised (each edge's mgl <-> c through |c_perp,k|): the same optimum, the
    same std of Theta_kk, Theta_w_k, C_w_k, and c from the closed form. The predicted std
    of the edges (``predicted["edges"]``: sandwich and Cramer-Rao bound from the summed
    information of the three edge terms) are the single-edge fits' std and bound, mapped
    the same way."""
    pred = joint.predicted["edges"]
    s2, var_n, crb_n = [], [], []
    for k, frf in enumerate(edges):
        single = fit_frf(frf, start=edge_params(NOMINAL3D, k), n_starts=1)
        i = k + 1
        for n3, ne in ((f"Theta_{i}{i}", "Theta"), (f"Theta_w_{i}", "Theta_w"),
                       (f"C_w_{i}", "C_w")):
            v3, ve = value3d(joint.params, n3), getattr(single.params, ne)
            assert abs(v3 - ve) < 0.01 * single.std[ne], (n3, v3, ve)
            assert joint.std[n3] == pytest.approx(single.std[ne], rel=2e-3), n3
            assert pred["sandwich"][n3] == pytest.approx(single.std[ne], rel=1e-6), n3
            assert pred["crb"][n3] == pytest.approx(single.crb_std[ne], rel=1e-6), n3
        p = single.params
        n_perp = p.m_h * p.l_h + p.m_w * p.l_w  # |c_perp,k| of this edge's fit
        s2.append(n_perp**2)
        var_n.append((p.m_h * single.std["l_h"]) ** 2)
        crb_n.append((p.m_h * single.crb_std["l_h"]) ** 2)
    s2 = np.array(s2)
    c_closed = np.sqrt(s2.sum() / 2 - s2)
    np.testing.assert_allclose(values3d(joint.params, ("c_1", "c_2", "c_3")), c_closed,
                               rtol=1e-5)
    # delta method: dc_k / d|c_perp,j| = |c_perp,j| (1 - 2 delta_jk) / (2 c_k)
    n = np.sqrt(s2)
    for k in range(3):
        d = n * (1 - 2 * (np.arange(3) == k)) / (2 * c_closed[k])
        assert joint.std[f"c_{k + 1}"] == pytest.approx(math.sqrt(d**2 @ var_n), rel=2e-3)
        assert pred["sandwich"][f"c_{k + 1}"] == pytest.approx(math.sqrt(d**2 @ var_n),
                                                              rel=1e-6)
        assert pred["crb"][f"c_{k + 1}"] == pytest.approx(math.sqrt(d**2 @ crb_n), rel=1e-6)


def test_predicted_std_of_the_edges_covers_the_fit(joint):
    """(The predicted std themselves are checked against the single-edge fits in
    test_edges_alone_are_three_independent_edge_fits.)"""
    pred = joint.predicted["edges"]
    assert joint.predicted["corner"] is None
    assert set(pred["sandwich"]) == set(pred["crb"]) == set(joint.free)
    for n in joint.free:
        # the estimate reaches its bound closely on this simulator (no friction)
        assert 0.8 < joint.std[n] / joint.crb_std[n] < 1.25, n
    text = joint.summary().as_text()
    assert "Joint fit of edge 1, edge 2, edge 3" in text and "Theta_11" in text


# --------------------------------------------------------------------------- refusals


def test_free_sets_the_edges_cannot_determine_are_refused(edges):
    three = [edge_term(f, k + 1) for k, f in enumerate(edges)]
    with pytest.raises(CubliError, match="off-diagonal.*corner FRF"):
        fit_joint(three, start=NOMINAL3D, free=EDGE_FREE + ("Theta_12",))
    two = three[:2]
    with pytest.raises(CubliError, match="c needs all three edges"):
        fit_joint(two, start=NOMINAL3D)
    # with c_3 held, two edges determine c_1 and c_2
    free2 = ("Theta_11", "Theta_22", "c_1", "c_2", "Theta_w_1", "Theta_w_2", "C_w_1", "C_w_2")
    with pytest.raises(CubliError, match="K_m"):
        fit_joint(two, start=NOMINAL3D, free=free2 + ("K_m_1",), fixed={"c_3": 0.1154})
    with pytest.raises(CubliError, match="twice"):
        fit_joint([three[0], edge_term(edges[1], 1)], start=NOMINAL3D)
    with pytest.raises(CubliError, match="edge must be 1, 2 or 3"):
        edge_term(edges[0], 4)
    with pytest.raises(CubliError, match="unknown corner parameter"):
        fit_joint(three, start=NOMINAL3D, free=("Theta",))
    with pytest.raises(CubliError, match="total-variance"):
        fit_joint([edge_term(f, k + 1, outputs=["omega_h"]) for k, f in enumerate(edges)],
                  start=NOMINAL3D)


# --------------------------------------------------------------------------- with a corner


def synthetic_corner_frf(true=TRUE, rel_sd: float = 0.01, seed: int = 5,
                         n_lines: int = 8) -> FRFData:
    """A corner FRF: the corner model of ``true`` plus circular Gaussian errors of known
    covariance (1 % of |G| per element, independent), R = 4 realizations of P = 8."""
    model = MODELS["corner"]
    lines = np.unique(np.round(np.geomspace(1, 50, n_lines)).astype(int))
    f = lines * 0.1
    G0 = model.frf(true, f, 50.0)
    ny, nu, F = G0.shape
    sd = rel_sd * np.abs(G0) + 1e-12
    rng = np.random.default_rng(seed)
    G = G0 + sd * (rng.standard_normal(G0.shape) + 1j * rng.standard_normal(G0.shape)) / 2**0.5
    var = sd**2
    vv = np.swapaxes(var, 0, 1).reshape(ny * nu, F)  # vec order
    C = np.einsum("if,ij->fij", vv, np.eye(ny * nu)).astype(complex)
    U = np.broadcast_to(np.eye(nu)[:, :, None], (nu, nu, F)).astype(complex)
    return FRFData(fs=50.0, samples_per_period=500, realizations=4, periods=8,
                   outputs=model.outputs, inputs=model.inputs, lines=lines, f=f, G=G,
                   var_total=var, var_noise=var, cov_total=C, cov_noise=C, U_R=U, Y_R=G)


def test_a_corner_frf_resolves_the_cross_couplings(edges, joint):
    corner = synthetic_corner_frf()
    terms = [edge_term(f, k + 1) for k, f in enumerate(edges)] + [corner_term(corner)]
    res = fit_joint(terms, start=NOMINAL3D, n_starts=1)
    assert "Theta_12" in res.free and len(res.free) == 15
    for n in res.free:
        z = (value3d(res.params, n) - value3d(TRUE, n)) / res.std[n]
        assert abs(z) < 3, (n, z)
    for n in ("Theta_12", "Theta_13", "Theta_23"):  # shifts from nominal resolved
        assert abs(value3d(res.params, n) - value3d(NOMINAL3D, n)) > 3 * res.std[n], n
    # the corner adds information: every std at most that of the edges alone
    pred = res.predicted
    for n in EDGE_FREE:
        assert pred["all"]["crb"][n] <= pred["edges"]["crb"][n] * (1 + 1e-9), n
        # the edges' share of the information is the edges-only fit's, to first order
        assert pred["edges"]["crb"][n] == pytest.approx(joint.crb_std[n], rel=0.05), n
    assert set(pred["corner"]["crb"]) == set(res.free)
    doc = res.to_json_dict()
    assert doc["model_name"] == "corner" and doc["outputs"][0] == "beta/u1"
    assert [t["label"] for t in doc["joint"]["terms"]] == ["edge 1", "edge 2", "edge 3",
                                                           "corner"]
    json.dumps(doc, allow_nan=False)


# --------------------------------------------------------------------------- command line


def test_command_line_round_trip_and_errors(edges, tmp_path, cli):
    from cubli_sysid.fit.estimator import params_from_fit
    from cubli_sysid.io.fit_json import read_fit_json
    from cubli_sysid.io.frf_file import write_frf
    from cubli_sysid.io.params import read_params3d

    paths = []
    for k, frf in enumerate(edges):
        paths.append(tmp_path / f"edge{k + 1}.h5")
        write_frf(paths[-1], frf)
    out, toml = tmp_path / "fit3.json", tmp_path / "fitted.toml"
    r = cli("fit-joint", *paths, "--edges", "1,2,3", "-o", out, "--params-out", toml,
            "--starts", "1")
    assert r.code == 0, r.stderr
    assert "Theta_11" in r.stdout and "edge 3" in r.stdout and "off-diagonal" in r.stdout
    doc = read_fit_json(out)
    assert doc["model_name"] == "corner"
    assert doc["parameters"]["Theta_12"]["free"] is False
    p = params_from_fit(doc)
    fitted = read_params3d(toml)
    for n in EDGE_FREE:
        assert value3d(p, n) == pytest.approx(doc["parameters"][n]["value"], rel=1e-12)
        assert value3d(fitted, n) == pytest.approx(doc["parameters"][n]["value"], rel=1e-9)
    # errors are one line, exit 2; no overwriting without --force
    for args, words in (
        ((*paths, "-o", out, "--force"), "--edges"),
        ((*paths, "--edges", "1,2", "-o", out, "--force"), "2 edge(s) for 3"),
        ((*paths, "--edges", "1,2,5", "-o", out, "--force"), "edge 5"),
        ((*paths[:2], "--edges", "1,2", "-o", tmp_path / "two.json"), "all three edges"),
        ((*paths, "--edges", "1,2,3", "-o", out), "exists"),
    ):
        r = cli("fit-joint", *args)
        assert r.code == 2, (args, r.stdout, r.stderr)
        assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "two.json").exists()


# --------------------------------------------------------------------------- Monte Carlo


@pytest.mark.slow
def test_monte_carlo_std_of_the_edges_alone(tmp_path):
    """100 simulated three-edge experiments (benchmarks/mc_joint_fit.py, run as a script:
    one BLAS thread, ~1 min): the scatter of every joint estimate within 25 % of its
    reported std (about 3.5 sampling std of a std ratio from 100 runs) and at most 35 %
    above its Cramer-Rao bound (the same band plus the fit's loss against the bound, up to
    10 %), bias below 0.4 std. (The bound in the kappa form of crb_from_frf overstates the
    C_w std by 20-30 % at the corner simulator's low wheel noise, in the single-edge fit
    alike, so only its upper side is checked.)"""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "mc_joint_fit.py"
    out = tmp_path / "mc.json"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, str(script), "--runs", "100", "--seed", "70000",
                    "--json", str(out)], check=True, env=env, capture_output=True)
    stats = json.loads(out.read_text())["edges"]
    assert stats["runs"] == 100 and stats["converged"] == 1.0
    assert abs(stats["cost_over_expected"] - 1) < 0.05
    for n, s in stats["parameters"].items():
        assert abs(s["std_ratio"] - 1) < 0.25, (n, s)
        assert s["crb_ratio"] < 1.35, (n, s)
        assert abs(s["bias_over_std"]) < 0.4, (n, s)


def test_a_singular_line_of_the_corner_frf_is_left_out_as_in_fit(edges):
    """As `fit`: a line where the corner FRF's noise covariance is singular is left out
    with a warning naming it, and the fit equals the one without that line."""
    import dataclasses

    corner = synthetic_corner_frf()
    C = corner.cov_noise.copy()
    v = np.sqrt(np.real(np.diag(C[0])))
    C[0] = np.outer(v, v)  # rank one at the lowest line
    bad = dataclasses.replace(corner, cov_noise=C)
    et = [edge_term(f, k + 1) for k, f in enumerate(edges)]
    res = fit_joint(et + [corner_term(bad)], start=NOMINAL3D, n_starts=1)
    ref = fit_joint(et + [corner_term(corner.select_lines(np.arange(1, corner.f.size)))],
                    start=NOMINAL3D, n_starts=1)
    assert any(w.startswith("corner: line(s) at") and f"{corner.f[0]:g} Hz left out" in w
               for w in res.warnings), res.warnings
    for n in res.free:
        assert value3d(res.params, n) == pytest.approx(value3d(ref.params, n), rel=1e-10), n
