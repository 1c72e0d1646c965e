"""`estimate --transient` and `fit --cost` on the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cubli_sysid.edge.simulation import SimSettings, simulate_edge
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io.fit_json import read_fit_json
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.hdf5 import write_experiment


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    d = design_multisine(seed=4, realizations=3, periods=4)
    sim = simulate_edge(d, settings=SimSettings(coulomb=0.0), seed=4)
    path = tmp_path_factory.mktemp("sml") / "exp.h5"
    write_experiment(path, sim.experiment)
    return path, sim.experiment


def test_estimate_transient_lpm_by_default_and_skip(cli, experiment, tmp_path):
    path, exp = experiment
    r = cli("estimate", path, "-o", tmp_path / "lpm.h5")
    assert r.code == 0, r.stderr
    assert "transient removed (local polynomial method, 5 periods incl. 1 transient)" \
        in r.stdout
    lpm = read_frf(tmp_path / "lpm.h5")
    ref = estimate_frf(exp.design, exp.realizations)
    np.testing.assert_allclose(lpm.G, ref.G, rtol=1e-12)
    assert lpm.periods == 5 and lpm.quality["transient_removal"]["method"] == "lpm"
    r = cli("estimate", path, "-o", tmp_path / "skip.h5", "--transient", "skip", "--json")
    assert r.code == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["transient_removal"]["method"] == "skip"
    skip = read_frf(tmp_path / "skip.h5")
    ref = estimate_frf(exp.design, exp.realizations, transient="skip")
    np.testing.assert_allclose(skip.G, ref.G, rtol=1e-12)
    assert skip.periods == 4
    r = cli("estimate", path, "-o", tmp_path / "x.h5", "--transient", "window")
    assert r.code == 2 and "--transient: unknown method" in r.stderr


def test_fit_cost_sml_by_default_and_paper(cli, experiment, tmp_path):
    path, _ = experiment
    frf = tmp_path / "frf.h5"
    assert cli("estimate", path, "-o", frf).code == 0
    r = cli("fit", frf, "-o", tmp_path / "sml.json", "--starts", "1")
    assert r.code == 0, r.stderr
    assert "CRB" in r.stdout and "sample maximum likelihood" in r.stdout
    sml = read_fit_json(tmp_path / "sml.json")
    assert sml["cost_function"]["key"] == "sml" and sml["settings"]["cost"] == "auto"
    assert all(sml["parameters"][n]["crb"] > 0 for n in sml["settings"]["free"])
    r = cli("fit", frf, "-o", tmp_path / "paper.json", "--starts", "1", "--cost", "paper")
    assert r.code == 0, r.stderr
    paper = read_fit_json(tmp_path / "paper.json")
    assert paper["cost_function"]["key"] == "paper" and "V_ML" in r.stdout
    assert paper["cost"] != sml["cost"]
    r = cli("fit", frf, "-o", tmp_path / "bad.json", "--cost", "ls")
    assert r.code == 2 and "--cost: unknown cost" in r.stderr
