"""`cubli-sysid demo` end to end (fast setting), and its library entry point."""

from __future__ import annotations

import json

import numpy as np


def test_demo_runs_end_to_end_and_finds_the_truth(cli, tmp_path):
    out = tmp_path / "demo"
    r = cli("demo", "-o", out, "--fast", "--no-pdf", "--seed", "2")
    assert r.code == 0, r.stderr
    for name in ("design.h5", "experiment.h5", "experiment.mcap", "frf.h5", "fit.json",
                 "fitted.toml", "report.html"):
        assert (out / name).is_file(), name
    assert not (out / "report.pdf").exists()
    assert "same FRF" in r.stdout and "report" in r.stdout
    html = (out / "report.html").read_text()
    assert "Realizations found in the logs" in html and "experiment.mcap" in html
    assert html.count("UTC</td>") == 4  # each realization's start time in the log
    text = __import__("html").unescape(html)
    assert "95 % +-" in text  # intervals with the uncertainty's own dof
    for w in json.loads((out / "fit.json").read_text()).get("warnings", []):
        assert f"fit: {w}"[:60] in text  # the fit's warnings reach the report
    fit = json.loads((out / "fit.json").read_text())
    from cubli_sysid.io.hdf5 import read_experiment

    meta = read_experiment(out / "experiment.h5").metadata
    linear = meta["true_params_linear"]
    truth = meta["true_params"]
    # the linear truth differs from the physical one only by the friction's Bussgang gain
    assert linear["C_w"] == truth["C_w"] + meta["coulomb_equivalent_damping"]
    assert meta["coulomb_equivalent_damping"] > 0
    for name, p in fit["parameters"].items():
        if p["free"]:
            z = (p["value"] - linear[name]) / p["std"]
            assert abs(z) < 4, (name, p, linear[name])
        else:
            assert p["std"] is None
    assert fit["parameters"]["K_m"]["value"] == truth["K_m"]
    assert np.isfinite(fit["cost"])


def test_demo_refuses_to_replace_files_without_force(cli, tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "fit.json").write_text("{}")
    r = cli("demo", "-o", out, "--fast", "--no-pdf")
    assert r.code == 2 and "fit.json" in r.stderr and "--force" in r.stderr
    assert (out / "fit.json").read_text() == "{}"
    assert sorted(p.name for p in out.iterdir()) == ["fit.json"]
