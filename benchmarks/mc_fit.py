"""Monte Carlo check of `cubli-sysid fit`: reported std and expected cost vs the scatter.

Simulates many edge experiments with the project's nonlinear closed-loop simulator
(``simulation.simulate_edge``: true plant off nominal, LQR from the nominal parameters),
estimates each FRF with ``frf.estimate_frf`` and fits it with ``fit.fit_frf`` in two
configurations:

- ``default``: theta_h, omega_h, omega_w with the defaults of ``estimate_frf`` and
  ``fit_frf`` (transient removed by the local polynomial method, sample ML cost, full
  noise covariance; sandwich uncertainty from the total covariance, or the
  realization-level one when nonlinear distortions show), free C_w, Theta, Theta_w, l_h;
- ``g2_total``: omega_h alone with the total variance (the paper's fit of G2, sample ML
  cost), free
  C_w, Theta, l_h (Theta_w held at its true value: G2 separates it from C_w only
  through a pole below the band).

For each, with and without wheel Coulomb friction, it prints JSON: per parameter the
empirical std of the estimates over the experiments, the rms of the reported std, their
ratio (target 1 +- 0.25), the mean and std of the standardised error; the mean cost
against the mean expected cost (target ratio 1 +- 0.10), the empirical cost std against
the reported one, and how often the verdict said "model error".

With friction the fitted C_w is the best linear approximation's damping (viscous plus
the equivalent damping of the Coulomb torque), so bias against the plant's C_w is
expected and reported only for information; the check is on the scatter.

With ``--validation`` it measures the verdict instead (:func:`run_validation`): the
fraction of "model error" verdicts of the default fit, the false-alarm rate when the
plant has no input delay and the power when it has one (``--delay``, fitted without
``--delay``), next to the fraction with the exact-model ``z > 3`` (the verdict without
the nonlinear-distortion allowance).

Run by hand::

    python benchmarks/mc_fit.py --runs 100            # about 3 minutes on one core
    python benchmarks/mc_fit.py --runs 50 --coulomb 0  # one case
    python benchmarks/mc_fit.py --validation --runs 200 --seed 50000   # about 7 min
    python benchmarks/mc_fit.py --validation --runs 40 --coulomb 0.0006 \
        --delay 0.001 --delay 0.02 --seed 70000       # power against an input delay
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # tiny matrices: threads only cost
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from cubli_sysid import edge as models
from cubli_sysid.edge.simulation import SimSettings, simulate_edge
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.frf.estimator import estimate_frf

NOM = models.NOMINAL
#: The simulated plant: off nominal by -8 % to +40 %.
TRUE = NOM.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
CONFIGS = {
    "default": {"outputs": None, "weight": None, "fixed": None},
    "g2_total": {"outputs": ["omega_h"], "weight": "total",
                 "fixed": {"Theta_w": TRUE.Theta_w}},
}


def run_case(runs: int, coulomb: float, seed0: int = 10_000, design_seed: int = 1,
             configs: dict = CONFIGS) -> dict:
    """Simulate ``runs`` experiments with Coulomb torque ``coulomb`` [N m]; fit each
    with every configuration; return the statistics (see the module docstring).

    Experiment ``i`` uses the design of seed ``design_seed + seed0 + i`` (default
    design of :func:`design_multisine`: 0.1..5 Hz, R = 4, P = 7) and the simulator seed
    ``seed0 + i``."""
    settings = SimSettings(coulomb=coulomb)
    rec: dict[str, dict[str, list]] = {
        k: {"est": [], "std": [], "cost": [], "exp": [], "cstd": [], "verdict": [],
            "converged": []}
        for k in configs
    }
    free = {}
    for i in range(runs):
        # a new random-phase design every experiment: the stochastic nonlinear
        # distortions are random over phase realizations, fixed for given phases
        design = design_multisine(seed=design_seed + seed0 + i)
        sim = simulate_edge(design, TRUE, settings=settings, seed=seed0 + i)
        frf = estimate_frf(design, sim.experiment.realizations)
        for key, cfg in configs.items():
            res = fit_frf(frf, outputs=cfg["outputs"], weight=cfg["weight"],
                          fixed=cfg["fixed"], n_starts=1)
            free[key] = res.free
            r = rec[key]
            r["est"].append([getattr(res.params, n) for n in res.free])
            r["std"].append([res.std[n] for n in res.free])
            r["cost"].append(res.cost)
            r["exp"].append(res.expected_cost)
            r["cstd"].append(res.cost_std)
            r["verdict"].append(res.verdict)
            r["converged"].append(res.converged)
    out = {}
    for key, r in rec.items():
        est, std = np.array(r["est"]), np.array(r["std"])
        emp = est.std(0, ddof=1)
        rep = np.sqrt((std**2).mean(0))
        z = (est - est.mean(0)) / std
        params = {}
        for j, name in enumerate(free[key]):
            params[name] = {
                "true": getattr(TRUE, name),
                "mean": float(est[:, j].mean()),
                "bias_over_std": float((est[:, j].mean() - getattr(TRUE, name)) / emp[j]),
                "empirical_std": float(emp[j]),
                "reported_std_rms": float(rep[j]),
                "std_ratio": float(emp[j] / rep[j]),
                "std_ratio_ok": bool(abs(emp[j] / rep[j] - 1) < 0.25),
                "z_std": float(z[:, j].std(ddof=1)),
            }
        cost, exp_ = np.array(r["cost"]), np.array(r["exp"])
        out[key] = {
            "weight": key,
            "free": list(free[key]),
            "parameters": params,
            "cost_mean": float(cost.mean()),
            "expected_cost_mean": float(exp_.mean()),
            "cost_ratio": float(cost.mean() / exp_.mean()),
            "cost_ratio_ok": bool(abs(cost.mean() / exp_.mean() - 1) < 0.10),
            "cost_std_empirical": float(cost.std(ddof=1)),
            "cost_std_reported_mean": float(np.mean(r["cstd"])),
            "model_error_fraction": float(np.mean([v == "model error" for v in r["verdict"]])),
            "converged_fraction": float(np.mean(r["converged"])),
        }
    return out


def run_validation(runs: int, coulomb: float, delay: float = 0.0, seed0: int = 50_000,
                   realizations: int = 4) -> dict:
    """Rates of the cost-validation verdict of the default fit (3 outputs, noise
    weighting, no --delay) over ``runs`` experiments of the nonlinear simulator with
    Coulomb torque ``coulomb`` [N m] and plant input delay ``delay`` [s].

    With ``delay = 0`` the model class holds (up to the linearisation of the friction)
    and the "model error" fraction is the false-alarm rate; with a delay it is the power.
    Returns the fractions of "model error" verdicts, of exact-model ``z > 3`` (the
    verdict without the nonlinear allowance), of significant ``z`` tolerated as below the
    nonlinear-distortion level, and quantiles of ``z`` and ``z_nl``."""
    settings = SimSettings(coulomb=coulomb, delay=delay)
    z, znl, verdict, within, ratio, excess, allow = [], [], [], [], [], [], []
    for i in range(runs):
        design = design_multisine(seed=1 + seed0 + i, realizations=realizations)
        sim = simulate_edge(design, TRUE, settings=settings, seed=seed0 + i)
        frf = estimate_frf(design, sim.experiment.realizations)
        res = fit_frf(frf, n_starts=1)
        v = res.validation
        z.append(v["z"])
        znl.append(v["z_nonlinear"])
        verdict.append(res.verdict == "model error")
        within.append(v["within_nonlinear"])
        ratio.append(res.cost / res.expected_cost)
        excess.append(res.cost - res.expected_cost)
        allow.append(v["allowance"])
    z, znl = np.array(z), np.array(znl)
    return {
        "runs": runs,
        "coulomb": coulomb,
        "delay": delay,
        "realizations": realizations,
        "model_error_fraction": float(np.mean(verdict)),
        "model_error_count": int(np.sum(verdict)),
        "exact_z_over_3_fraction": float(np.mean(z > 3)),
        "tolerated_fraction": float(np.mean(within)),
        "cost_ratio_mean": float(np.mean(ratio)),
        "excess_cost_mean": float(np.mean(excess)),
        "excess_cost_std": float(np.std(excess, ddof=1)),
        "allowance_mean": float(np.mean(allow)),
        "z_mean": float(z.mean()),
        "z_std": float(z.std(ddof=1)),
        "z_quantiles_50_90_99": [float(q) for q in np.quantile(z, [0.5, 0.9, 0.99])],
        "z_nl_quantiles_50_90_99": [float(q) for q in np.quantile(znl, [0.5, 0.9, 0.99])],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="experiments per case (>= 50)")
    ap.add_argument("--coulomb", type=float, action="append",
                    help="Coulomb torque(s) [N m] (default: 0 and the simulator default)")
    ap.add_argument("--seed", type=int, default=10_000, help="seed of the first experiment")
    ap.add_argument("--validation", action="store_true",
                    help="verdict rates instead: false alarms (no delay) and power (delay)")
    ap.add_argument("--delay", type=float, action="append",
                    help="with --validation: plant input delay(s) [s] (default 0)")
    ap.add_argument("--realizations", type=int, default=4, help="with --validation: R")
    args = ap.parse_args(argv)
    cases = args.coulomb if args.coulomb else [0.0, SimSettings().coulomb]
    t0 = time.time()
    if args.validation:
        out = {"benchmark": "mc_fit --validation", "true": TRUE.as_dict(), "cases": [
            run_validation(args.runs, cc, dl, seed0=args.seed, realizations=args.realizations)
            for cc in cases for dl in (args.delay or [0.0])]}
        out["seconds"] = round(time.time() - t0, 1)
        json.dump(out, sys.stdout, indent=1)
        print()
        return 0
    result = {"benchmark": "mc_fit", "runs": args.runs, "true": TRUE.as_dict(),
              "nominal": NOM.as_dict(), "cases": {}}
    for cc in cases:
        result["cases"][f"coulomb={cc:g}"] = run_case(args.runs, cc, seed0=args.seed)
    ok = all(p["std_ratio_ok"] for c in result["cases"].values() for cfg in c.values()
             for p in cfg["parameters"].values())
    ok &= all(cfg["cost_ratio_ok"] for c in result["cases"].values() for cfg in c.values())
    result["all_ok"] = bool(ok)
    result["seconds"] = round(time.time() - t0, 1)
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
