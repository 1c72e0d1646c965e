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
    # --transient skip: the stream keeps each realization's period mean and scatter only
    ref_s = estimate_frf(d, exp.realizations, transient="skip")
    frf_s = estimate_logs([p], transient="skip")
    compare(frf_s, ref_s)
    tr, tr0 = frf_s.quality["transient_removal"], ref_s.quality["transient_removal"]
    assert tr["method"] == tr0["method"] == "skip" and set(tr["signals"]) == set(tr0["signals"])
    for name, v in tr["signals"].items():
        assert v == pytest.approx(tr0["signals"][name], rel=1e-12)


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


# --------------------------------------------------------------------------- imports

#: Runs the command line in a fresh interpreter and prints the modules it imported.
_IMPORTS = """
import json, sys
from cubli_sysid.cli.main import main
try:
    main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""

#: Modules no start-up may load: the maths, the file formats, the plots and the consoles
#: are imported by the commands that use them.
_NOT_AT_STARTUP = ("numpy", "scipy", "h5py", "mcap", "mcap_ros2", "matplotlib", "dask",
                   "distributed", "numba", "rich", "pydantic", "importlib.metadata")

#: Modules the ingest and estimation path never uses.
_NOT_ON_INGEST = ("matplotlib", "scipy.signal", "dask", "distributed", "pydantic")

#: Nor does ``estimate`` (its summary is plain text; the vectorised decoders read the
#: simulator's MCAP whole, so neither the stock ROS 2 decoder nor the mcap package loads).
_NOT_IN_ESTIMATE = ("rich", "mcap", "mcap_ros2.decoder")


def imported(*args: str, cwd=None) -> set[str]:  # noqa: ANN001
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _IMPORTS, *map(str, args)],
                         capture_output=True, text=True, cwd=cwd, check=False)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    assert doc["code"] in (0, None), out.stderr
    return set(doc["modules"])


def _loaded(mods: set[str], names) -> list[str]:  # noqa: ANN001
    return [n for n in names if n in mods or any(m.startswith(n + ".") for m in mods)]


def test_help_and_version_import_no_command():
    """``--help`` lists every command from the registry without importing any command
    module (registration is lazy), nor numpy, rich, dask, matplotlib...; ``--version``
    likewise, reading versions from the installed metadata only."""
    from cubli_sysid.cli.commands import COMMANDS

    for args in (["--help"], ["--version"], []):
        mods = imported(*args)
        assert _loaded(mods, [m for m in _NOT_AT_STARTUP
                              if not (args == ["--version"] and m == "importlib.metadata")]
                       ) == [], args
        cmds = sorted(m for m in mods if m.startswith("cubli_sysid.cli.cmd_"))
        assert cmds == [], (args, cmds)
    assert len(COMMANDS) >= 8
    # a command's own --help imports its module, and still no maths
    mods = imported("estimate", "--help")
    assert "cubli_sysid.cli.cmd_estimate" in mods
    assert "cubli_sysid.cli.cmd_fit" not in mods
    assert _loaded(mods, ("numpy", "h5py", "matplotlib", "dask", "scipy")) == []


def test_every_registered_command_loads():
    """Each entry of the registry names a function with parameters (a typo in a lazy
    ``module:function`` string would otherwise only show when the command runs)."""
    import inspect

    from cubli_sysid.cli.commands import COMMANDS, SHORT_HELP, load_command

    for name, _target in COMMANDS:
        func = load_command(name)
        assert inspect.signature(func).parameters, name
        assert name in SHORT_HELP


def test_estimate_imports_only_what_it_uses(tmp_path):
    """``estimate`` of an experiment HDF5 file and of a ROS 2 MCAP log loads neither
    matplotlib nor scipy.signal (the reference matching is numpy) nor dask."""
    from cubli_sysid.edge.simulation import simulate_edge
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.io.hdf5 import write_design
    from cubli_sysid.io.mcap_ros2 import write_ros2_mcap

    d = design_multisine(fs=50, f_min=1, f_max=5, df=1, realizations=2, periods=4,
                         transient_periods=1, seed=1)
    write_design(tmp_path / "d.h5", d)
    res = simulate_edge(d, seed=2)
    write_experiment(tmp_path / "e.h5", res.experiment)
    write_ros2_mcap(tmp_path / "e.mcap", res)
    for args in (["estimate", "e.h5", "-o", "f1.h5"],
                 ["estimate", "e.mcap", "--design", "d.h5", "-o", "f2.h5"],
                 ["inspect", "e.mcap"]):
        mods = imported(*args, cwd=tmp_path)
        assert _loaded(mods, _NOT_ON_INGEST) == [], (args, _loaded(mods, _NOT_ON_INGEST))
        if args[0] == "estimate":
            assert _loaded(mods, _NOT_IN_ESTIMATE) == [], (args,
                                                           _loaded(mods, _NOT_IN_ESTIMATE))
    assert (tmp_path / "f1.h5").exists() and (tmp_path / "f2.h5").exists()


# --------------------------------------------------------------------------- fast paths


def test_reference_correlation_is_numpy_and_equal():
    """The reference matching's FFT correlation (numpy, no scipy.signal) equals the direct
    sum and scipy's FFT correlation."""
    from scipy.signal import correlate

    from cubli_sysid.io.segmentation import correlate_valid, fft_length

    assert [fft_length(n) for n in (1, 7, 1025, 250_000)] == [1, 8, 1080, 250_000]
    rng = np.random.default_rng(5)
    for nx, nt in ((100, 100), (1001, 37), (4000, 999), (777, 1)):
        x, t = rng.standard_normal(nx), rng.standard_normal(nt)
        direct = np.array([x[k:k + nt] @ t for k in range(nx - nt + 1)])
        got = correlate_valid(x, t)
        scale = np.abs(direct).max()
        assert got.shape == direct.shape
        assert np.abs(got - direct).max() <= 1e-13 * scale
        assert np.abs(got - correlate(x, t, mode="valid", method="fft")).max() <= 1e-13 * scale


