"""Benchmark of ``cubli-sysid simulate``: speed, integrator accuracy, and the FRF picture.

Run by hand: ``python benchmarks/bench_simulate.py [--seeds 8]``; prints one JSON object.

- ``speed``: in-process wall and CPU time of :func:`simulate_edge` on the default design
  (``design_multisine()``: R = 4, 1 + 7 periods of 500 samples at 50 Hz, 320 s of
  excitation) and a long one (R = 8, 2 + 20 periods), the compiled engine
  (``engine="numba"``) against the numpy reference engine (today's default), alternating
  runs, medians, with the real-time factor (simulated excitation seconds per wall
  second) and the ratio; the first call of each in a fresh process (imports of numpy,
  numba, the compiled-code cache); time to write the default result as HDF5 and MCAP.
- ``batch``: :func:`simulate_edge_batch` of ``--runs`` default-design experiments (new
  random phases each, as a Monte Carlo study does) with both engines, against the
  baseline of one :func:`simulate_edge` (numpy) call per experiment; alternating rounds,
  medians; the largest difference of the batch's states from the baseline's.
- ``integrator``: largest one-sample error relative to ``solve_ivp`` (DOP853, rtol 1e-12)
  for 1, 2, 4 Runge-Kutta sub-steps, friction on.
- ``picture``: over several seeds on the default design and default settings (and
  without friction), per output the median SNR ``|G|^2 / var_total`` [dB], the total over
  noise variance averaged over the 10 lowest lines [dB], and the median of
  ``|G - G_model|^2 / var_total`` (estimator: :func:`cubli_sysid.frf.estimator.estimate_frf`).
- ``corner``: the default corner experiment (``design --inputs 3``: R = 4 x 3 experiments
  of 1 + 7 periods of 500 samples, 48,000 samples, 960 s; the command's 2 deg initial
  offset): in-process :func:`simulate_corner` with ``engine="numba"`` against the numpy
  reference, alternating runs, medians, real-time factors, ratio and the largest
  difference of every logged and true signal; the first call in a fresh process; the
  whole process ``cubli-sysid simulate --mode corner`` with ``--engine numba`` and
  ``--engine numpy``, and the edge command's two engines, alternating, medians;
  :func:`simulate_corner_batch` of ``--corner-runs`` experiments against one
  :func:`simulate_corner` (numba) call per experiment.

``--parts`` chooses the sections (default all; ``--parts corner`` takes about 8 minutes,
most of it the numpy reference).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from cubli_sysid.corner.simulation import CornerSettings, simulate_corner, simulate_corner_batch
from cubli_sysid.edge.model import frf_sampled, rhs
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import (
    ENGINES,
    SimSettings,
    integrate_piecewise_constant,
    simulate_edge,
    simulate_edge_batch,
)
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.workflows.simulate import write_sim_result

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import ENV, machine, run_job, run_processes  # noqa: E402


def flat_design(R: int, P: int, Pt: int, seed: int = 1) -> Design:
    """0.1..5 Hz by 0.1 Hz at 50 Hz, 0.15 A rms, random phases."""
    lines = np.arange(1, 51)
    amp = np.full(lines.size, np.sqrt(2 * 0.15**2 / lines.size))
    rng = np.random.default_rng(seed)
    return Design(fs=50.0, samples_per_period=500, periods=P, transient_periods=Pt,
                  lines=lines, amplitudes=amp, phases=rng.uniform(0, 2 * np.pi, (R, lines.size)))


def alternating(jobs: dict, rounds: int) -> dict:
    """Run each job once per round, in turn; median and best wall and CPU time [s].

    A job is ``(fn, inner)``: one measurement is the mean over ``inner`` calls."""
    times: dict = {k: [] for k in jobs}
    for _ in range(rounds):
        for key, (fn, inner) in jobs.items():
            w, c = time.perf_counter(), time.process_time()
            for _ in range(inner):
                fn()
            times[key].append(((time.perf_counter() - w) / inner,
                               (time.process_time() - c) / inner))
    out = {}
    for key, t in times.items():
        wall, cpu = np.array(t).T
        out[key] = {"wall_s": float(np.median(wall)), "cpu_s": float(np.median(cpu)),
                    "best_wall_s": float(wall.min()), "runs": rounds,
                    "calls_per_run": jobs[key][1]}
    return out


FRESH = """
from cubli_sysid.edge.simulation import simulate_edge
from cubli_sysid.excitation.design import design_multisine
d = design_multisine()
"""


def speed(rounds: int) -> dict:
    """In-process speed of both engines on the default and a long design."""
    out: dict = {"load_avg_1min_start": round(os.getloadavg()[0], 2)}
    designs = (("default", design_multisine()),
               ("long", design_multisine(realizations=8, periods=20, transient_periods=2)))
    for name, design in designs:
        jobs = {e: (lambda d=design, e=e: simulate_edge(d, seed=0, engine=e),
                    1 if e == "numpy" else 10) for e in ENGINES}
        for fn, _ in jobs.values():
            fn()  # warm: compiled code loaded, LQR gain kept
        t = alternating(jobs, rounds)
        for e in ENGINES:
            t[e]["real_time_factor"] = round(design.duration / t[e]["wall_s"], 1)
        out[name] = {
            "realizations": design.realizations,
            "periods": design.periods + design.transient_periods,
            "samples_per_period": design.samples_per_period,
            "excitation_s": design.duration,
            "project_numba": t["numba"],
            "baseline_numpy": t["numpy"],
            "ratio_wall_numpy_over_numba": round(t["numpy"]["wall_s"] / t["numba"]["wall_s"], 1),
        }
    out["default"]["target_real_time_factor"] = 10_000
    out["default"]["target_ok"] = out["default"]["project_numba"]["real_time_factor"] >= 10_000
    out["first_call_in_fresh_process"] = {
        e: run_job(FRESH, f"simulate_edge(d, seed=0, engine={e!r})", repeat=3)["wall_s"]
        for e in ENGINES}
    res = simulate_edge(design_multisine(), seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        for ext in ("h5", "mcap"):
            path = Path(tmp) / f"e.{ext}"
            w = time.perf_counter()
            write_sim_result(path, res, force=True)
            out[f"write_{ext}_s"] = round(time.perf_counter() - w, 3)
            out[f"{ext}_bytes"] = path.stat().st_size
    return out


def batch(runs: int, rounds: int) -> dict:
    """Throughput of :func:`simulate_edge_batch` against one call per experiment."""
    designs = [design_multisine(seed=1 + i) for i in range(runs)]
    seeds = list(range(1000, 1000 + runs))
    simulate_edge_batch(designs[:2], seeds[:2])  # warm
    kept: dict = {}

    def loop() -> None:
        kept["baseline"] = [simulate_edge(d, seed=s) for d, s in zip(designs, seeds, strict=True)]

    def batched(engine: str) -> None:
        kept[engine] = simulate_edge_batch(designs, seeds, engine=engine)

    t = alternating({"baseline": (loop, 1), "numba": (lambda: batched("numba"), 1),
                     "numpy": (lambda: batched("numpy"), 1)}, rounds)
    excitation = sum(d.duration for d in designs)
    out: dict = {"experiments": runs, "excitation_s": excitation}
    for key, label in (("numba", "project_numba"), ("numpy", "project_numpy"),
                       ("baseline", "baseline_one_simulate_edge_per_experiment")):
        t[key]["real_time_factor"] = round(excitation / t[key]["wall_s"], 1)
        t[key]["experiments_per_s"] = round(runs / t[key]["wall_s"], 1)
        out[label] = t[key]
    for key in ("numba", "numpy"):
        out[f"ratio_wall_baseline_over_{key}"] = round(t["baseline"]["wall_s"]
                                                       / t[key]["wall_s"], 1)
        out[f"max_rel_state_diff_{key}_vs_baseline"] = float(max(
            np.max(np.abs(a.states - b.states)) / np.max(np.abs(b.states))
            for a, b in zip(kept[key], kept["baseline"], strict=True)))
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


FRESH_CORNER = """
from cubli_sysid.corner.simulation import CornerSettings, simulate_corner
from cubli_sysid.excitation.orthogonal import design_orthogonal
d = design_orthogonal(3)
"""

#: The corner run of ``cubli-sysid simulate --mode corner DESIGN3`` (its 2 deg offset).
CORNER_SETTINGS = CornerSettings(initial_offset_deg=(2.0, 0.0))


def _corner_diff(ref, got) -> dict:
    """Largest difference of every logged and true signal, relative to its largest value."""
    out = {}
    for group in ("realizations", "truth"):
        a_segs, b_segs = getattr(ref, group), getattr(got, group)
        for name in a_segs[0]:
            a = np.concatenate([s[name] for s in a_segs])
            b = np.concatenate([s[name] for s in b_segs])
            scale = np.max(np.abs(a)) or 1.0
            out[f"{group[:5]}.{name}"] = float(np.max(np.abs(b - a)) / scale)
    return {"max_rel_diff": max(out.values()), "per_signal": out}


def corner(rounds: int, runs: int) -> dict:
    """The default corner experiment: engines in-process, whole processes, the batch."""
    design = design_orthogonal(3)
    n = 3 * design.realizations * design.samples_per_experiment
    out: dict = {"load_avg_1min_start": round(os.getloadavg()[0], 2), "samples": int(n),
                 "simulated_s": n / design.fs}
    # whole processes first, while this process is small (a child's ru_maxrss starts
    # from its parent's)
    out["whole_process"] = _corner_processes(rounds)
    kept: dict = {}

    def run(engine: str) -> None:
        kept[engine] = simulate_corner(design=design, settings=CORNER_SETTINGS, seed=0,
                                       engine=engine)

    run("numba")  # warm: compiled code loaded
    t = alternating({"numba": (lambda: run("numba"), 1), "numpy": (lambda: run("numpy"), 1)},
                    rounds)
    for e in ("numba", "numpy"):
        t[e]["real_time_factor"] = round(n / design.fs / t[e]["wall_s"], 1)
    out["in_process"] = {
        "project_numba": t["numba"], "baseline_numpy": t["numpy"],
        "ratio_wall_numpy_over_numba": round(t["numpy"]["wall_s"] / t["numba"]["wall_s"], 1),
        "target_wall_s": 2.0, "target_ok": t["numba"]["wall_s"] <= 2.0,
        "engines_differ": _corner_diff(kept["numpy"], kept["numba"]),
    }
    out["first_call_in_fresh_process"] = run_job(
        FRESH_CORNER, "simulate_corner(design=d, settings=CornerSettings(initial_offset_deg="
        "(2.0, 0.0)), engine='numba')", repeat=3)["wall_s"]
    out["batch"] = _corner_batch(runs)
    out["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    return out


def _corner_processes(rounds: int) -> dict:
    """``cubli-sysid simulate`` whole processes, both modes, both engines, alternating."""
    cmd = [sys.executable, "-m", "cubli_sysid"]
    with tempfile.TemporaryDirectory() as tmp:
        d1, d3 = str(Path(tmp) / "d1.h5"), str(Path(tmp) / "d3.h5")
        for args in (["design", "-o", d1], ["design", "--inputs", "3", "-o", d3]):
            subprocess.run(cmd + args, check=True, capture_output=True, env=ENV)
        jobs = {}
        for mode in ("corner", "edge"):
            for e in ("numba", "numpy"):
                where = ["--mode", "corner", d3] if mode == "corner" else [d1]
                jobs[f"{mode}_{e}"] = cmd + ["simulate", *where, "-o",
                                             str(Path(tmp) / f"{mode}-{e}.h5"),
                                             "--engine", e, "--force"]
        t = run_processes(jobs, repeat=rounds)
    return {
        "corner_numba_project": t["corner_numba"], "corner_numpy_baseline": t["corner_numpy"],
        "corner_ratio_wall_numpy_over_numba": round(t["corner_numpy"]["wall_s"]
                                                    / t["corner_numba"]["wall_s"], 1),
        "edge_numba": t["edge_numba"], "edge_numpy": t["edge_numpy"],
        "edge_ratio_wall_numpy_over_numba": round(t["edge_numpy"]["wall_s"]
                                                  / t["edge_numba"]["wall_s"], 2),
    }


def _corner_batch(runs: int) -> dict:
    """:func:`simulate_corner_batch` (new phases per experiment) against one call each."""
    designs = [design_orthogonal(3, seed=1 + i) for i in range(runs)]
    seeds = list(range(1000, 1000 + runs))
    kept: dict = {}

    def loop() -> None:
        kept["one"] = [simulate_corner(design=d, settings=CORNER_SETTINGS, seed=s,
                                       engine="numba")
                       for d, s in zip(designs, seeds, strict=True)]

    def batched() -> None:
        kept["batch"] = simulate_corner_batch(designs, seeds, settings=CORNER_SETTINGS)

    t = alternating({"batch": (batched, 1), "one": (loop, 1)}, 3)
    same = all(np.array_equal(a.realizations[j][k], b.realizations[j][k])
               for a, b in zip(kept["one"], kept["batch"], strict=True)
               for j in range(len(a.realizations)) for k in a.realizations[j])
    return {"experiments": runs, "threads": os.cpu_count(),
            "project_batch_numba": t["batch"],
            "baseline_one_simulate_corner_numba_per_experiment": t["one"],
            "ratio_wall": round(t["one"]["wall_s"] / t["batch"]["wall_s"], 2),
            "experiments_per_s": round(runs / t["batch"]["wall_s"], 2),
            "bit_identical_to_one_at_a_time": same}


PARTS = ("speed", "batch", "integrator", "picture", "corner")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8, help="seeds of the FRF picture")
    ap.add_argument("--rounds", type=int, default=7, help="alternating runs per figure")
    ap.add_argument("--runs", type=int, default=100, help="experiments of the batch")
    ap.add_argument("--batch-rounds", type=int, default=3, help="alternating batch runs")
    ap.add_argument("--corner-rounds", type=int, default=5,
                    help="alternating runs of the corner figures (in-process and processes)")
    ap.add_argument("--corner-runs", type=int, default=10, help="experiments of the corner batch")
    ap.add_argument("--parts", default=",".join(PARTS),
                    help=f"comma-separated sections of {', '.join(PARTS)} (default all)")
    args = ap.parse_args()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = set(parts) - set(PARTS)
    if unknown:
        ap.error(f"unknown part(s) {', '.join(sorted(unknown))}")
    jobs = {"speed": lambda: speed(args.rounds),
            "batch": lambda: batch(args.runs, args.batch_rounds),
            "integrator": integrator, "picture": lambda: picture(args.seeds),
            "corner": lambda: corner(args.corner_rounds, args.corner_runs)}
    result = {"machine": machine()}
    for part in PARTS:
        if part in parts:
            result[part] = jobs[part]()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
