"""Benchmark: ``estimate`` on a large experiment HDF5 log vs a bare h5py read + numpy rfft.

Run by hand: ``python benchmarks/bench_estimate_hdf5.py [--realizations 40] [--keep DIR]``;
prints one JSON object.

The log (made here, deterministically, in a temporary directory removed at the end):
fs = 1 kHz, N = 20 000 samples a period, R = 40 realizations of 1 transient + P = 20
periods, the five signals r, u, theta_h, omega_h, omega_w as float64 in the brief's
experiment layout (about 640 MiB). r is the design's random-phase multisine (100 lines,
0.05 to 5 Hz); u and the outputs are cheap linear filterings of it plus noise.

- ``whole_processes`` (issue 16): ``cubli-sysid estimate LOG -o FRF`` (the default
  ``--transient lpm``, and ``--transient skip``) and the baseline process (``python -c``:
  the same samples read with bare h5py, realization by realization, each signal
  transformed with ``numpy.fft.rfft`` over its periods, nothing else), run in turn
  ``--processes`` times, medians of wall and CPU time and of peak memory (each process's
  own ``ru_maxrss``, through a small launcher: see :func:`_measure.run_processes`).
  Goals: time <= 1.2 x and peak memory <= 1.3 x the baseline process's. A second baseline
  also transforms each whole record (the FFT the local polynomial method needs), and the
  floor process reads the samples and computes from them what the transient check or the
  LPM needs, the periods' spectra and the record's at the LPM's bins, in the one pass
  ``estimate`` uses (``period_record_bins``), nothing else: what no implementation of
  the method with these transforms can go below.
- ``project`` (in-process): :func:`cubli_sysid.workflows.estimate.estimate_logs` on the
  file (segmentation check, transient check, FRF with noise and total covariances),
  writing the FRF file; ``baseline``: the bare read + rfft in-process. Each in a fresh
  process after its imports (best of ``--repeat``); peak memory is the process's
  ``VmHWM`` minus its resident memory after imports. Target: project time <= 2 x
  baseline; project peak <= 2 x one realization's signals + the output.

``--keep DIR`` keeps (and reuses) the log.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine, run_job  # noqa: E402

FS, N, P, PT, SIGNALS = 1000.0, 20_000, 20, 1, ("r", "u", "theta_h", "omega_h", "omega_w")


def make_log(path: Path, R: int, seed: int = 0) -> dict:
    """Write the experiment file group by group (never the whole log in memory)."""
    import h5py
    from scipy.signal import lfilter

    from cubli_sysid import __version__
    from cubli_sysid.excitation.multisine import Design
    from cubli_sysid.experiment import SIGNAL_UNITS
    from cubli_sysid.io.hdf5 import EXPERIMENT_SCHEMA, SCHEMA_VERSION, write_design_group

    rng = np.random.default_rng(seed)
    lines = np.arange(1, 101)
    design = Design(fs=FS, samples_per_period=N, periods=P, transient_periods=PT,
                    lines=lines, amplitudes=np.full(lines.size, np.sqrt(2 * 0.3**2 / 100)),
                    phases=rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)
    per = design.r()
    # plausible dynamics: u a low-passed r, outputs filterings of u (stable, slow poles)
    a_u, b_u = [1.0, -0.95], [0.05 * 0.9]
    filt = {"theta_h": ([1e-3, 1e-3], [1.0, -1.98, 0.9802]),
            "omega_h": ([0.05, -0.05], [1.0, -1.98, 0.9802]),
            "omega_w": ([0.2], [1.0, -0.995])}
    with h5py.File(path, "w", track_order=True) as fh:
        fh.attrs["schema"] = EXPERIMENT_SCHEMA
        fh.attrs["schema_version"] = SCHEMA_VERSION
        fh.attrs["fs"] = FS
        fh.attrs["tool_version"] = __version__
        fh.attrs["metadata"] = json.dumps({"source": "benchmarks/bench_estimate_hdf5.py"})
        write_design_group(fh, design)
        rg = fh.create_group("realizations", track_order=True)
        for i in range(R):
            r = np.tile(per[i], P + PT)
            u = lfilter(b_u, a_u, r) + 0.01 * rng.standard_normal(r.size)
            sig = {"r": r, "u": u}
            for name, (b, a) in filt.items():
                sig[name] = lfilter(b, a, u) + 1e-3 * rng.standard_normal(r.size)
            g = rg.create_group(str(i), track_order=True)
            for name in SIGNALS:
                ds = g.create_dataset(name, data=sig[name])
                ds.attrs["unit"] = SIGNAL_UNITS[name]
    return {"realizations": R, "samples_per_period": N, "periods": P,
            "transient_periods": PT, "lines": int(lines.size), "signals": len(SIGNALS),
            "file_mib": round(path.stat().st_size / 2**20, 1),
            "one_realization_signals_mib": round(len(SIGNALS) * (P + PT) * N * 8 / 2**20, 2)}


#: The baseline process: the same samples read with bare h5py, group by group, and each
#: signal transformed with ``numpy.fft.rfft`` over its periods (nothing else).
BARE = """
import sys
import h5py
import numpy as np
acc = 0.0
with h5py.File(sys.argv[1], "r") as fh:
    rg = fh["realizations"]
    for k in rg:
        for s in {signals!r}:
            x = rg[k][s][()]
            X = np.fft.rfft(x.reshape(-1, {N}), axis=-1)
            acc += float(X[:, 1].real.sum())
            if {record}:  # the local polynomial method's FFT of the whole record too
                acc += float(np.fft.rfft(x)[1].real)
