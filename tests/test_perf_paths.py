"""The streaming HDF5 estimate path equals the in-memory one, and never loads a whole log."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.experiment import Experiment
from cubli_sysid.frf.estimator import estimate_frf
from cubli_sysid.io import hdf5 as h5mod
from cubli_sysid.io import ingest
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.io.hdf5 import write_experiment
from cubli_sysid.workflows.estimate import estimate_logs


def make_experiment(R=3, P=4, Pt=1, N=64, seed=0, extra=0, transient=False):
    rng = np.random.default_rng(seed)
    lines = np.arange(1, 12)
    d = Design(fs=100.0, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
               amplitudes=np.full(lines.size, 0.2),
               phases=rng.uniform(0, 2 * np.pi, (R, lines.size)))
    reals = []
    for i in range(R):
        r = np.concatenate([d.r_full(i), d.r()[i][:extra]])
        u = 0.9 * r + 0.05 * rng.standard_normal(r.size)
        sig = {"r": r, "u": u}
        for k, name in enumerate(("theta_h", "omega_h", "omega_w")):
            y = np.convolve(u, [0.3 * (k + 1), 0.2, -0.1], mode="full")[:r.size]
            if transient:
                y[N:2 * N] += 3.0 * np.exp(-np.arange(N) / 5.0)
            sig[name] = y + 0.01 * rng.standard_normal(r.size)
        reals.append(sig)
    return d, Experiment(d, reals, d.fs)


def compare(a, b, rtol=1e-12):
    for k in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R",
              "G_realizations"):
        x, y = getattr(a, k), getattr(b, k)
        assert np.allclose(x, y, rtol=rtol, atol=rtol * np.abs(y).max()), k


def test_streaming_equals_in_memory(tmp_path, monkeypatch):
    d, exp = make_experiment()
    # groups written out of design order: matching must put them back
    shuffled = Experiment(d, [exp.realizations[i] for i in (2, 0, 1)], d.fs)
    p = write_experiment(tmp_path / "e.h5", shuffled)
    ref = estimate_frf(d, exp.realizations)
    loaded = ingest.load_experiment([p])
    calls = []
    real = h5mod.read_experiment

    def spy(*a, **k):
        calls.append(a)
        return real(*a, **k)

    monkeypatch.setattr(h5mod, "read_experiment", spy)
    frf = estimate_logs([p], output=tmp_path / "f.h5")
    assert calls == []  # streamed: the whole-file reader was never used
    compare(frf, ref)
    q, q0 = frf.quality, loaded.metadata["quality"]
    assert [m["source"] for m in q["realizations"]] == [m["source"]
                                                        for m in q0["realizations"]]
    assert [m["segment"] for m in q["realizations"]] == [1, 2, 0]
    for m, m0 in zip(q["realizations"], q0["realizations"], strict=True):
        assert m["match"] == pytest.approx(m0["match"], abs=1e-12)
        assert m["gain"] == pytest.approx(m0["gain"], rel=1e-12)
    for t, t0 in zip(q["transient"], q0["transient"], strict=True):
        assert t == pytest.approx(t0, rel=1e-9)
    assert q["warnings"] == q0["warnings"] == []
    back = read_frf(tmp_path / "f.h5")
    compare(back, ref)


@pytest.mark.filterwarnings("ignore::cubli_sysid.errors.CubliWarning")
def test_streaming_transient_warning_and_fallback(tmp_path, monkeypatch):
    d, exp = make_experiment(P=5, transient=True, seed=2)
    p = write_experiment(tmp_path / "e.h5", exp)
    q0 = ingest.load_experiment([p], warn=False).metadata["quality"]
    with pytest.warns(Warning, match="residual transient"):
        frf = estimate_logs([p])
    assert frf.quality["warnings"] == q0["warnings"] != []
    # groups longer than one realization: not the clean case, the in-memory path is used
    d2, exp2 = make_experiment(extra=10, seed=3)
    p2 = write_experiment(tmp_path / "long.h5", exp2)
    with ingest.experiment_stream([p2]) as st:
        assert st is None
    compare(estimate_logs([p2]), estimate_frf(d2, exp2.realizations))


def test_lazy_realization_reads_on_access(tmp_path):
    d, exp = make_experiment(R=2)
    exp.realizations[1]["omega_w"][5] = np.nan
    p = write_experiment(tmp_path / "e.h5", exp)
    with h5mod.open_experiment(p, ("r", "u", "omega_w")) as h:
        assert h.keys == ("0", "1")
        rz = h.realizations[1]
        assert rz.length("u") == d.samples_per_realization
        np.testing.assert_array_equal(rz["u"], exp.realizations[1]["u"])
        assert rz["u"] is not rz["u"]  # nothing cached
        with pytest.raises(CubliError, match="omega_w: non-finite value at sample 5"):
            rz["omega_w"]
        with pytest.raises(KeyError):
            rz["theta_h"]
    with pytest.raises(CubliError, match="non-finite"):
        estimate_logs([p])
