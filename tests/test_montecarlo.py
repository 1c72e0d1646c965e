"""Monte Carlo studies (``cubli-sysid montecarlo``): the maths, the file, the runs in
process and on Dask, interruption and resume."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.study import (
    DONE,
    FAILED,
    Prior,
    PriorEntry,
    StudyRuns,
    draw_plant,
    parse_prior,
    run_seeds,
    scatter_crb,
    study_statistics,
)

TRUE_TOML = """[parameters]
C_w = 0.07e-3
Theta = 5.8e-3
Theta_w = 0.52e-3
l_h = 0.08
C_c = 0.0
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A design file (default design, seed 3) and the true plant of the validation page
    (no friction)."""
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.io.hdf5 import write_design

    d = tmp_path_factory.mktemp("mc")
    write_design(d / "design.h5", design_multisine(seed=3))
    (d / "true.toml").write_text(TRUE_TOML)
    return d


def _arrays(study) -> dict:
    return {c: getattr(study.runs, c) for c in StudyRuns.columns()}


def _same(a: dict, b: dict) -> None:
    for c in a:
        if a[c].dtype == object:
            assert list(a[c]) == list(b[c]), c
        else:
            np.testing.assert_array_equal(a[c], b[c], err_msg=c)


# --------------------------------------------------------------------------- maths


def test_run_seeds_depend_on_the_study_seed_and_index_alone():
    a = [run_seeds(7, i)[0] for i in range(50)]
    assert a == [run_seeds(7, i)[0] for i in range(50)]
    assert len(set(a)) == 50 and all(0 <= s < 2**63 for s in a)
    assert run_seeds(8, 0)[0] != a[0]
    # the prior stream is a different one, also reproducible
    x = run_seeds(7, 3)[1].standard_normal(3)
    np.testing.assert_array_equal(x, run_seeds(7, 3)[1].standard_normal(3))
    assert not np.array_equal(x, run_seeds(7, 4)[1].standard_normal(3))


def test_prior_file_content_is_checked_and_draws_follow_the_law():
    known = ("Theta", "l_h", "C_w")
    p = parse_prior({"prior": {"Theta": {"distribution": "normal", "spread": 0.1},
                               "l_h": {"distribution": "uniform", "spread": 0.2}}}, known)
    assert p == Prior((PriorEntry("Theta", "normal", 0.1), PriorEntry("l_h", "uniform", 0.2)))
    for bad, words in [({"prior": {"m": {"spread": 0.1}}}, "unknown parameter"),
                       ({"prior": {"Theta": {"spread": 0}}}, "spread must be"),
                       ({"prior": {"Theta": {"spread": 0.5}}}, "below 0.3"),
                       ({"prior": {"Theta": {"distribution": "cauchy", "spread": 0.1}}},
                        "distribution must be"),
                       ({"prior": {"Theta": {"spred": 0.1}}}, "unknown key"),
                       ({"parameters": {}}, "[prior]")]:
        with pytest.raises(CubliError, match=None) as exc:
            parse_prior(bad, known, "p.toml")
        assert words in str(exc.value) and "\n" not in str(exc.value)
    rng = np.random.default_rng(1)
    center = {"Theta": 2.0, "l_h": 0.5, "C_w": 1.0}
    draws = np.array([[v for v in draw_plant(p, center, rng).values()] for _ in range(4000)])
    assert np.all(draws[:, 2] == 1.0)
    assert abs(draws[:, 0].mean() - 2.0) < 4 * 0.2 / np.sqrt(4000)
    assert abs(draws[:, 0].std() / 0.2 - 1) < 0.05
    assert draws[:, 1].min() >= 0.4 and draws[:, 1].max() <= 0.6
    assert abs(draws[:, 1].std() / (0.1 / np.sqrt(3)) - 1) < 0.05  # uniform: half-width / sqrt 3


def test_study_statistics_against_a_loop():
    rng = np.random.default_rng(5)
    N, free = 60, ("a", "b")
    runs = StudyRuns.empty(N, free, ("a", "b", "c"), 1, 4)
    truth = np.array([1.0, 2.0])
    for i in range(N):
        std = np.array([0.1, 0.2]) * (1 + 0.1 * rng.standard_normal(2))
        if i == 7:
            runs.set_run(i, {"status": FAILED, "message": "fell"})
            continue
        runs.set_run(i, {"status": DONE, "truth": truth,
                         "estimate": truth + [0.12, 0.2] * rng.standard_normal(2) + [0.01, 0],
                         "std": std, "crb": std, "t95": 1.96, "cost": 100 + rng.normal(),
                         "expected_cost": 99.0, "cost_std": 2.0, "z": rng.normal(),
                         "verdict": "model error" if i % 10 == 0 else "consistent",
                         "within_nonlinear": i == 20, "nonlinear": False,
                         "realization_level": False, "converged": True})
    st = study_statistics(runs)
    assert (st.runs, st.done, st.failed) == (60, 59, 1)
    ok = [i for i in range(N) if i != 7]
    for j, name in enumerate(free):
        e = [runs.estimate[i, j] - runs.truth[i, j] for i in ok]
        m = sum(e) / len(e)
        emp = (sum((x - m) ** 2 for x in e) / (len(e) - 1)) ** 0.5
        rms = (sum(runs.std[i, j] ** 2 for i in ok) / len(ok)) ** 0.5
        cover = sum(abs(e[k]) <= 1.96 * runs.std[i, j] for k, i in enumerate(ok)) / len(ok)
        p = st.param(name)
        assert p.bias_over_std == pytest.approx(m / emp, rel=1e-12)
        assert p.empirical_std == pytest.approx(emp, rel=1e-12)
        assert p.std_ratio == pytest.approx(emp / rms, rel=1e-12)
        assert p.coverage_95 == pytest.approx(cover, abs=1e-12)
    assert st.cost_ratio == pytest.approx(np.mean([runs.cost[i] for i in ok]) / 99.0)
    assert st.rates["model_error"] == pytest.approx(6 / 59)
    assert st.rates["model_error_within_nonlinear"] == pytest.approx(1 / 59)


def test_scatter_crb_matches_the_closed_form_and_the_true_bound():
    rng = np.random.default_rng(2)
    F, m, n, runs = 30, 2, 2, 4000
    J = rng.standard_normal((F, m, n)) + 1j * rng.standard_normal((F, m, n))
    sig = 0.5 + rng.random((F, m))  # independent elements, known variances
    true_info = 2 * np.einsum("fia,fi,fib->ab", np.conj(J), 1 / sig**2, J).real
    dev = (rng.standard_normal((runs, m, F)) + 1j * rng.standard_normal((runs, m, F))) \
        * np.sqrt(0.5) * sig.T[None]
    crb = scatter_crb(J, dev, centred=False)
    np.testing.assert_allclose(np.diag(crb), np.diag(np.linalg.inv(true_info)), rtol=0.05)
    # a loop over the lines with the sample covariances gives the same matrix
    info = np.zeros((n, n))
    for k in range(F):
        S = sum(np.outer(dev[r, :, k], np.conj(dev[r, :, k])) for r in range(runs)) / runs
        info += 2 * (runs - m) / runs * (np.conj(J[k]).T @ np.linalg.solve(S, J[k])).real
    np.testing.assert_allclose(crb, np.linalg.inv(info), rtol=1e-8)
    assert np.isnan(scatter_crb(J, dev[:2], centred=True)).all()


# --------------------------------------------------------------------------- the runs


def test_study_in_process_resumed_equals_uninterrupted_and_the_file_is_byte_identical(files):
    from cubli_sysid.io.study import read_study
    from cubli_sysid.workflows.montecarlo import run_study

    opts = {"params_path": files / "true.toml", "runs": 6, "seed": 11,
            "fit_options": ["starts=1"]}
    full = run_study(files / "design.h5", files / "full.h5", workers=0, batch=4, **opts)
    assert full.complete and full.stats.done == 6
    part = run_study(files / "design.h5", files / "part.h5", workers=0, batch=2, limit=3,
                     **opts)
    assert not part.complete and part.computed == 3
    mid = read_study(files / "part.h5")
    assert int(np.sum(mid.runs.status == DONE)) == 3 and mid.runs.status[3] == 0
    with pytest.raises(CubliError, match="output exists"):
        run_study(files / "design.h5", files / "part.h5", workers=0, **opts)
    with pytest.raises(CubliError, match=r"other settings \(seed\)"):
        run_study(files / "design.h5", files / "part.h5", workers=0, resume=True,
                  **{**opts, "seed": 12})
    rest = run_study(files / "design.h5", files / "part.h5", workers=0, resume=True, **opts)
    assert rest.complete and rest.computed == 3
    assert (files / "part.h5").read_bytes() == (files / "full.h5").read_bytes()
    # a longer study continues the same numbers
    more = run_study(files / "design.h5", files / "part.h5", workers=0, resume=True,
                     **{**opts, "runs": 7})
    assert more.computed == 1
    _same({c: a[:6] for c, a in _arrays(more.study).items()}, _arrays(full.study))


def test_local_cluster_gives_the_numbers_of_the_process(files):
    from cubli_sysid.workflows.montecarlo import run_study

    opts = {"params_path": files / "true.toml", "runs": 4, "seed": 21,
            "fit_options": ["--starts 1"]}
    ref = run_study(files / "design.h5", files / "ref.h5", workers=0, **opts)
    dask = run_study(files / "design.h5", files / "dask.h5", workers=2, batch=2, **opts)
    assert dask.workers == 2
    assert (files / "ref.h5").read_bytes() == (files / "dask.h5").read_bytes()
    np.testing.assert_equal(dask.stats.as_dict(), ref.stats.as_dict())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_study_on_a_separately_started_scheduler_and_two_workers(files, tmp_path):
    from distributed import Client

    from cubli_sysid.workflows.montecarlo import run_study

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    bindir = Path(sys.executable).parent
    dask = str(bindir / "dask") if (bindir / "dask").exists() else "dask"
    logs = [open(tmp_path / f"log{i}.txt", "w") for i in range(3)]  # noqa: SIM115
    procs = []
    try:
        procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port",
                                       str(port), "--no-dashboard"], env=env,
                                      stdout=logs[0], stderr=subprocess.STDOUT))
        for i in (1, 2):
            procs.append(subprocess.Popen([dask, "worker", addr, "--nthreads", "1",
                                           "--nworkers", "1", "--no-dashboard"], env=env,
                                          stdout=logs[i], stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(addr, timeout="5s") as c:
                    c.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
                break
            except OSError:
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise
                time.sleep(0.5)
        opts = {"params_path": files / "true.toml", "runs": 4, "seed": 31,
                "fit_options": ["starts=1"]}
        res = run_study(files / "design.h5", tmp_path / "ext.h5", scheduler=addr, batch=1,
                        **opts)
        assert res.workers == 2 and res.complete
        run_study(files / "design.h5", tmp_path / "ref.h5", workers=0, **opts)
        assert (tmp_path / "ext.h5").read_bytes() == (tmp_path / "ref.h5").read_bytes()
    finally:
        _stop(procs)
        for f in logs:
            f.close()
    assert all(p.poll() is not None for p in procs)


def test_sigterm_leaves_a_consistent_file_that_resumes_to_the_same_bytes(files, tmp_path):
    args = [sys.executable, "-m", "cubli_sysid", "montecarlo", str(files / "design.h5"),
            "--params", str(files / "true.toml"), "--runs", "20", "--seed", "41",
            "--workers", "0", "--batch", "1", "--fit-option", "starts=1"]
    env = {**os.environ, "COLUMNS": "120"}
    stopped = tmp_path / "stopped.h5"
    proc = subprocess.Popen(args + ["-o", str(stopped)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    from cubli_sysid.io.study import read_study

    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(0.2)
            try:
                if np.sum(read_study(stopped).runs.status == DONE) >= 2:
                    break
            except CubliError:  # not written yet
                pass
        proc.send_signal(signal.SIGTERM)
        _, errtext = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, errtext.decode()
    mid = read_study(stopped)
    done = int(np.sum(mid.runs.status == DONE))
    assert 2 <= done < 20 and not list(tmp_path.glob(".*part"))
    last = errtext.decode().strip().splitlines()[-1]
    assert last.startswith("cubli-sysid: terminated by SIGTERM;") and "--resume" in last
    assert "no partial output" not in errtext.decode()
    subprocess.run(args + ["-o", str(stopped), "--resume"], env=env, check=True,
                   capture_output=True)
    from cubli_sysid.workflows.montecarlo import run_study

    run_study(files / "design.h5", tmp_path / "whole.h5", workers=0, batch=3,
              params_path=files / "true.toml", runs=20, seed=41, fit_options=["starts=1"])
    assert stopped.read_bytes() == (tmp_path / "whole.h5").read_bytes()


# --------------------------------------------------------------------------- command line


def test_cli_options_are_checked_before_any_run(files, cli, tmp_path):
    base = ["montecarlo", files / "design.h5", "-o", tmp_path / "s.h5", "--workers", "0"]
    for extra, words in [(["--fit-option", "weight=heavy"], "choose auto, total, noise"),
                         (["--fit-option", "speed=1"], "unknown option 'speed'"),
                         (["--fit-option", "free=C_w,m_h"], "--fit-option free: unknown"),
                         (["--sim-option", "coulomb=-1"], "--sim-option coulomb"),
                         (["--estimate-option", "transient=magic"], "transient"),
                         (["--runs", "0"], "--runs"),
                         (["--workers", "1", "--scheduler", "tcp://127.0.0.1:1"],
                          "--workers is for the local cluster"),
                         (["--resume"], "study file not found")]:
        args = base if "--workers" not in extra else base[:-2]
        res = cli(*args, *extra)
        assert res.code == 2, (extra, res.stdout, res.stderr)
        assert words in res.stderr and res.stderr.count("\n") == 1, (extra, res.stderr)
    assert not (tmp_path / "s.h5").exists()
    # a scheduler address that is no address: one line, and no study file left behind
    for addr in ("foo://x", "tcp://127.0.0.1:notaport"):
        res = cli(*base[:-2], "--runs", "2", "--scheduler", addr)
        assert res.code == 2 and "is not a Dask scheduler address" in res.stderr
        assert res.stderr.count("\n") == 1 and not (tmp_path / "s.h5").exists()


def test_cli_prints_the_table_and_help_imports_no_dask(files, cli, tmp_path, monkeypatch):
    from cubli_sysid.cli._common import out

    monkeypatch.setattr(out, "width", 140)  # whatever width an earlier test left
    prior = tmp_path / "prior.toml"
    prior.write_text('[prior]\nTheta_w = {distribution = "normal", spread = 0.02}\n'
                     'l_h = {distribution = "uniform", spread = 0.05}\n')
    res = cli("montecarlo", files / "design.h5", "-o", tmp_path / "p.h5", "--workers", "0",
              "--params", files / "true.toml", "--prior", prior, "--runs", "3",
              "--fit-option", "starts=1")
    assert res.code == 0, res.stderr
    text = " ".join(res.stdout.split())  # whatever the console's width
    assert "std/CRB" in text and "Theta_w" in text and "3 of 3 runs done" in text
    from cubli_sysid.io.study import read_study

    st = read_study(tmp_path / "p.h5")
    names = list(st.runs.plant_names)
    lw = st.runs.plant[:, names.index("l_h")]
    assert np.all(np.abs(lw / 0.08 - 1) <= 0.05) and np.unique(lw).size == 3
    np.testing.assert_array_equal(st.runs.plant[:, names.index("Theta")], 5.8e-3)
    code = ("import sys; from cubli_sysid.cli.main import main\n"
            "for a in (['--help'], ['montecarlo', '--help']):\n"
            "    try: main(a)\n"
            "    except SystemExit: pass\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_report_of_a_study_has_the_table_and_both_figures(files, cli, tmp_path):
    from cubli_sysid.workflows.montecarlo import run_study

    res = run_study(files / "design.h5", tmp_path / "r.h5", workers=0, runs=4, seed=51,
                    params_path=files / "true.toml", fit_options=["starts=1"])
    out = cli("report", tmp_path / "r.h5", "-o", tmp_path / "r.html")
    assert out.code == 0, out.stderr
    assert "2 figures, 3 tables" in " ".join(out.stdout.split())
    html = (tmp_path / "r.html").read_text()
    for p in res.stats.params:  # the table shows the study's own figures
        assert f"{p.std_ratio:.2f}" in html and p.name in html
    assert html.count("<img") == 2
    bad = cli("report", tmp_path / "r.h5", tmp_path / "fit.json", "-o", tmp_path / "x.html")
    assert bad.code == 2 and "takes no fit" in bad.stderr


def test_a_run_is_what_simulate_estimate_and_fit_give_from_files(files, tmp_path):
    """Run 2 of a study against the commands' workflows on files: simulate (numpy engine,
    equal to the study's compiled one to rounding), estimate, fit."""
    from cubli_sysid.fit.study import run_seeds
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.fit import run_fit
    from cubli_sysid.workflows.montecarlo import run_study
    from cubli_sysid.workflows.simulate import simulate_files

    res = run_study(files / "design.h5", tmp_path / "s.h5", workers=0, runs=3, seed=61,
                    params_path=files / "true.toml",
                    fit_options=["starts=2", "fix=Theta=5.8e-3"])
    sim_seed, _ = run_seeds(61, 2)
    assert res.study.runs.sim_seed[2] == sim_seed
    simulate_files(files / "design.h5", tmp_path / "e.h5", params_path=files / "true.toml",
                   seed=sim_seed)
    estimate_logs([tmp_path / "e.h5"], tmp_path / "frf.h5")
    fit = run_fit(tmp_path / "frf.h5", tmp_path / "fit.json", n_starts=2,
                  fixed={"Theta": 5.8e-3})
    runs = res.study.runs
    assert runs.free == ("C_w", "Theta_w", "l_h") == fit.free
    for j, name in enumerate(runs.free):
        assert runs.estimate[2, j] == pytest.approx(getattr(fit.params, name), rel=1e-6)
        assert runs.std[2, j] == pytest.approx(fit.std[name], rel=1e-5), name
    assert runs.cost[2] == pytest.approx(fit.cost, rel=1e-6)
    assert runs.verdict[2] == fit.verdict


