"""Monte Carlo check of `cubli-sysid design --optimize`: predicted against empirical std.

The workflow a user follows, in memory:

1. a pilot experiment with the flat default design on the true plant (off nominal, as
   ``benchmarks/mc_fit.py``), estimated and fitted: its fit is the prior, its FRF the
   noise level (what ``--prior fit.json --noise-frf frf.h5`` read);
2. :func:`cubli_sysid.fit.design_optimal.optimal_design` for ``--criterion`` /
   ``--target``: the predicted std of every free parameter for the optimized design and for
   the flat design at the same rms of r;
3. ``--runs`` experiments of each design on the true plant
   (:func:`~cubli_sysid.edge.simulation.simulate_edge_batch`, compiled engine), each
   estimated (:func:`~cubli_sysid.frf.estimator.estimate_frf`) and fitted
   (:func:`~cubli_sysid.fit.estimator.fit_frf`) with their defaults. Run ``i`` of both
   designs has the same simulator seed and the same phase seed (common random numbers:
   the two designs differ only by their amplitudes), and the phases are new every run.

Prints JSON: per free parameter the predicted std of both designs and their ratio, the
empirical std of both and their ratio (with a 90 % bootstrap interval over the runs), and
``ratio_check = empirical ratio / predicted ratio`` (target 1 +- 0.15 for the targeted
parameters; every free one for D and A), and the bias of both designs over their empirical
std (with wheel friction the fitted C_w is the best linear approximation's damping, so its
bias against the plant's viscous C_w is expected).

Run by hand::

    python benchmarks/mc_design_optimize.py --target Theta_w,l_h     # 200 runs each
    python benchmarks/mc_design_optimize.py --criterion D --runs 100
    python benchmarks/mc_design_optimize.py --target C_w --coulomb 0  # linear plant

``--corner`` checks ``design --optimize --inputs 3`` the same way, through the commands'
workflows: a pilot flat corner experiment (``design --inputs 3``, ``simulate --mode
corner`` on the nominal plant with the simulator's default settings, ``estimate``, ``fit``)
gives the prior and the noise level; :func:`~cubli_sysid.fit.design_optimal3d.optimal_design3d`
the optimized design and its flat comparison (same phases, same rms per wheel), both
written as design files; then ``cubli-sysid montecarlo`` (:func:`run_study`, the local Dask
cluster) of each with the same study seed (the same noise in run i of both). ``--keep DIR``
keeps the design and study files (``cubli-sysid report DIR/study-optimized.h5`` shows the
predicted beside the Monte Carlo std)::

    python benchmarks/mc_design_optimize.py --corner --target c_1,c_2,c_3 --runs 100
    python benchmarks/mc_design_optimize.py --corner --target c_1,c_2,c_3 --floor 0.01
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # tiny matrices: threads only cost
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from cubli_sysid.edge import NOMINAL  # noqa: E402
from cubli_sysid.edge.plant import EDGE_MODEL  # noqa: E402
from cubli_sysid.edge.simulation import SimSettings, simulate_edge_batch  # noqa: E402
from cubli_sysid.excitation.design import design_multisine  # noqa: E402
from cubli_sysid.fit.design_optimal import noise_from_frf, optimal_design  # noqa: E402
from cubli_sysid.fit.estimator import fit_frf  # noqa: E402
from cubli_sysid.frf.estimator import estimate_frf  # noqa: E402

#: The simulated plant: off nominal by -8 % to +40 % (as benchmarks/mc_fit.py).
TRUE = NOMINAL.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)

_JOBS: list = []  # (design, experiment) pairs the forked workers estimate and fit


def _estimate_and_fit(i: int) -> list[float]:
    design, exp = _JOBS[i]
    r = fit_frf(estimate_frf(design, exp.realizations), n_starts=1)
    return [getattr(r.params, n) for n in r.free] + [float(r.converged)]


def _study(amplitudes: np.ndarray, f: np.ndarray, runs: int, seed0: int,
           settings: SimSettings, workers: int, chunk: int = 25) -> np.ndarray:
    """Estimates (runs, n + 1) of ``runs`` experiments of the design of ``amplitudes``."""
    out = []
    for lo in range(0, runs, chunk):
        idx = range(lo, min(lo + chunk, runs))
        designs = [design_multisine(seed=seed0 + 1 + i, amplitude_spectrum=(f, amplitudes))
                   for i in idx]
        sims = simulate_edge_batch(designs, [seed0 + i for i in idx], TRUE, settings=settings)
        _JOBS[:] = [(d, s.experiment) for d, s in zip(designs, sims, strict=True)]
        if workers > 1:
            with multiprocessing.get_context("fork").Pool(workers) as pool:
                out += pool.map(_estimate_and_fit, range(len(_JOBS)), chunksize=2)
        else:
            out += [_estimate_and_fit(j) for j in range(len(_JOBS))]
    return np.array(out)


def _boot_ratio(a: np.ndarray, b: np.ndarray, n_boot: int = 2000, seed: int = 1) -> list:
    """90 % bootstrap interval of ``std(a) / std(b)`` per column, resampling run pairs."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.shape[0], size=(n_boot, a.shape[0]))
    ratios = np.array([a[i].std(0, ddof=1) / b[i].std(0, ddof=1) for i in idx])
    return np.percentile(ratios, [5, 95], axis=0).T.tolist()