def test_band_dft_equals_the_record_fft():
    """The record's DFT at the LPM's bins by short FFTs equals numpy.fft.rfft there, with
    and without leading axes, and falls back to the whole FFT where no split fits."""
    from cubli_sysid.frf.banddft import dft_bins, split_length
    from cubli_sysid.frf.lpm import lpm_setup

    rng = np.random.default_rng(6)
    for N, Pt, lines in ((20_000, 21, np.arange(1, 101)), (2000, 7, np.arange(3, 60, 2)),
                         (500, 8, np.arange(1, 40)), (4099, 3, np.arange(1, 9))):
        s = lpm_setup(lines, N, Pt)
        bins = np.concatenate([s.centre[:, None], s.idx], axis=1)
        x = rng.standard_normal((2, Pt * N))
        ref = np.fft.rfft(x, axis=-1)[..., bins]
        got = dft_bins(x, bins)
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() <= 1e-13 * np.abs(ref).max(), (N, Pt)
        np.testing.assert_allclose(dft_bins(x[0], bins), ref[0], rtol=0,
                                   atol=1e-13 * np.abs(ref).max())
    assert split_length(420_000, 2120) == 4375 and split_length(3 * 4099, 10) is None


def test_period_and_record_bins_equal_numpy_fft():
    """One pass gives every period's DFT at the lines and the record's at the LPM bins
    (the whole record, or the periods after the transient ones) equal to numpy.fft.rfft
    of the periods and of the whole record, with and without leading axes, with a DC
    offset, and through the fallback where no decimation fits."""
    from cubli_sysid.frf import banddft
    from cubli_sysid.frf.lpm import lpm_setup

    rng = np.random.default_rng(8)
    # (N, periods, lines, first period of the record, first period transformed)
    cases = ((20_000, 21, np.arange(1, 101), 0, 0), (20_000, 21, np.arange(1, 101), 1, 1),
             (20_000, 21, np.arange(1, 101), 0, 1), (4000, 11, np.arange(3, 200, 2), 1, 0),
             (5000, 8, np.arange(1, 251), 0, 2), (2000, 7, np.arange(3, 60, 2), 2, 2),
             (500, 8, np.arange(1, 40), 0, 1))
    used = []
    for N, P, lines, rf, pf in cases:
        s = lpm_setup(lines, N, P - rf)
        kb = np.concatenate([lines, lines[:-1] + 1, [0]])  # excited, detection, DC
        used.append(banddft.period_split(N, P, P - rf, int(kb.max()),
                                         int(s.record_bins.max())))
        x = rng.standard_normal((2, P * N)) + 5.0
        ref_p = np.fft.rfft(x.reshape(2, P, N), axis=-1)[:, pf:, kb]
        ref_r = np.fft.rfft(x[:, rf * N:], axis=-1)[..., s.record_bins]
        Xp, Xr = banddft.period_record_bins(x, N, kb, s.record_bins, record_from=rf,
                                            period_from=pf)
        assert Xp.shape == ref_p.shape and Xr.shape == ref_r.shape
        assert np.abs(Xp - ref_p).max() <= 1e-12 * np.abs(ref_p).max(), (N, P, rf)
        assert np.abs(Xr - ref_r).max() <= 1e-12 * np.abs(ref_r).max(), (N, P, rf)
        Xp1, Xr1 = banddft.period_record_bins(x[1], N, kb, s.record_bins, record_from=rf,
                                              period_from=pf)
        assert np.abs(Xp1 - ref_p[1]).max() <= 1e-12 * np.abs(ref_p).max()
        assert np.abs(Xr1 - ref_r[1]).max() <= 1e-12 * np.abs(ref_r).max()
    assert used[0] == 50 and used[3] == 5 and used[-1] is None  # decimated, fallback
    with pytest.raises(ValueError, match="whole periods"):
        banddft.period_record_bins(np.ones(1001), 100, [1], [5])
    with pytest.raises(ValueError, match="whole periods"):
        banddft.period_record_bins(np.ones(1000), 100, [1], [5], period_from=10)


