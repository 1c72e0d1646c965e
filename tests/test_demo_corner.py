"""`cubli-sysid demo --corner`: fit of the tensor, redesign of the LQR, balancing before and
after, end to end (about 5 s on an idle machine, 20 to 35 s on a loaded one)."""

from __future__ import annotations

import json
import re

from cubli_sysid.io.controller import read_controller
from cubli_sysid.workflows.demo_corner import FILES


def test_corner_demo_end_to_end(cli, tmp_path):
    import time

    out = tmp_path / "demo"
    t0 = time.perf_counter()
    r = cli("demo", "--corner", "-o", out)
    wall = time.perf_counter() - t0
    assert r.code == 0, r.stderr
    assert wall < 60.0  # the bound
    for name in FILES.values():
        assert (out / name).is_file(), name
    fit = json.loads((out / FILES["fit"]).read_text())
    assert fit["model_name"] == "corner"
    from cubli_sysid.corner.fitparams import value3d
    from cubli_sysid.io.params import read_params3d

    truth = read_params3d(out / FILES["truth"])
    for name, p in fit["parameters"].items():
        if p["free"]:  # every free parameter within 3 std of the truth
            assert abs(p["value"] - value3d(truth, name)) < 3 * p["std"], (name, p)
    for name in ("Theta_12", "Theta_13", "Theta_23"):  # the cross couplings' shift resolved
        p = fit["parameters"][name]
        assert abs(value3d(truth, name) - p["nominal"]) > 3 * p["std"]
    # the redesigned controller: on the fitted parameters, about their balance point
    ctrl = read_controller(out / FILES["controller_fitted"])
    assert ctrl.source == FILES["fitted_params"] and ctrl.gains_match_design
    # lower tilt rms (from the true balance point) under the redesigned controller
    line = next(x for x in r.stdout.splitlines() if "tilt from the true balance point" in x)
    before, after = (float(v) for v in re.findall(r"([0-9.]+) deg \(", line))
    assert after < 0.97 * before
    html = (out / FILES["report_html"]).read_text()
    for text in ("Principal moments and axes", "Controller designed on the fit",
                 "Fig. 8 grid with the fitted model", "true moment"):
        assert text in html


def test_corner_demo_refuses_without_force_and_fast(cli, tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / FILES["fit"]).write_text("{}")
    r = cli("demo", "--corner", "-o", out)
    assert r.code == 2 and FILES["fit"] in r.stderr and "--force" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == [FILES["fit"]]
    r = cli("demo", "--corner", "--fast", "-o", tmp_path / "e")
    assert r.code == 2 and "--fast" in r.stderr and "Traceback" not in r.stderr
