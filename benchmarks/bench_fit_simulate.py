"""Benchmark: ``simulate`` (default and long design, real-time factor) and ``fit`` on the
default FRF, each against a baseline measured in the same run.

Run by hand: ``python benchmarks/bench_fit_simulate.py [--repeat 3]``; prints one JSON.

- ``simulate_default``: :func:`cubli_sysid.edge.simulation.simulate_edge` on the default
  design (``design_multisine()``: fs 50 Hz, R = 4, 1 + 7 periods of 500 samples, 320 s
  of excitation); ``simulate_long``: R = 8, 2 + 40 periods (3360 s). Baseline: the same
  number of samples through the *linear* sampled-data closed loop (``discretize`` +
  ``lqr_edge``, as three ``scipy.signal.lfilter`` transfer functions): the cost floor of
  a linear simulation, against which the nonlinear RK4 simulator's price is shown.
- ``simulate_default_numba``, ``simulate_long_numba``: the same with ``engine="numba"``
  (the compiled loop; its first call, which loads the compiled code, is made before the
  measurement).
- ``fit_default``: :func:`cubli_sysid.fit.fit_frf` with its defaults on the FRF that
  ``estimate_frf`` gives for the default simulation. Baseline: one evaluation of the
  model FRF and its parameter sensitivities (``frf_sampled_sensitivity``), the unit of
  work of every Gauss-Newton step; ``fit_evaluations_equivalent`` is the ratio.

Each in a fresh process (best of ``--repeat``), with its peak memory. Targets:
simulate default < 1 s, fit < 1 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine, run_job  # noqa: E402

IMPORTS = """
import numpy as np
from scipy.signal import lfilter, ss2tf
from cubli_sysid.excitation import design_multisine
from cubli_sysid.edge import NOMINAL, discretize, lqr_edge, frf_sampled_sensitivity
from cubli_sysid.edge.simulation import simulate_edge
from cubli_sysid.frf.estimator import estimate_frf
import cubli_sysid.fit as fitmod
"""

LONG = "design_multisine(realizations=8, periods=40, transient_periods=2)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rep = args.repeat
    out: dict = {"benchmark": "simulate and fit", "machine": machine()}
    for name, expr in (("default", "design_multisine()"), ("long", LONG)):
        sim = run_job(IMPORTS + f"d = {expr}\n", """
            res = simulate_edge(d, seed=0)
            RESULT = {"excitation_s": d.duration, "samples": d.realizations
                      * d.samples_per_realization}
            """, repeat=rep)
        base = run_job(IMPORTS + f"d = {expr}\n", """
            dm = discretize(NOMINAL, d.fs, NOMINAL.tau)
            assert dm.d == 0
            K = lqr_edge(NOMINAL, d.fs).K.reshape(1, 3)
            # closed loop with the fractional delay: state (x, u[k-1]), u = r - K x
            A = np.block([[dm.A_d - dm.B_0[:, None] @ K, dm.B_1[:, None]],
                          [-K, np.zeros((1, 1))]])
            B = np.concatenate([dm.B_0, [1.0]])[:, None]
            n = d.realizations * d.samples_per_realization
            r = np.random.default_rng(0).standard_normal(n)
            ys = [lfilter(*(c.ravel() for c in ss2tf(A, B, np.eye(4)[i:i + 1], [[0.0]])), r)
                  for i in range(3)]
            RESULT = {"steps": n}
            """, repeat=rep)
        # the compiled engine, its code loaded and the LQR gain kept by a first call
        fast = run_job(IMPORTS + f"d = {expr}\nsimulate_edge(d, seed=1, engine='numba')\n", """
            res = simulate_edge(d, seed=0, engine="numba")
            RESULT = {"excitation_s": d.duration}
            """, repeat=rep)
        out[f"simulate_{name}"] = {
            **sim, "real_time_factor": round(sim["result"]["excitation_s"] / sim["wall_s"],
                                             1)}
        out[f"simulate_{name}_numba"] = {
            **fast, "real_time_factor": round(fast["result"]["excitation_s"] / fast["wall_s"],
                                              1)}
        out[f"baseline_linear_loop_{name}"] = base
        out[f"ratio_simulate_over_linear_loop_{name}"] = round(sim["wall_s"] / base["wall_s"],
                                                               3)
        out[f"ratio_simulate_numba_over_linear_loop_{name}"] = round(
            fast["wall_s"] / base["wall_s"], 3)
    prep = IMPORTS + """
d = design_multisine()
frf = estimate_frf(d, simulate_edge(d, seed=0).experiment.realizations)
"""
    fit = run_job(prep, """
        res = fitmod.fit_frf(frf)
        RESULT = {"converged": bool(res.converged), "cost": float(res.cost),
                  "expected_cost": float(res.expected_cost)}
        """, repeat=rep)
    one = run_job(prep, """
        names = ("C_w", "Theta", "Theta_w", "l_h")
        for _ in range(20):
            frf_sampled_sensitivity(NOMINAL, frf.f, frf.fs, names)
        RESULT = {"evaluations": 20}
        """, repeat=rep)
    per_eval = one["wall_s"] / 20
    out["fit_default"] = fit
    out["baseline_one_model_and_jacobian_evaluation_s"] = round(per_eval, 6)
    out["fit_evaluations_equivalent"] = round(fit["wall_s"] / per_eval, 1)
    out["targets"] = {"simulate_default_s": 1.0, "fit_s": 1.0,
                      "simulate_ok": out["simulate_default"]["wall_s"] < 1.0,
                      "fit_ok": fit["wall_s"] < 1.0}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
