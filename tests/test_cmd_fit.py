"""`cubli-sysid fit` on the command line: outputs, table, refusals, exit codes."""

from __future__ import annotations

import json

import pytest
from test_fit import TRUE, simulated_frf

from cubli_sysid import edge as models
from cubli_sysid.io.fit_json import read_fit_json
from cubli_sysid.io.frf_file import write_frf
from cubli_sysid.io.params import read_params


@pytest.fixture(scope="module")
def frf_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("fit") / "frf.h5"
    write_frf(path, simulated_frf(seed=1))
    return path


def test_fit_writes_json_params_and_table(cli, frf_file, tmp_path):
    out, toml = tmp_path / "fit.json", tmp_path / "fitted.toml"
    r = cli("fit", frf_file, "-o", out, "--params-out", toml, "--starts", "2")
    assert r.code == 0, r.stderr
    doc = read_fit_json(out)
    assert doc["converged"] and doc["verdict"] == "consistent"
    assert doc["frf_file"] == "frf.h5" and len(doc["frf_sha256"]) == 64
    assert doc["settings"]["free"] == ["C_w", "Theta", "Theta_w", "l_h"]
    fitted = read_params(toml)
    for name in ("C_w", "Theta", "Theta_w", "l_h"):
        assert getattr(fitted, name) == doc["parameters"][name]["value"]
        e = doc["parameters"][name]
        assert abs(e["value"] - getattr(TRUE, name)) < 3 * e["std"], name
    assert fitted.K_m == models.NOMINAL.K_m
    for word in ("parameter", "rel. std", "nominal", "change", "Theta_w", "fixed",
                 "consistent", "expected"):
        assert word in r.stdout, word


def test_g2_only_and_fix(cli, frf_file, tmp_path):
    out = tmp_path / "g2.json"
    r = cli("fit", frf_file, "-o", out, "--outputs", "omega_h",
            "--fix", f"Theta_w={TRUE.Theta_w}", "--starts", "1")
    assert r.code == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["outputs"] == ["omega_h"] and "total variance" in doc["weight"]
    assert doc["parameters"]["Theta_w"]["free"] is False
    assert doc["parameters"]["Theta_w"]["value"] == TRUE.Theta_w
    assert len(doc["residuals"]["normalized_re"]) == 1


def test_existing_output_refused_without_force(cli, frf_file, tmp_path):
    out = tmp_path / "fit.json"
    out.write_text("keep")
    r = cli("fit", frf_file, "-o", out, "--starts", "1")
    assert r.code == 2 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert out.read_text() == "keep"
    r = cli("fit", frf_file, "-o", out, "--starts", "1", "--force")
    assert r.code == 0, r.stderr
    assert json.loads(out.read_text())["schema"] == "cubli-sysid/fit"


def test_input_not_overwritten(cli, frf_file):
    before = frf_file.read_bytes()
    r = cli("fit", frf_file, "-o", frf_file, "--force")
    assert r.code == 2 and frf_file.read_bytes() == before


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--free", "K_m,C_w,Theta,Theta_w,l_h"], "common factor"),
        (["--free", "C_w,inertia"], "fittable: K_m"),
        (["--fix", "mass=1"], "known: K_m"),
        (["--fix", "Theta"], "NAME=VALUE"),
        (["--fix", "Theta=big"], "not a number"),
        (["--outputs", "tilt"], "unknown output"),
        (["--weight", "ml"], "unknown weighting"),
        (["--uncertainty", "guess"], "unknown method"),
        (["--starts", "0"], "--starts must be >= 1"),
    ],
)
def test_bad_arguments_exit_2_one_line(cli, frf_file, tmp_path, args, needle):
    out = tmp_path / "fit.json"
    r = cli("fit", frf_file, "-o", out, *args)
    assert r.code == 2, (r.stdout, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_missing_frf_file(cli, tmp_path):
    r = cli("fit", tmp_path / "none.h5", "-o", tmp_path / "fit.json")
    assert r.code == 2 and "none.h5" in r.stderr


def test_same_input_same_bytes(cli, frf_file, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert cli("fit", frf_file, "-o", a, "--outputs", "omega_h", "--fix",
               f"Theta_w={TRUE.Theta_w}", "--starts", "2").code == 0
    assert cli("fit", frf_file, "-o", b, "--outputs", "omega_h", "--fix",
               f"Theta_w={TRUE.Theta_w}", "--starts", "2").code == 0
    assert a.read_bytes() == b.read_bytes()


def test_contradictory_fix_and_delay_options_are_refused(cli, tmp_path):
    frf = tmp_path / "missing-is-fine-options-are-checked-first.h5"
    r = cli("fit", frf, "-o", tmp_path / "f.json", "--fix", "Theta_w=0.57e-3",
            "--fix", "Theta_w=0.6e-3")
    assert r.code == 2 and "Theta_w is given twice" in r.stderr


def test_delay_and_fixed_tau_contradict():
    from cubli_sysid.errors import CubliError
    from cubli_sysid.fit.estimator import resolve_free

    with pytest.raises(CubliError, match="--delay fits tau, but --fix also holds it"):
        resolve_free(None, {"tau": 0.01}, True)
    assert resolve_free(None, {"tau": 0.01}, False) == ("C_w", "Theta", "Theta_w", "l_h")
