"""Benchmark of ``cubli-sysid simulate``: speed, integrator accuracy, and the FRF picture.

Run by hand: ``python benchmarks/bench_simulate.py [--seeds 8]``; prints one JSON object.

- ``speed``: wall and CPU time of :func:`simulate_edge` (best of 3, one thread) for the
  default design (R = 4, 1 + 7 periods of 500 samples at 50 Hz) and a long design
  (R = 8, 2 + 20 periods), with the real-time factor (simulated excitation seconds per
  wall second); time to write the default result as HDF5 and as ROS 2 MCAP.
- ``integrator``: largest one-sample error relative to ``solve_ivp`` (DOP853, rtol 1e-12)
  for 1, 2, 4 Runge-Kutta sub-steps, friction on.
- ``picture``: over several seeds on the default design and default settings (and
  without friction), per output the median SNR ``|G|^2 / var_total`` [dB], the total over
  noise variance averaged over the 10 lowest lines [dB], and the median of
  ``|G - G_model|^2 / var_total`` (estimator: :func:`cubli_sysid.frf.estimator.estimate_frf`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from cubli_sysid.edge.model import frf_sampled, rhs
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import SimSettings, integrate_piecewise_constant, simulate_edge
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.workflows.simulate import write_sim_result


def flat_design(R: int, P: int, Pt: int, seed: int = 1) -> Design:
    """0.1..5 Hz by 0.1 Hz at 50 Hz, 0.15 A rms, random phases."""
    lines = np.arange(1, 51)
    amp = np.full(lines.size, np.sqrt(2 * 0.15**2 / lines.size))
    rng = np.random.default_rng(seed)
    return Design(fs=50.0, samples_per_period=500, periods=P, transient_periods=Pt,
                  lines=lines, amplitudes=amp, phases=rng.uniform(0, 2 * np.pi, (R, lines.size)))


def timed(fn, repeat: int = 3) -> tuple[float, float]:
    best_wall = best_cpu = float("inf")
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best_wall = min(best_wall, time.perf_counter() - w)
        best_cpu = min(best_cpu, time.process_time() - c)
    return best_wall, best_cpu


def speed() -> dict:
    out = {}
    for name, design in (("default", flat_design(4, 7, 1)), ("long", flat_design(8, 20, 2))):
        wall, cpu = timed(lambda d=design: simulate_edge(d, seed=0))
        out[name] = {
            "realizations": design.realizations,
            "periods": design.periods + design.transient_periods,
            "samples_per_period": design.samples_per_period,
            "excitation_s": design.duration,
            "wall_s": round(wall, 4),
            "cpu_s": round(cpu, 4),
            "real_time_factor": round(design.duration / wall, 1),
        }
    res = simulate_edge(flat_design(4, 7, 1), seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        for ext in ("h5", "mcap"):
            path = Path(tmp) / f"e.{ext}"
            w = time.perf_counter()
            write_sim_result(path, res, force=True)
            out[f"write_{ext}_s"] = round(time.perf_counter() - w, 3)
            out[f"{ext}_bytes"] = path.stat().st_size
    return out


def integrator() -> dict:
    p = NOMINAL.replace(C_c=1e-3)
    rng = np.random.default_rng(0)
    n = 40
    X0 = np.vstack([rng.normal(0, 0.02, n), rng.normal(0, 0.3, n), rng.normal(0, 0.5, n)])
    cur = rng.normal(0, 0.5, (1, n))
    ref = np.empty((3, n))
    for j in range(n):
        sol = solve_ivp(lambda t, y, i=cur[0, j]: rhs(y, i, p, friction_eps=0.5), (0, 0.02),
                        X0[:, j], method="DOP853", rtol=1e-12, atol=1e-14)
        ref[:, j] = sol.y[:, -1]
    scale = np.abs(ref).max(axis=1)
    out = {}
    for m in (1, 2, 4):
        x = integrate_piecewise_constant(p, X0, cur, 50.0, friction_eps=0.5, substeps=m)[1]
        out[f"substeps_{m}"] = (np.abs(x - ref).max(axis=1) / scale).tolist()
    return out


def picture(seeds: int) -> dict:
    from cubli_sysid.frf.estimator import estimate_frf

    design = flat_design(4, 7, 1)
    result = {}
    for label, settings in (("default", SimSettings()), ("no_friction", SimSettings(coulomb=0))):
        snr, ratio, err, frfs = [], [], [], []
        for seed in range(seeds):
            sim = simulate_edge(design, settings=settings, seed=seed)
            frf = estimate_frf(design, sim.experiment.realizations)
            G0 = frf_sampled(sim.plant, design.f, design.fs)
            G, vt, vn = frf.G[:, 0], frf.var_total[:, 0], frf.var_noise[:, 0]
            snr.append(np.median(10 * np.log10(np.abs(G) ** 2 / vt), axis=1))
            ratio.append(np.mean(10 * np.log10(vt / vn)[:, :10], axis=1))
            err.append(np.median(np.abs(G - G0) ** 2 / vt, axis=1))
            frfs.append(frf)
        result[label] = {
            "outputs": list(frf.outputs),
            "median_snr_db": np.round(np.mean(snr, 0), 2).tolist(),
            "total_over_noise_low_lines_db": np.round(np.mean(ratio, 0), 2).tolist(),
            "total_over_noise_low_lines_db_min_over_seeds": np.round(np.min(ratio, 0),
                                                                      2).tolist(),
            "median_err2_over_var_total": np.round(np.mean(err, 0), 3).tolist(),
            "seeds": seeds,
            **_equivalent_viscous(frfs, design),
        }
    return result


def _equivalent_viscous(frfs, design) -> dict:
    """The C_w that brings the linear model closest to the measured FRFs (the friction's
    best linear approximation is extra viscous damping of the wheel)."""
    from scipy.optimize import minimize_scalar

    def cost(log_cw: float) -> float:
        G0 = frf_sampled(NOMINAL.replace(C_w=float(np.exp(log_cw))), design.f, design.fs)
        return float(np.mean([np.abs(f.G[:, 0] - G0) ** 2 / f.var_total[:, 0] for f in frfs]))

    opt = minimize_scalar(cost, bounds=(np.log(1e-6), np.log(1e-1)), method="bounded")
    cw = float(np.exp(opt.x))
    G0 = frf_sampled(NOMINAL.replace(C_w=cw), design.f, design.fs)
    med = np.mean([np.median(np.abs(f.G[:, 0] - G0) ** 2 / f.var_total[:, 0], axis=1)
                   for f in frfs], 0)
    return {"equivalent_C_w": cw,
            "median_err2_over_var_total_at_equivalent_C_w": np.round(med, 3).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    print(json.dumps({"speed": speed(), "integrator": integrator(),
                      "picture": picture(args.seeds)}, indent=2))


if __name__ == "__main__":
    main()