print(acc)
"""

#: The floor process of the local polynomial method: the same reads, and from the same
#: samples every kept period's spectrum at the lines and the whole record's at the LPM's bins
#: (:func:`cubli_sysid.frf.banddft.period_record_bins`, the one pass ``estimate`` makes;
#: the reference's period spectra only), nothing else (no checks, no LPM fit, no FRF, no
#: file, no command-line start-up).
FLOOR = """
import sys
import h5py
import numpy as np
from cubli_sysid.frf.banddft import period_record_bins
from cubli_sysid.frf.lpm import lpm_setup
acc = 0.0
with h5py.File(sys.argv[1], "r") as fh:
    rg = fh["realizations"]
    lines = fh["design/lines"][()]
    setup = None
    for k in rg:
        for s in {signals!r}:
            x = rg[k][s][()]
            if s == "r":  # the reference: its periods' spectra only (phase alignment)
                acc += float(np.fft.rfft(x.reshape(-1, {N}), axis=-1)[:, 1].real.sum())
                continue
            setup = setup or lpm_setup(lines, {N}, x.size // {N})
            Xp, Xr = period_record_bins(x, {N}, lines, setup.record_bins,
                                        period_from={PT})  # the kept periods'
            acc += float(Xp[:, 0].real.sum() + Xr[0, 0].real)
print(acc)
"""


def cli_script() -> str:
    """The ``cubli-sysid`` console script of this interpreter's environment (not a
    version-manager shim, whose own start-up would be measured too)."""
    import shutil

    here = Path(sys.executable).parent / "cubli-sysid"
    return str(here) if here.exists() else (shutil.which("cubli-sysid") or "cubli-sysid")


def whole_processes(log: Path, out: Path, repeat: int) -> dict:
    """``cubli-sysid estimate`` (default ``--transient lpm``, and ``skip``) against the bare
    process, whole processes in turn (:func:`_measure.run_processes`), medians.

    All run with their modules compiled beforehand (``bench_mcap.compiled_env``: one
    warm-up run of each), as an installed package's are at installation, not in every
    measured process."""
    import subprocess

    from _measure import run_processes
    from bench_mcap import compiled_env

    exe = cli_script()
    env = compiled_env(out.parent)
    cmds = {
        "project_estimate": [exe, "estimate", str(log), "-o", str(out), "--force"],
        "project_estimate_skip": [exe, "estimate", str(log), "-o", str(out), "--force",
                                  "--transient", "skip"],
        "baseline_read_rfft": [sys.executable, "-c",
                               BARE.format(signals=SIGNALS, N=N, record=False), str(log)],
        "baseline_read_rfft_record_rfft": [
            sys.executable, "-c", BARE.format(signals=SIGNALS, N=N, record=True), str(log)],
        "floor_read_period_and_record_bins": [
            sys.executable, "-c", FLOOR.format(signals=SIGNALS, N=N, PT=PT), str(log)],
    }
    for cmd in cmds.values():  # the warm-up: bytecode written to the cache
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    res = run_processes(cmds, repeat=repeat, env=env)
    base = res["baseline_read_rfft"]
    for name in ("project_estimate", "project_estimate_skip"):
        r = res[name]
        r["time_ratio_to_baseline"] = round(r["wall_s"] / base["wall_s"], 3)
        r["cpu_ratio_to_baseline"] = round(r["cpu_s"] / base["cpu_s"], 3)
        r["memory_ratio_to_baseline"] = round(r["peak_rss_mib"] / base["peak_rss_mib"], 3)
    lpm = res["project_estimate"]
    lpm["time_ratio_to_baseline_with_record_fft"] = round(
        lpm["wall_s"] / res["baseline_read_rfft_record_rfft"]["wall_s"], 3)
    floor = res["floor_read_period_and_record_bins"]
    for name in ("floor_read_period_and_record_bins", "baseline_read_rfft_record_rfft"):
        r = res[name]
        r["time_ratio_to_baseline"] = round(r["wall_s"] / base["wall_s"], 3)
        r["cpu_ratio_to_baseline"] = round(r["cpu_s"] / base["cpu_s"], 3)
    for name in ("project_estimate", "project_estimate_skip"):
        res[name]["time_ratio_to_floor"] = round(res[name]["wall_s"] / floor["wall_s"], 3)
    res["load_avg_1min_after"] = round(__import__("os").getloadavg()[0], 2)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realizations", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3, help="in-process runs (best of)")
    ap.add_argument("--processes", type=int, default=5,
                    help="rounds of the whole-process runs (medians)")
    ap.add_argument("--keep", type=Path, default=None, help="directory to keep the log in")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cubli-bench-")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        log = tmp / "large.h5"
        w = time.perf_counter()
        if log.exists() and args.keep is not None:
            info = {"realizations": args.realizations, "reused": True,
                    "file_mib": round(log.stat().st_size / 2**20, 1),
                    "one_realization_signals_mib":
                        round(len(SIGNALS) * (P + PT) * N * 8 / 2**20, 2)}
        else:
            info = make_log(log, args.realizations)
        info["write_s"] = round(time.perf_counter() - w, 2)
        out = tmp / "frf.h5"
        procs = whole_processes(log, tmp / "frf-cli.h5", args.processes)
        project = run_job(
            "import cubli_sysid.io.hdf5\nimport cubli_sysid.io.ingest\n"
            "from cubli_sysid.workflows.estimate import estimate_logs",
            f"""
            frf = estimate_logs([{str(log)!r}], output={str(out)!r}, force=True)
            RESULT = {{"lines": int(frf.lines.size), "R": frf.realizations,
                       "P": frf.periods}}
            """, repeat=args.repeat)
        baseline = run_job(
            "import h5py\nimport numpy as np",
            f"""
            acc = 0.0
            with h5py.File({str(log)!r}, "r") as fh:
                rg = fh["realizations"]
                for k in rg:
                    for s in {SIGNALS!r}:
                        x = rg[k][s][()]
                        X = np.fft.rfft(x.reshape(-1, {N}), axis=-1)
                        acc += float(X[:, 1].real.sum())
            RESULT = {{"checksum": acc}}
            """, repeat=args.repeat)
        frf_mib = round(out.stat().st_size / 2**20, 3)
        limit = 2 * info["one_realization_signals_mib"] + frf_mib
        lpm, skip = procs["project_estimate"], procs["project_estimate_skip"]
        print(json.dumps({
            "benchmark": "estimate on a large experiment HDF5 log",
            "machine": machine(), "log": info, "frf_file_mib": frf_mib,
            "whole_processes": procs,
            "whole_process_goals": {
                "time_ratio_max": 1.2, "memory_ratio_max": 1.3,
                "skip_time_ok": skip["time_ratio_to_baseline"] <= 1.2,
                "skip_memory_ok": skip["memory_ratio_to_baseline"] <= 1.3,
                "lpm_time_ok": lpm["time_ratio_to_baseline"] <= 1.2,
                "lpm_memory_ok": lpm["memory_ratio_to_baseline"] <= 1.3},
            "project": project, "baseline_h5py_read_plus_rfft": baseline,
            "time_ratio_project_over_baseline": round(project["wall_s"] / baseline["wall_s"],
                                                      3),
            "time_target_ratio": 2.0,
            "memory_limit_mib": round(limit, 2),
            "memory_ok": project["job_peak_mib"] <= limit,
            "time_ok": project["wall_s"] <= 2 * baseline["wall_s"],
        }, indent=2))
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
