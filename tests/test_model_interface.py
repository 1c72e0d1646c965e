"""The model interface of the fit (cubli_sysid.models), as the edge model implements it."""

from __future__ import annotations

import json
import typing

import numpy as np
import pytest

from cubli_sysid import models
from cubli_sysid.edge import NOMINAL, PARAM_INFO, EdgeParams, frf_sampled
from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.io.fit_json import read_fit_json
from cubli_sysid.io.params import load_model_nominal, read_model_params, write_model_params

F_HZ = np.arange(1, 51) * 0.1


def test_edge_model_has_every_member_of_the_protocol():
    hints = typing.get_type_hints(models.PlantModel)
    members = set(hints) | {n for n, v in vars(models.PlantModel).items()
                            if callable(v) and not n.startswith("_")}
    missing = [m for m in members if not hasattr(EDGE_MODEL, m)]
    assert missing == []
    assert models.get_model("edge") is EDGE_MODEL
    with pytest.raises(CubliError, match="unknown model 'corner3'; known: edge"):
        models.get_model("corner3")


def test_model_chosen_from_the_frf_signals():
    assert models.model_for(("u",), ("theta_h", "omega_w")) is EDGE_MODEL
    assert models.model_for(("cmd",), ("omega_h",)) is EDGE_MODEL  # one input: any name
    with pytest.raises(CubliError, match="no model has inputs u1, u2"):
        models.model_for(("u1", "u2"), ("omega_h",))
    with pytest.raises(CubliError, match="known models: edge: u -> theta_h"):
        models.model_for(("u",), ("accel",))


def test_frf_shape_and_values_are_the_edge_models():
    G = EDGE_MODEL.frf(NOMINAL, F_HZ, 50.0)
    assert G.shape == (3, 1, F_HZ.size)
    np.testing.assert_array_equal(G[:, 0], frf_sampled(NOMINAL, F_HZ, 50.0))


@pytest.mark.parametrize("name", ["C_w", "Theta", "Theta_w", "l_h", "K_m", "tau"])
def test_sensitivity_equals_central_differences(name):
    p = NOMINAL.replace(tau=0.004)
    G, dG = EDGE_MODEL.frf_sensitivity(p, F_HZ, 50.0, [name])
    assert G.shape == (3, 1, F_HZ.size) and dG.shape == (1, 3, 1, F_HZ.size)
    h = 1e-6 * EDGE_MODEL.value(p, name)
    up = EDGE_MODEL.frf(EDGE_MODEL.with_values(p, {name: EDGE_MODEL.value(p, name) + h}),
                        F_HZ, 50.0)
    dn = EDGE_MODEL.frf(EDGE_MODEL.with_values(p, {name: EDGE_MODEL.value(p, name) - h}),
                        F_HZ, 50.0)
    num = (up - dn) / (2 * h)
    assert np.max(np.abs(dG[0] - num)) < 1e-6 * np.max(np.abs(num))


def test_vector_map_round_trip_and_domain():
    names = ("C_w", "Theta", "l_h")
    x = EDGE_MODEL.to_vector(NOMINAL, names)
    np.testing.assert_array_equal(x, [NOMINAL.C_w, NOMINAL.Theta, NOMINAL.l_h])
    p = EDGE_MODEL.from_vector(NOMINAL, names, 2 * x)
    assert (p.C_w, p.Theta, p.l_h) == (2 * NOMINAL.C_w, 2 * NOMINAL.Theta, 2 * NOMINAL.l_h)
    with pytest.raises(CubliError, match="Theta"):
        EDGE_MODEL.from_vector(NOMINAL, ("Theta",), [0.1e-3])  # below Theta_w
    assert EDGE_MODEL.coordinate("tau") == "linear" and EDGE_MODEL.coordinate("l_h") == "log"
    assert set(EDGE_MODEL.param_info) == set(PARAM_INFO)


def test_identifiability_through_the_interface_names_the_scale_invariance():
    ok = EDGE_MODEL.identifiability(NOMINAL, EDGE_MODEL.default_free, F_HZ, 50.0, [0, 1, 2])
    assert ok.identifiable
    bad = EDGE_MODEL.identifiability(NOMINAL, ("K_m", "C_w", "Theta", "Theta_w", "l_h"),
                                     F_HZ, 50.0, [0, 1, 2])
    assert not bad.identifiable and "common factor" in bad.message


def test_parameter_files_through_the_interface(tmp_path):
    p = NOMINAL.replace(C_w=1e-4)
    path = write_model_params(EDGE_MODEL, tmp_path / "p.toml", p, description="x")
    assert read_model_params(EDGE_MODEL, path) == p
    assert load_model_nominal(EDGE_MODEL) == NOMINAL
    with pytest.raises(CubliError, match="exists"):
        write_model_params(EDGE_MODEL, path, p)
    assert EDGE_MODEL.from_values({"l_h": 0.08}) == EdgeParams(l_h=0.08)


def test_fit_json_names_its_model_and_unknown_models_are_refused(tmp_path):
    from cubli_sysid.fit.estimator import fit_frf, params_from_fit
    from cubli_sysid.frf.data import FRFData
    from cubli_sysid.io.fit_json import write_fit_json

    G = EDGE_MODEL.frf(NOMINAL, F_HZ, 50.0)
    sd = 0.01 * np.abs(G[:, 0])
    C = np.einsum("if,jf->fij", sd, sd).astype(complex) * np.eye(3)[None]
    var = np.real(np.einsum("fii->if", C))[:, None]
    frf = FRFData(fs=50.0, samples_per_period=500, realizations=4, periods=7,
                  outputs=EDGE_MODEL.outputs, lines=np.arange(1, 51), f=F_HZ, G=G,
                  var_total=var, var_noise=var, cov_total=C, cov_noise=C,
                  U_R=np.ones((1, 1, 50), complex), Y_R=G)
    res = fit_frf(frf, model="edge", n_starts=1)
    assert res.model is EDGE_MODEL
    path = write_fit_json(tmp_path / "f.json", res)
    doc = read_fit_json(path)
    assert doc["model_name"] == "edge" and params_from_fit(doc) == res.params
    doc["model_name"] = "pendulum"
    (tmp_path / "g.json").write_text(json.dumps(doc))
    with pytest.raises(CubliError, match="unknown model_name 'pendulum'; known: edge"):
        read_fit_json(tmp_path / "g.json")