def test_period_record_bins_do_not_depend_on_the_fft_blocks(monkeypatch):
    """The subsequences transformed a few at a time (page faults, memory) give the spectra
    of one transform per combination block, whatever the FFT block: the sums over the
    subsequences are grouped by the combination blocks alone, so only the FFTs' own
    rounding could differ (none with numpy's FFT here: the test allows 1e-14)."""
    from cubli_sysid.frf import banddft
    from cubli_sysid.frf.lpm import lpm_setup

    N, P, lines = 20_000, 21, np.arange(1, 101)
    s = lpm_setup(lines, N, P)
    x = np.random.default_rng(9).standard_normal(P * N)
    monkeypatch.setattr(banddft, "FFT_BLOCK_SAMPLES", banddft.BLOCK_SAMPLES)
    ref = banddft.period_record_bins(x, N, lines, s.record_bins, 0, 1)
    for fft_block in (1, 3 * P * N // 50, 1 << 17):  # 1, 3 and 15 subsequences at a time
        monkeypatch.setattr(banddft, "FFT_BLOCK_SAMPLES", fft_block)
        got = banddft.period_record_bins(x, N, lines, s.record_bins, 0, 1)
        for g, r in zip(got, ref, strict=True):
            assert g.shape == r.shape and np.abs(g - r).max() <= 1e-14 * np.abs(r).max()
    assert np.abs(ref[1] - np.fft.rfft(x)[s.record_bins]).max() <= 1e-12 * np.abs(ref[1]).max()


def test_nonfinite_sample_refused_from_the_spectra():
    """A non-finite sample anywhere in the transient or kept periods is refused (found
    from the spectra, the samples having no finiteness pass of their own), by sample."""
    d, exp = make_experiment(R=2, P=4, Pt=1, N=2048)
    N = d.samples_per_period
    for where in (7, N + 3, 5 * N - 1):  # transient period, kept periods, last sample
        for bad in (np.nan, np.inf):
            reals = [dict(rz) for rz in exp.realizations]
            reals[1]["omega_w"] = reals[1]["omega_w"].copy()
            reals[1]["omega_w"][where] = bad
            for transient in ("lpm", "skip"):
                with pytest.raises(CubliError, match=f"'omega_w' has a non-finite value at "
                                                     f"sample {where}$"):
                    estimate_frf(d, reals, transient=transient)


def test_unique_sorted_is_numpy_unique():
    from cubli_sysid.io.mcap_common import unique_sorted

    rng = np.random.default_rng(7)
    for a in (np.array([], np.int64), np.array([3]), rng.integers(0, 50, 1000),
              np.array([2, 2, 2]), rng.integers(-10**15, 10**15, 5000)):
        u = unique_sorted(a)
        assert np.array_equal(u, np.unique(a)) and u.dtype == np.unique(a).dtype


def test_cdr_layouts_give_the_walk_values():
    """Messages read at a learnt layout's offsets give exactly the field-by-field walk's
    values, over messages of many layouts (string and sequence lengths vary), block after
    block with the layouts kept, little and big endian."""
    from mcap_make import IMU, JS, V3S, messages

    from cubli_sysid.io.mcap_cdr import MAX_LAYOUTS, decode_cdr, schema_defs
    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    msgs = messages(300, seed=3)
    plans = {"/wheel": (JS, [(("effort", 0), ("header", "stamp")),
                             (("velocity", 1), None)]),
             "/imu": (IMU, [(("angular_velocity", "x"), ("header", "stamp"))]),
             "/two": (V3S, [(("vector", "x"), ("header", "stamp"))]),
             "/be": (V3S, [(("vector", "y"), ("header", "stamp"))])}
    for topic, (name, plan) in plans.items():
        data = [m for m in msgs if m[0] == topic]
        buf = np.frombuffer(b"".join(m[3] for m in data), np.uint8)
        ends = np.cumsum([len(m[3]) for m in data])
        starts = ends - [len(m[3]) for m in data]
        lt = np.array([m[2] for m in data], np.int64)
        defs = schema_defs(name, MSGDEFS[name])
        ref = decode_cdr(buf, starts, ends, lt, defs, name, plan)
        layouts: dict = {}
        for a, b in ((0, 40), (40, 41), (41, len(data))):  # blocks, layouts kept
            got = decode_cdr(buf, starts[a:b], ends[a:b], lt[a:b], defs, name, plan, layouts)
            for (t, v), (t0, v0) in zip(got, ref, strict=True):
                assert np.array_equal(t, t0[a:b]) and np.array_equal(v, v0[a:b]), topic
        assert sum(len(v) for v in layouts.values()) <= 2 * MAX_LAYOUTS


def test_design_size_limit_admits_the_benchmark_log():
    """The design bound follows the experiment reading bound (five signals in 2**27
    samples): the benchmark's R = 40 x (1 + 20) x 20 000 design is read, a larger one is
    refused before anything is computed."""
    from cubli_sysid.io.hdf5 import (
        MAX_DESIGN_SAMPLES,
        MAX_EXPERIMENT_ELEMENTS,
        _check_design_size,
    )

    assert MAX_DESIGN_SAMPLES * 5 <= MAX_EXPERIMENT_ELEMENTS < (MAX_DESIGN_SAMPLES + 1) * 5
    assert 40 * 20_000 * 21 <= MAX_DESIGN_SAMPLES

    class G(dict):  # a group without datasets: the sample bound is checked first
        name = "/design"
        file = type("F", (), {"filename": "d.h5"})()

    with pytest.raises(CubliError, match=r"R N \(P_t \+ P\)"):
        _check_design_size(G(), 20_000, 100, 1, 40)


def test_whole_process_peak_memory_is_the_childs_own():
    """benchmarks/_measure.run_processes reports each command's own peak memory, not the
    (larger) peak of the process that starts it, which Linux carries over into a forked
    child's ru_maxrss; and it still tells a large child from a small one."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from _measure import run_processes
    finally:
        sys.path.pop(0)
    big = np.ones(200 * 2**17)  # this process: 200 MiB more resident
    big += 1.0
    res = run_processes({
        "small": [sys.executable, "-S", "-c", "pass"],
        "large": [sys.executable, "-S", "-c", "b = bytearray(120 * 2**20)"],
    }, repeat=1)
    assert res["small"]["peak_rss_mib"] < 40  # python -S alone: about 10 MiB
    assert 120 < res["large"]["peak_rss_mib"] < 170
    assert big[0] == 2.0
    with pytest.raises(RuntimeError, match="boom"):
        run_processes({"bad": [sys.executable, "-c", "raise SystemExit('boom')"]}, repeat=1)