def test_corner_study_run_is_what_simulate_estimate_and_fit_give(tmp_path):
    """A corner design (3 inputs): run 0 against the corner simulator's log written to a
    file, estimated by ``estimate`` and fitted as ``fit`` does."""
    from cubli_sysid.corner.simulation import CornerSettings, simulate_corner
    from cubli_sysid.excitation.orthogonal import design_orthogonal
    from cubli_sysid.fit.estimator import fit_frf
    from cubli_sysid.fit.study import run_seeds
    from cubli_sysid.io.corner_log import write_corner_hdf5
    from cubli_sysid.io.design3d import write_design3d
    from cubli_sysid.io.params import load_nominal3d
    from cubli_sysid.models import get_model
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.montecarlo import run_study

    d = design_orthogonal(3, fs=50.0, f_min=0.2, f_max=5.0, df=0.2, realizations=4,
                          periods=3, transient_periods=1, rms=0.15, seed=5)
    write_design3d(tmp_path / "d3.h5", d)
    res = run_study(tmp_path / "d3.h5", tmp_path / "s3.h5", workers=0, runs=1, seed=71,
                    fit_options=["starts=1"])
    runs = res.study.runs
    assert res.study.settings["model"] == "corner" and runs.status[0] == DONE
    assert runs.G.shape == (1, 24, d.lines.size)
    sim = simulate_corner(load_nominal3d(), d, CornerSettings(), run_seeds(71, 0)[0],
                          engine="numba")
    write_corner_hdf5(tmp_path / "log.h5", sim)
    frf = estimate_logs([tmp_path / "log.h5"], design=tmp_path / "d3.h5")
    nominal = load_nominal3d()
    fit = fit_frf(frf, start=nominal, nominal=nominal, model=get_model("corner"), n_starts=1)
    assert tuple(runs.free) == fit.free
    for j, name in enumerate(runs.free):
        assert runs.estimate[0, j] == pytest.approx(get_model("corner").value(fit.params, name),
                                                    rel=1e-7), name
        assert runs.std[0, j] == pytest.approx(fit.std[name], rel=1e-6), name
    assert runs.cost[0] == pytest.approx(fit.cost, rel=1e-8)