def _corner_pilot(seed: int) -> tuple:
    """The pilot corner experiment: its fit (the prior) and its FRF (the noise level)."""
    from cubli_sysid.corner.design import CornerDesign
    from cubli_sysid.corner.params import NOMINAL3D
    from cubli_sysid.corner.plant import CORNER_MODEL
    from cubli_sysid.corner.simulation import simulate_corner
    from cubli_sysid.excitation.orthogonal import design_orthogonal
    from cubli_sysid.io.corner_ingest import CornerExperiments, estimate_corner_frf

    d = CornerDesign.of(design_orthogonal(3, seed=seed))
    sim = simulate_corner(NOMINAL3D, d, seed=seed, engine="numba")
    exps = [[{} for _ in range(3)] for _ in range(d.realizations)]
    for info, sig in zip(sim.info, sim.realizations, strict=True):
        exps[info["realization"]][info["experiment"]] = sig
    frf = estimate_corner_frf(CornerExperiments(d, exps, {}), outputs=CORNER_MODEL.outputs)
    return fit_frf(frf, model=CORNER_MODEL), frf


def corner_main(args: argparse.Namespace) -> None:
    """The ``--corner`` check (module docstring)."""
    import tempfile
    from pathlib import Path

    from cubli_sysid.corner.plant import CORNER_MODEL
    from cubli_sysid.fit.design_optimal3d import (
        DEFAULT_FLOOR3D,
        noise_from_frf3d,
        optimal_design3d,
    )
    from cubli_sysid.io.design3d import write_design3d
    from cubli_sysid.workflows.montecarlo import run_study

    targets = tuple(t for t in args.target.split(",") if t)
    criterion = "targets" if targets else args.criterion
    t0 = time.perf_counter()
    prior_fit, frf = _corner_pilot(7)
    floor = DEFAULT_FLOOR3D if args.floor is None else args.floor
    opt = optimal_design3d(CORNER_MODEL, prior_fit.params, prior_fit.free,
                           noise_from_frf3d(frf), criterion, targets, floor=floor,
                           seed=args.seed)
    keep = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mc-design3d-"))
    keep.mkdir(parents=True, exist_ok=True)
    est, studies = {}, {}
    for name, design in (("optimized", opt.design), ("flat", opt.flat)):
        path = write_design3d(keep / f"design-{name}.h5", design, force=True)
        res = run_study(path, keep / f"study-{name}.h5", workers=args.workers, force=True,
                        runs=args.runs, seed=args.seed)
        ok = res.study.runs.status == 1
        est[name] = res.study.runs.estimate[ok]
        studies[name] = {"runs_done": int(ok.sum()), "seconds": round(res.seconds, 1)}
    n = min(len(est["optimized"]), len(est["flat"]))
    est_o, est_f = est["optimized"][:n], est["flat"][:n]
    emp_o, emp_f = est_o.std(0, ddof=1), est_f.std(0, ddof=1)
    ci = _boot_ratio(est_o, est_f)
    free = opt.info.names
    checked = targets if targets else free
    params = {}
    for j, p in enumerate(free):
        pred = float(opt.std[j] / opt.std_flat[j])
        emp = float(emp_o[j] / emp_f[j])
        params[p] = {
            "predicted_ratio": round(pred, 4), "empirical_ratio": round(emp, 4),
            "empirical_ratio_90ci": [round(v, 4) for v in ci[j]],
            "ratio_check": round(emp / pred, 4),
            "ratio_check_ok": bool(abs(emp / pred - 1) <= 0.15) if p in checked else None,
            "empirical_over_predicted_optimized": round(float(emp_o[j] / opt.std[j]), 4),
            "empirical_over_predicted_flat": round(float(emp_f[j] / opt.std_flat[j]), 4),
        }
    power = 0.5 * opt.design.amplitudes**2
    print(json.dumps({
        "benchmark": "design --optimize --inputs 3: predicted vs Monte Carlo std ratio",
        "criterion": criterion, "targets": list(targets), "free": list(free),
        "floor": floor, "runs_per_design": args.runs, "studies": studies,
        "files": str(keep) if args.keep else None,
        "rms_r_per_wheel": np.sqrt(power.sum(1)).round(6).tolist(),
        "rms_current_optimized": opt.info.current_rms(power).round(6).tolist(),
        "rms_current_flat": opt.info.current_rms(0.5 * opt.flat.amplitudes**2).round(6).tolist(),
        "parameters": params,
        "all_checked_ok": all(params[p]["ratio_check_ok"] for p in checked),
        "seconds": round(time.perf_counter() - t0, 1),
    }, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="experiments per design")
    ap.add_argument("--criterion", default="D", help="D or A (ignored with --target)")
    ap.add_argument("--target", default="", help="comma-separated targeted parameters")
    ap.add_argument("--coulomb", type=float, default=None,
                    help="wheel Coulomb torque [N m] (default: the simulator's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--corner", action="store_true",
                    help="check design --optimize --inputs 3 (module docstring)")
    ap.add_argument("--floor", type=float, default=None,
                    help="--corner: smallest line power, fraction of the flat design's "
                    "(default DEFAULT_FLOOR3D, 0.1)")
    ap.add_argument("--keep", default="", help="--corner: directory for the design and "
                    "study files (default a temporary one)")
    args = ap.parse_args()
    if args.corner:
        corner_main(args)
        return
    settings = SimSettings() if args.coulomb is None else SimSettings(coulomb=args.coulomb)
    targets = tuple(t for t in args.target.split(",") if t)
    criterion = "targets" if targets else args.criterion
    t0 = time.perf_counter()

    pilot = design_multisine(seed=7)
    sim = simulate_edge_batch([pilot], [7], TRUE, settings=settings)[0]
    frf = estimate_frf(pilot, sim.experiment.realizations)
    prior_fit = fit_frf(frf)
    noise = noise_from_frf(frf)
    opt = optimal_design(EDGE_MODEL, prior_fit.params, prior_fit.free, noise,
                         criterion=criterion, targets=targets)
    free = opt.info.names
    amps_opt, amps_flat = opt.design.amplitudes, opt.flat.amplitudes
    f = opt.design.f
    est_o = _study(amps_opt, f, args.runs, args.seed, settings, args.workers)
    est_f = _study(amps_flat, f, args.runs, args.seed, settings, args.workers)
    emp_o, emp_f = est_o[:, :-1].std(0, ddof=1), est_f[:, :-1].std(0, ddof=1)
    ci = _boot_ratio(est_o[:, :-1], est_f[:, :-1])
    checked = targets if targets else free
    params = {}
    for j, n in enumerate(free):
        pred = float(opt.std[j] / opt.std_flat[j])
        emp = float(emp_o[j] / emp_f[j])
        params[n] = {
            "predicted_std_optimized": float(opt.std[j]), "predicted_std_flat":
            float(opt.std_flat[j]), "predicted_ratio": round(pred, 4),
            "empirical_std_optimized": float(emp_o[j]), "empirical_std_flat": float(emp_f[j]),
            "empirical_ratio": round(emp, 4), "empirical_ratio_90ci": [round(v, 4) for v in ci[j]],
            "ratio_check": round(emp / pred, 4),
            "ratio_check_ok": bool(abs(emp / pred - 1) <= 0.15) if n in checked else None,
            "empirical_over_predicted_optimized": round(float(emp_o[j] / opt.std[j]), 4),
            "empirical_over_predicted_flat": round(float(emp_f[j] / opt.std_flat[j]), 4),
            "true": getattr(TRUE, n),
            "bias_over_std_optimized": round(float((est_o[:, j].mean() - getattr(TRUE, n))
                                                   / emp_o[j]), 3),
            "bias_over_std_flat": round(float((est_f[:, j].mean() - getattr(TRUE, n))
                                              / emp_f[j]), 3),
        }
    power = 0.5 * amps_opt**2
    top = np.argsort(power)[::-1][:6]
    print(json.dumps({
        "benchmark": "design --optimize: predicted vs Monte Carlo std ratio optimized / flat",
        "criterion": criterion, "targets": list(targets), "free": list(free),
        "runs_per_design": args.runs, "coulomb": settings.coulomb,
        "rms_r": round(float(np.sqrt(power.sum())), 6),
        "rms_current_optimized": round(opt.info.current_rms(power), 6),
        "rms_current_flat": round(opt.info.current_rms(0.5 * amps_flat**2), 6),
        "largest_lines_hz_share": [[round(float(f[k]), 3), round(float(power[k] / power.sum()), 3)]
                                   for k in top],
        "converged_fits": [int(est_o[:, -1].sum()), int(est_f[:, -1].sum())],
        "parameters": params,
        "all_checked_ok": all(params[n]["ratio_check_ok"] for n in checked),
        "seconds": round(time.perf_counter() - t0, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
