"""Benchmark: a Monte Carlo study of edge experiments -- simulate, estimate, fit -- end to end.

Run by hand: ``python benchmarks/bench_mc_edge.py [--runs 100] [--repeat 3]``; prints one
JSON object.

Each of ``--runs`` experiments has its own random-phase default design
(``design_multisine(seed=...)``: R = 4, 1 + 7 periods of 500 samples at 50 Hz) and its own
simulator seed, on a plant off nominal (as ``benchmarks/mc_fit.py``); each FRF is estimated
with :func:`cubli_sysid.frf.estimator.estimate_frf` and fitted with
:func:`cubli_sysid.fit.estimator.fit_frf` (its defaults).

- ``project``: all experiments simulated at once by
  :func:`cubli_sysid.edge.simulation.simulate_edge_batch` (compiled engine), then estimated
  and fitted by ``--workers`` forked processes (default 2, the machine's cores), and with
  the fits in the one process.
- ``baseline``: the same study with one :func:`simulate_edge` call (numpy engine, the
  default) per experiment, as before the batch API.

All run in fresh processes, alternating, ``--repeat`` times each (medians): the time of
the study after the imports (for the project split into simulation and estimate + fit,
with the CPU time of its worker processes) and of the whole process (interpreter start
and imports included). The fitted parameters of project and baseline are compared, pair
by pair (the simulations differ only by the rounding of the two engines, about 1e-15;
the fits then by their own tolerance).
Target (the Monte Carlo issue): 100 experiments in <= 20 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import _WRAPPER, ENV, machine  # noqa: E402

IMPORTS = """
import time
import numpy as np
from cubli_sysid.edge import NOMINAL
from cubli_sysid.edge.simulation import simulate_edge, simulate_edge_batch
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.frf.estimator import estimate_frf
TRUE = NOMINAL.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
RUNS = {runs}
WORKERS = {workers}
SEED0 = 10_000
"""

PROJECT = """
import multiprocessing
def estimate_and_fit(i):
    r = fit_frf(estimate_frf(designs[i], sims[i].experiment.realizations))
    return [getattr(r.params, n) for n in r.free], list(r.free), bool(r.converged)
t0 = time.perf_counter()
designs = [design_multisine(seed=1 + SEED0 + i) for i in range(RUNS)]
seeds = [SEED0 + i for i in range(RUNS)]
sims = simulate_edge_batch(designs, seeds, TRUE)
t1 = time.perf_counter()
if WORKERS > 1:  # forked workers see the simulations; only the estimates come back
    with multiprocessing.get_context("fork").Pool(WORKERS) as pool:
        fits = pool.map(estimate_and_fit, range(RUNS), chunksize=4)
else:
    fits = [estimate_and_fit(i) for i in range(RUNS)]
t2 = time.perf_counter()
import resource
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
RESULT = {"simulate_s": t1 - t0, "estimate_and_fit_s": t2 - t1, "free": fits[0][1],
          "estimates": [f[0] for f in fits], "converged": sum(f[2] for f in fits),
          "workers_cpu_s": ch.ru_utime + ch.ru_stime}
"""

BASELINE = """
fits = []
for i in range(RUNS):
    design = design_multisine(seed=1 + SEED0 + i)
    sim = simulate_edge(design, TRUE, seed=SEED0 + i)
    fits.append(fit_frf(estimate_frf(design, sim.experiment.realizations)))
RESULT = {"free": list(fits[0].free),
          "estimates": [[getattr(r.params, n) for n in r.free] for r in fits],
          "converged": sum(bool(r.converged) for r in fits)}
"""


def run(body: str, runs: int, workers: int = 1) -> dict:
    """One fresh process: the study's own times (from ``_measure``'s wrapper) and the
    whole process's wall time."""
    code = _WRAPPER.format(imports=IMPORTS.format(runs=runs, workers=workers), body=body)
    w = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                         check=False)
    whole = time.perf_counter() - w
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["whole_process_s"] = whole
    return res


def summary(results: list[dict]) -> dict:
    """Medians over the runs of one configuration."""
    med = {k: float(np.median([r[k] for r in results]))
           for k in ("wall_s", "cpu_s", "whole_process_s", "job_peak_mib")}
    out = {k: round(v, 3) for k, v in med.items()}
    out["wall_s_runs"] = [round(r["wall_s"], 3) for r in results]
    for k in ("simulate_s", "estimate_and_fit_s", "workers_cpu_s"):
        if k in results[0]["result"]:
            out[k] = round(float(np.median([r["result"][k] for r in results])), 3)
    out["converged"] = results[0]["result"]["converged"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="experiments in the study")
    ap.add_argument("--repeat", type=int, default=3, help="alternating runs of each")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes that estimate and fit (the 2 cores)")
    args = ap.parse_args()
    run("simulate_edge(design_multisine(), engine='numba')", 1)  # compiled-code cache warm
    out: dict = {"benchmark": "Monte Carlo edge study: simulate, estimate, fit",
                 "machine": machine(), "experiments": args.runs, "workers": args.workers}
    proj, serial, base = [], [], []
    for _ in range(args.repeat):
        proj.append(run(PROJECT, args.runs, args.workers))
        serial.append(run(PROJECT, args.runs, 1))
        base.append(run(BASELINE, args.runs))
    out["project_batch_numba"] = summary(proj)
    out["project_batch_numba_fits_in_one_process"] = summary(serial)
    out["baseline_one_simulate_edge_per_experiment"] = summary(base)
    for key in ("project_batch_numba", "project_batch_numba_fits_in_one_process"):
        for t in ("wall_s", "whole_process_s"):
            out[f"ratio_{t[:-2]}_baseline_over_{key}"] = round(
                out["baseline_one_simulate_edge_per_experiment"][t] / out[key][t], 2)
    out["fitted_parameters"] = proj[0]["result"]["free"]
    out["max_rel_diff_fitted_parameters_project_vs_baseline"] = [  # per pair of runs
        float(np.max(np.abs(np.array(p["result"]["estimates"])
                            - np.array(q["result"]["estimates"]))
                     / np.abs(np.array(q["result"]["estimates"]))))
        for p, q in zip(proj, base, strict=True)]
    out["target_s"] = 20.0
    out["target_ok"] = out["project_batch_numba"]["whole_process_s"] <= 20.0
    out["load_avg_1min_end"] = round(__import__("os").getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