def test_study_crb_maps_the_fitted_rows_to_the_model_for_both_kinds_of_study():
    """Synthetic runs: G = the true model's FRF plus circular noise of known variance per
    line and output; the bound of study_crb (fixed plant, and with a prior: each run's own
    truth) against the closed form from the known variances."""
    from cubli_sysid.edge import NOMINAL
    from cubli_sysid.edge.plant import EDGE_MODEL
    from cubli_sysid.fit.study import study_crb

    rng = np.random.default_rng(9)
    f, fs, N = np.arange(1, 31) * 0.1, 50.0, 800
    free, fitted = ("C_w", "Theta", "Theta_w", "l_h"), ("omega_h", "omega_w")
    rows = [1, 2]
    names = tuple(NOMINAL.as_dict())
    truth = NOMINAL.replace(l_h=0.08)
    G0 = EDGE_MODEL.frf(truth, f, fs)[rows, 0]  # (2, F)
    sig = 0.02 * np.abs(G0) * (1 + rng.random(G0.shape))
    _, dG = EDGE_MODEL.frf_sensitivity(truth, f, fs, free)
    J = np.transpose(dG[:, rows, 0, :], (2, 1, 0))  # (F, m, n)
    info = 2 * np.einsum("fia,fi,fib->ab", np.conj(J), 1 / sig.T**2, J).real
    expect = np.sqrt(np.diag(np.linalg.inv(info)))
    runs = StudyRuns.empty(N, free, names, 2, f.size)
    for i in range(N):
        e = (rng.standard_normal(G0.shape) + 1j * rng.standard_normal(G0.shape)) * sig
        runs.set_run(i, {"status": DONE, "plant": list(truth.as_dict().values()),
                         "truth": [getattr(truth, n) for n in free], "G": G0 + e / np.sqrt(2)})
    settings = {"model": "edge", "fitted": list(fitted), "prior": {}}
    for s in (settings, {**settings, "prior": {"l_h": {"distribution": "normal",
                                                        "spread": 0.01}}}):
        got = np.sqrt(np.diag(study_crb(runs, s, f, fs)))
        np.testing.assert_allclose(got, expect, rtol=0.06)


