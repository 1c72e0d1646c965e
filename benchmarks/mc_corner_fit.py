"""Monte Carlo of the corner fit: simulate -> estimate -> fit, as the commands do.

Every run is a new orthogonal random-phase design (``design --inputs 3`` defaults: 0.1-5 Hz
every 0.1 Hz, R = 4 realizations of P = 7 periods after one transient period, 0.15 A rms
per wheel; design seed 1000 + run) played by the nonlinear closed-loop corner simulator
(``simulate --mode corner``, seed = run) on an off-nominal true plant with cross couplings
(:data:`TRUTH_CHANGES`: every inertia entry, c, one wheel inertia and two dampings a few
per cent off nominal; the centre of mass 1.7 deg off the nominal direction), with the LQR
designed on the nominal parameters, accelerometer noise 0.01 m/s^2 (``--acc-noise``;
the simulator's default is 0.03; the other noise settings are the simulator's defaults)
and 3 s of lead-in. The log is estimated (``estimate``) and fitted
(``fit``, default free set, from the nominal start) through the Python workflows.

Per free parameter it reports the bias over the empirical std, the empirical std over the
mean reported std, the coverage of +-1.96 reported std, the z-score of the truth; and the
mean cost over its expected value and the false-alarm rate of the verdict. The goals
(issue 19): std ratio 0.85-1.15, |bias| < 0.2 std, cost/expected within 5 %, false alarms
below 2 %.

``generate`` keeps every log and FRF in ``--dir`` (runs already there are skipped; a few
seconds each with the compiled simulator), ``fit`` fits them all (about 1 s each);
``--cost paper`` compares the weights at G_hat::

    python benchmarks/mc_corner_fit.py generate --dir mc-corner --runs 0-199
    python benchmarks/mc_corner_fit.py fit --dir mc-corner --runs 0-199 --json mc-corner.json

``generate --acc-noise 0.03`` simulates at the simulator's default noise; the setting is kept
in ``--dir`` (``setup.json``), a directory generated with another one is refused. A fit
the estimator refuses is counted, not used; ``fit --fmin F`` fits only the lines from F Hz.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, tiny matrices
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cubli_sysid.corner.fitparams import as_dict3d, with_values3d  # noqa: E402
from cubli_sysid.corner.params import NOMINAL3D, CornerParams  # noqa: E402
from cubli_sysid.corner.plant import CORNER_MODEL  # noqa: E402

#: The true plant: relative factors on the nominal fit parameters.
TRUTH_CHANGES: dict[str, float] = {
    "Theta_11": 1.03, "Theta_22": 0.98, "Theta_33": 1.02,
    "Theta_12": 1.06, "Theta_13": 0.95, "Theta_23": 1.04,
    "c_1": 1.04, "c_2": 0.97, "c_3": 1.02, "Theta_w_2": 1.03, "C_w_1": 1.2, "C_w_3": 0.8,
}

#: Simulator settings of every run (see the module docstring).
SETUP = {"acc_noise": 0.01, "lead_in": 3.0}


def truth(base: CornerParams = NOMINAL3D) -> CornerParams:
    """The true plant of the Monte Carlo (:data:`TRUTH_CHANGES` applied to ``base``)."""
    d = as_dict3d(base)
    return with_values3d(base, {k: d[k] * v for k, v in TRUTH_CHANGES.items()})


def parse_runs(text: str) -> list[int]:
    """``"0-59"`` or ``"1,4,7"`` -> run numbers."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def directory_setup(directory: Path, acc_noise: float | None = None) -> dict:
    """The simulator settings of the runs in ``directory`` (its ``setup.json``).

    ``acc_noise`` [m/s^2] given: must match the directory's. A directory without
    ``setup.json`` holds runs with :data:`SETUP`.
    """
    path = directory / "setup.json"
    setup = json.loads(path.read_text()) if path.exists() else dict(SETUP)
    if acc_noise is not None and not math.isclose(setup["acc_noise"], acc_noise):
        raise SystemExit(f"{directory} holds runs with acc_noise {setup['acc_noise']}, "
                         f"not {acc_noise}: use another --dir")
    return setup


