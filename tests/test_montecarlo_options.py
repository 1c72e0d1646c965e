"""``cubli-sysid montecarlo``: bad ``--fit-option`` and ``--estimate-option`` values are one
line naming the option as given (not the ``fit`` command's flag), exit code 2, before any
run and without a study file."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def designs(tmp_path_factory):
    """An edge design file and a corner (3-input orthogonal) design file."""
    from cubli_sysid.corner.design import CornerDesign
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.excitation.orthogonal import design_orthogonal
    from cubli_sysid.io.design3d import write_design3d
    from cubli_sysid.io.hdf5 import write_design

    d = tmp_path_factory.mktemp("mc-options")
    write_design(d / "edge.h5", design_multisine(seed=3))
    write_design3d(d / "corner.h5", CornerDesign.of(design_orthogonal(
        3, fs=50.0, f_min=1.0, f_max=6.0, df=1.0, realizations=2, periods=2,
        transient_periods=1, rms=0.1, seed=5)))
    return d


def _one_line_error(res, words: str) -> str:
    assert res.code == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and res.stderr.count("\n") == 1, res.stderr
    assert words in lines[0], lines[0]
    return lines[0]


E, F = "--estimate-option", "--fit-option"


@pytest.mark.parametrize(("kind", "options", "words"), [
    ("edge", [E, "outputs="], "--estimate-option outputs: no output given"),
    ("edge", [E, "outputs= , "], "--estimate-option outputs: no output given"),
    ("corner", [E, "outputs="], "--estimate-option outputs: no output given"),
    ("edge", [E, "outputs=omega_h,omega_h"], "--estimate-option outputs: omega_h listed twice"),
    ("edge", [F, "outputs="], "--fit-option outputs: no output given"),
    ("edge", [F, "outputs=theta_h,theta_h"], "--fit-option outputs: theta_h listed twice"),
    ("edge", [F, "free="], "--fit-option free: no parameter given"),
    ("corner", [F, "free="], "--fit-option free: no parameter given"),
    ("edge", [F, "free=C_w,m_h"], "--fit-option free: unknown or unfittable parameter(s) m_h"),
    ("corner", [F, "free=Theta_11,Theta"], "--fit-option free: unknown or unfittable"),
    ("edge", [F, "free=Theta,Theta"], "--fit-option free: Theta listed twice"),
    ("edge", [F, "fix=m_x=1"], "--fit-option fix: unknown parameter(s) m_x"),
    ("edge", [F, "free=Theta", F, "fix=Theta=0.0058"],
     "no free parameters left after --fit-option fix"),
    ("edge", [F, "delay=true", F, "fix=tau=0.01"],
     "--fit-option delay fits tau, but --fit-option fix also holds it"),
    ("corner", [F, "delay=true"], "--fit-option delay: the corner model has no input delay"),
    ("corner", [F, "fix=Theta_12=-1"], "--fit-option fix: corner parameters"),
])
def test_bad_option_is_one_line_naming_it(designs, cli, tmp_path, kind, options, words):
    out = tmp_path / "study.h5"
    res = cli("montecarlo", designs / f"{kind}.h5", "-o", out, "--workers", "0", "--runs", "2",
              *options)
    line = _one_line_error(res, words)
    assert not any(flag in line for flag in ("--free", "--fix", "--delay", "--outputs"))
    assert not out.exists()


def test_empty_output_list_names_the_choices(designs, cli, tmp_path):
    res = cli("montecarlo", designs / "edge.h5", "-o", tmp_path / "s.h5", "--workers", "0",
              "--estimate-option", "outputs=")
    line = _one_line_error(res, "--estimate-option outputs")
    assert line.endswith("theta_h, omega_h, omega_w")