def test_a_run_that_falls_is_recorded_and_the_others_are_fitted(files, tmp_path, monkeypatch):
    """The batch simulation raises for one run's seed: that run is failed with the
    message, the others of its task are simulated one by one and fitted."""
    import cubli_sysid.workflows.montecarlo as mc

    bad = run_seeds(81, 1)[0]
    real = mc.simulate_edge_batch

    def falls(design, seeds, *args, **kw):  # noqa: ANN001, ANN202
        if bad in seeds:
            raise CubliError(f"experiment (seed {bad}): the Cubli fell at t = 3 s")
        return real(design, seeds, *args, **kw)

    monkeypatch.setattr(mc, "simulate_edge_batch", falls)
    res = mc.run_study(files / "design.h5", tmp_path / "f.h5", workers=0, batch=3, runs=3,
                       seed=81, params_path=files / "true.toml", fit_options=["starts=1"])
    runs = res.study.runs
    assert list(runs.status) == [DONE, FAILED, DONE]
    assert "the Cubli fell" in runs.message[1] and runs.message[0] == ""
    assert res.stats.failed == 1 and res.stats.done == 2
    assert np.isnan(runs.estimate[1]).all() and runs.sim_seed[1] == bad


# --------------------------------------------------------------------------- predicted std


def test_study_of_an_optimized_design_sets_its_predicted_std_beside_the_runs(
        files, cli, tmp_path, monkeypatch):
    """The report and the printed table show the std the design recorded, with the
    empirical and the reported std and their ratios; the fits' reported std agrees with
    the prediction (true plant = the nominal prior, no friction)."""
    import json

    import h5py
    from cubli_sysid.cli._common import out as console

    from cubli_sysid.fit.design_optimal import study_prediction
    from cubli_sysid.io.study import read_study
    from cubli_sysid.report.study import collect_study_report
    from cubli_sysid.workflows.montecarlo import summarize_study

    monkeypatch.setattr(console, "width", 160)
    opt, study_path = tmp_path / "opt.h5", tmp_path / "s.h5"
    assert cli("design", "--optimize", "-o", opt, "--target", "C_w,l_h", "--seed",
               "5").code == 0
    (tmp_path / "linear.toml").write_text("[parameters]\nC_c = 0.0\n")
    res = cli("montecarlo", opt, "-o", study_path, "--workers", "0", "--runs", "4",
              "--params", tmp_path / "linear.toml", "--fit-option", "starts=1")
    assert res.code == 0, res.stderr
    with h5py.File(opt) as fh:
        free = json.loads(fh["design"].attrs["optimized_free"])
        std = np.asarray(fh["design"].attrs["predicted_std"])
        flat = np.asarray(fh["design"].attrs["predicted_std_flat"])
    study = read_study(study_path)
    stats = summarize_study(study)
    pred = study_prediction(study.design, study.settings, study.runs.free)
    order = [free.index(n) for n in study.runs.free]
    np.testing.assert_array_equal(pred.std, std[order])
    np.testing.assert_array_equal(pred.std_flat, flat[order])
    back = study_prediction(study.design, study.settings, study.runs.free[::-1])
    np.testing.assert_array_equal(back.std, std[order][::-1])

    content = collect_study_report(study_path)
    table = next(t for s in content.sections for t in s.tables if t.key == "study_predicted")
    assert table.header[1:3] == ("predicted std", "predicted std, flat")
    text = " ".join(res.stdout.split())
    assert "predicted std (recorded by design --optimize)" in text
    for row, p in zip(table.rows, stats.params, strict=True):
        i = free.index(p.name)
        assert row[0] == p.name
        assert float(row[1]) == pytest.approx(std[i], rel=5e-3)
        assert float(row[2]) == pytest.approx(flat[i], rel=5e-3)
        assert float(row[5]) == pytest.approx(p.empirical_std / std[i], abs=0.006)
        assert float(row[6]) == pytest.approx(p.reported_std_rms / std[i], abs=0.006)
        assert 0.8 < p.reported_std_rms / std[i] < 1.25, p.name  # the fit reports the plan
        assert (f"{p.name} {std[i]:.3g} {p.empirical_std:.3g} {p.reported_std_rms:.3g} "
                f"{p.empirical_std / std[i]:.2f} {p.reported_std_rms / std[i]:.2f}") in text
    html = cli("report", study_path, "-o", tmp_path / "s.html")
    assert html.code == 0 and "2 figures, 4 tables" in " ".join(html.stdout.split())
    assert "Predicted and Monte Carlo std" in (tmp_path / "s.html").read_text()

    # a prediction for another fit, or none, shows nothing
    assert study_prediction(study.design, study.settings, free[:3]) is None
    other = {**study.settings, "fitted": ["omega_h"]}
    assert study_prediction(study.design, other, study.runs.free) is None
    from cubli_sysid.io.hdf5 import read_design

    plain = read_design(files / "design.h5")
    assert study_prediction(plain, study.settings, study.runs.free) is None
    bad = _with_record(study.design, predicted_std=std[:2])
    assert study_prediction(bad, study.settings, study.runs.free) is None