def generate(directory: Path, runs: list[int], acc_noise: float | None = None) -> None:
    """Simulate and estimate every run not yet in ``directory``."""
    from cubli_sysid.corner.simulation import CornerSettings
    from cubli_sysid.workflows.design import make_design_files
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.simulate import run_corner_simulation

    fresh = not directory.exists() or not any(directory.iterdir())
    directory.mkdir(parents=True, exist_ok=True)
    if fresh:
        setup = {**SETUP, "acc_noise": SETUP["acc_noise"] if acc_noise is None else acc_noise}
    else:
        setup = directory_setup(directory, acc_noise)
    (directory / "setup.json").write_text(json.dumps(setup))
    params = directory / "truth.toml"
    if not params.exists():
        params.write_text(CORNER_MODEL.format(truth(), "Monte Carlo truth"), encoding="utf-8")
    settings = CornerSettings(lead_in=setup["lead_in"], acc_noise=setup["acc_noise"])
    for run in runs:
        frf = directory / f"frf-{run}.h5"
        if frf.exists():
            continue
        t0 = time.time()
        design, log = directory / f"design-{run}.h5", directory / f"corner-{run}.h5"
        make_design_files(design, inputs=3, seed=1000 + run, force=True)
        run_corner_simulation(log, params_path=params, design_path=design, settings=settings,
                              seed=run, force=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            estimate_logs([log], output=frf.with_suffix(".tmp.h5"), force=True)
        frf.with_suffix(".tmp.h5").rename(frf)
        print(f"run {run}: {time.time() - t0:.1f} s", flush=True)


def above(frf, fmin: float):
    """``frf`` without its lines below ``fmin`` [Hz] (the detection lines kept)."""
    return frf.select_lines(frf.f >= fmin)


def fit_run(path: Path, fmin: float = 0.0, **kwargs) -> dict:
    """Fit one FRF file (default free set, nominal start): values, stds, cost figures.

    A fit the estimator refuses (a CubliError) comes back as ``{"run", "refused": message}``.
    """
    from cubli_sysid.errors import CubliError
    from cubli_sysid.fit.estimator import fit_frf
    from cubli_sysid.io.frf_file import read_frf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = fit_frf(above(read_frf(path), fmin), model=CORNER_MODEL, **kwargs)
        except CubliError as e:
            return {"run": path.stem, "refused": str(e)}
    return {"run": path.stem, "values": {n: CORNER_MODEL.value(res.params, n) for n in res.free},
            "std": dict(res.std), "cost": res.cost, "expected": res.expected_cost,
            "cost_std": res.cost_std, "verdict": res.verdict, "converged": res.converged}


def statistics(fits: list[dict], true: CornerParams) -> dict:
    """Per-parameter bias, std ratio, coverage; cost over expected; false alarms.

    Over the fits the estimator accepted; the refused ones are counted (``refused``).
    """
    refused = [f["run"] for f in fits if "refused" in f]
    fits = [f for f in fits if "refused" not in f]
    names = list(fits[0]["values"])
    out: dict = {"runs": len(fits), "refused": refused, "parameters": {}}
    for n in names:
        v = np.array([f["values"][n] for f in fits])
        s = np.array([f["std"][n] for f in fits])
        t = CORNER_MODEL.value(true, n)
        emp = float(np.std(v, ddof=1))
        z = (v - t) / s
        out["parameters"][n] = {
            "truth": t, "mean": float(v.mean()), "empirical_std": emp,
            "reported_std": float(np.sqrt(np.mean(s**2))),
            "std_ratio": emp / float(np.sqrt(np.mean(s**2))),
            "bias_over_std": float((v.mean() - t) / emp),
            "bias_se": 1.0 / math.sqrt(len(v)),
            "coverage_95": float(np.mean(np.abs(z) < 1.959964)),
            "max_abs_z": float(np.max(np.abs(z))),
            "relative_std": float(np.mean(s) / abs(t)),
        }
    cost = np.array([f["cost"] for f in fits])
    exp = np.array([f["expected"] for f in fits])
    cstd = np.array([f["cost_std"] for f in fits])
    out["cost_over_expected"] = float(cost.mean() / exp.mean())
    out["cost_over_expected_se"] = float(cost.std(ddof=1) / math.sqrt(cost.size) / exp.mean())
    out["cost_z_mean"] = float(np.mean((cost - exp) / cstd))
    out["cost_z_std"] = float(np.std((cost - exp) / cstd, ddof=1))
    out["cost_std_ratio"] = float(cost.std(ddof=1) / np.sqrt(np.mean(cstd**2)))
    out["false_alarms"] = float(np.mean([f["verdict"] != "consistent" for f in fits]))
    out["converged"] = float(np.mean([f["converged"] for f in fits]))
    return out


def print_table(stats: dict) -> None:
    print(f"{stats['runs']} runs fitted, {len(stats['refused'])} refused "
          f"{' '.join(stats['refused'])}")
    print(f"{'parameter':10s} {'std ratio':>9s} {'bias/std':>8s} {'cover95':>7s} "
          f"{'max|z|':>6s} {'rel.std':>8s}")
    for n, r in stats["parameters"].items():
        print(f"{n:10s} {r['std_ratio']:9.3f} {r['bias_over_std']:+8.3f} "
              f"{r['coverage_95']:7.2f} {r['max_abs_z']:6.2f} {100 * r['relative_std']:7.3f}%")
    print(f"cost/expected {stats['cost_over_expected']:.4f} "
          f"(+- {stats['cost_over_expected_se']:.4f}), cost z mean "
          f"{stats['cost_z_mean']:+.2f} std {stats['cost_z_std']:.2f}, false alarms "
          f"{100 * stats['false_alarms']:.1f} %, converged {100 * stats['converged']:.0f} %")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=("generate", "fit"))
    ap.add_argument("--dir", required=True, type=Path)
    ap.add_argument("--runs", default="0-59")
    ap.add_argument("--weight", default=None)
    ap.add_argument("--cost", default="auto")
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--fmin", type=float, default=0.0,
                    help="fit only the lines at or above this frequency [Hz]")
    ap.add_argument("--acc-noise", type=float, default=None,
                    help="accelerometer noise [m/s^2] of generate (default "
                         f"{SETUP['acc_noise']}; the simulator's default is 0.03)")
    a = ap.parse_args(argv)
    if a.step == "generate":
        generate(a.dir, parse_runs(a.runs), a.acc_noise)
        return 0
    setup = directory_setup(a.dir, a.acc_noise)
    files = [a.dir / f"frf-{r}.h5" for r in parse_runs(a.runs)]
    files = [f for f in files if f.exists()]
    if not files:
        print("no FRF files", file=sys.stderr)
        return 1
    t0 = time.time()
    fits = [fit_run(f, fmin=a.fmin, weight=a.weight, cost=a.cost, n_starts=a.starts)
            for f in files]
    stats = statistics(fits, truth())
    stats["settings"] = {"weight": a.weight, "cost": a.cost, "starts": a.starts,
                         "fmin": a.fmin,
                         "seconds_per_fit": (time.time() - t0) / len(files), **setup,
                         "truth_changes": TRUTH_CHANGES}
    print_table(stats)
    if a.json:
        a.json.write_text(json.dumps({"stats": stats, "fits": fits}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