def _with_record(design, **changes):
    """``design`` with some entries of its record changed."""
    import dataclasses

    return dataclasses.replace(design, extra={**design.extra, **changes})


def test_damaged_settings_of_a_study_file_are_one_line_errors(files, tmp_path, cli):
    import json
    import shutil

    import h5py

    from cubli_sysid.workflows.montecarlo import run_study

    src = tmp_path / "s.h5"
    run_study(files / "design.h5", src, workers=0, runs=2, seed=5,
              params_path=files / "true.toml", fit_options=["starts=1"])
    good = json.loads(h5py.File(src, "r").attrs["settings"])
    for change, words in [({"model": None}, "settings: model"),
                          ({"fitted": ["zzz"]}, "settings: fitted"),
                          ({"runs": "x"}, "settings: runs"),
                          ({"runs": 3}, "settings: runs")]:
        bad = tmp_path / "bad.h5"
        shutil.copy(src, bad)
        with h5py.File(bad, "r+") as fh:
            fh.attrs["settings"] = json.dumps({**good, **change})
        res = cli("report", bad, "-o", tmp_path / "r.html", "--force")
        assert res.code == 2 and words in res.stderr, (change, res.stderr)
        assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr


def test_resume_by_another_tool_version_is_refused(files, tmp_path):
    import h5py

    from cubli_sysid.errors import CubliError
    from cubli_sysid.workflows.montecarlo import run_study

    out = tmp_path / "s.h5"
    opts = {"params_path": files / "true.toml", "seed": 5, "fit_options": ["starts=1"]}
    run_study(files / "design.h5", out, workers=0, runs=2, limit=1, **opts)
    with h5py.File(out, "r+") as fh:
        fh.attrs["tool_version"] = "0.0.1"
    with pytest.raises(CubliError, match="was run by cubli-sysid 0.0.1"):
        run_study(files / "design.h5", out, workers=0, runs=2, resume=True, **opts)

