"""Monte Carlo of the corner MIMO FRF's variances on the nonlinear closed-loop simulator.

Every run is a new orthogonal random-phase design (3 inputs, 0.2-5 Hz every 0.2 Hz,
R = 4 realizations of P = 4 periods after one transient period, 0.15 A rms per wheel) and a
new seed of ``simulate_corner`` (accelerometer noise 0.01 m/s^2, so that the currents'
closed-loop noise stays below the excitation at the lowest lines: the first-order
covariances need a clean input). Each run is estimated with both MIMO transient methods
(``lpm``, the default, and ``skip``, the period scatter of eq. 27) on the same data, and
per output-input pair the benchmark reports

- ``noise``: the scatter of G over the runs (about their mean, ``runs / (runs - 1)``)
  over the mean ``var_noise``, the mean over the lines of the per-line ratio;
- ``total``: the same with ``var_total``;
- ``mse_total``: the mean square error against the linearised sampled-data model over the
  mean ``var_total`` (what the slow test of ``tests/test_corner_monte_carlo.py`` checks);
- the median and mean of ``|G - G_true|^2 / var_total`` (the F(2, 2(R-1)) law: 0.78 and
  1.5 for R = 4) and the largest difference of the noise covariance's correlations from the
  errors' (averaged over the lines, where the predicted one exceeds 0.3).

The goal (issue 18): ``noise`` and ``total`` within 15 % of 1 for every pair.

The simulations are the slow part (20-45 s each); ``--cache DIR`` keeps each run's cut
experiments (``run-<seed>.npz``) so that the estimators can be compared again without
simulating::

    python benchmarks/mc_mimo_frf.py --runs 20 --cache mc-cache          # 1 process
    python benchmarks/mc_mimo_frf.py --runs 50 --workers 2 --cache mc-cache --json out.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # tiny matrices: threads only cost
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cubli_sysid.corner import CornerDesign, CornerSettings, simulate_corner  # noqa: E402
from cubli_sysid.excitation.orthogonal import design_orthogonal  # noqa: E402

#: Signals kept of each experiment (references, inputs, outputs).
NAMES = ("r1", "r2", "r3", "u1", "u2", "u3", "beta", "gamma", "omega_h1", "omega_h2",
         "omega_h3", "omega_w1", "omega_w2", "omega_w3")

#: The experiment of every run (see the module docstring).
SETUP = {"fs": 50.0, "f_min": 0.2, "f_max": 5.0, "df": 0.2, "realizations": 4,
         "periods": 4, "transient_periods": 1, "rms": 0.15, "acc_noise": 0.01,
         "lead_in": 3.0}

#: The estimators compared: name -> keyword arguments of ``estimate_corner_frf``.
METHODS = {"lpm": {"transient": "lpm"}, "skip": {"transient": "skip"}}


def make_design(seed: int, setup: dict = SETUP) -> CornerDesign:
    """The orthogonal design of run ``seed``."""
    return CornerDesign.of(design_orthogonal(
        3, fs=setup["fs"], f_min=setup["f_min"], f_max=setup["f_max"], df=setup["df"],
        realizations=setup["realizations"], periods=setup["periods"],
        transient_periods=setup["transient_periods"], rms=setup["rms"], seed=1000 + seed))


def settings(setup: dict = SETUP) -> CornerSettings:
    """The simulator settings of every run."""
    return CornerSettings(lead_in=setup["lead_in"], acc_noise=setup["acc_noise"])


def simulate_run(seed: int, cache: str | None = None) -> np.ndarray:
    """The cut experiments of run ``seed``, (R, E, signal, samples); read from the cache
    when it holds them, else simulated (and stored there)."""
    path = None if cache is None else Path(cache) / f"run-{seed}.npz"
    if path is not None and path.is_file():
        with np.load(path) as z:
            if tuple(z["names"]) == NAMES and json.loads(str(z["setup"])) == SETUP:
                return z["x"]
    d = make_design(seed)
    res = simulate_corner(design=d, settings=settings(), seed=2000 + seed)
    R, E = d.realizations, d.experiments
    L = d.samples_per_experiment
    x = np.array([[np.stack([np.asarray(res.realizations[E * r + e][n], float)[:L]
                             for n in NAMES]) for e in range(E)] for r in range(R)])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, x=x, names=np.array(NAMES), setup=json.dumps(SETUP))
        tmp.replace(path)
    return x


def estimate_run(seed: int, cache: str | None = None) -> dict:
    """Every method's FRF of run ``seed``: ``{method: (G, var_total, var_noise,
    cov_noise)}``."""
    import warnings

    from cubli_sysid.errors import CubliWarning
    from cubli_sysid.io.corner_ingest import CornerExperiments, estimate_corner_frf

    x = simulate_run(seed, cache)
    d = make_design(seed)
    exps = [[{n: x[r, e, i] for i, n in enumerate(NAMES)} for e in range(x.shape[1])]
            for r in range(x.shape[0])]
    out = {}
    for name, kw in METHODS.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CubliWarning)
            f = estimate_corner_frf(CornerExperiments(d, exps, {}), **kw)
        out[name] = (f.G, f.var_total, f.var_noise, f.cov_noise)
    return out


def truth() -> np.ndarray:
    """The linearised sampled-data FRF (8, 3, F) of the nominal corner (as the tests
    compute it: eq. 21 without yaw, ZOH, the complementary filter's error dynamics)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_corner_estimate import sampled_model

    from cubli_sysid.corner import NOMINAL3D

    d = make_design(0)
    return sampled_model(NOMINAL3D, d.f, d.fs, settings().tau_c)


def pair_ratios(G: np.ndarray, vt: np.ndarray, vn: np.ndarray, cn: np.ndarray,
                G0: np.ndarray) -> dict:
    """The figures of the module docstring from the runs' G, var_total, var_noise
    (runs, ny, nu, F), cov_noise (runs, F, n, n) and the truth G0 (ny, nu, F)."""
    from scipy import stats

    runs = G.shape[0]
    scat = np.sum(np.abs(G - G.mean(axis=0)) ** 2, axis=0) / (runs - 1)
    mse = np.mean(np.abs(G - G0) ** 2, axis=0)
    z = np.abs(G - G0) ** 2 / vt
    R = SETUP["realizations"]
    law = stats.f(2, 2 * (R - 1))
    err = np.swapaxes(G - G.mean(axis=0), 1, 2).reshape(runs, -1, G.shape[-1])
    emp = np.einsum("mif,mjf->fij", err, np.conj(err)) / (runs - 1)
    pred = cn.mean(axis=0)

    def corr(c: np.ndarray) -> np.ndarray:
        sd = np.sqrt(np.real(np.diagonal(c, axis1=1, axis2=2)))
        return np.real(c / (sd[:, :, None] * sd[:, None, :])).mean(axis=0)

    ce, cp = corr(emp), corr(pred)
    off = ~np.eye(ce.shape[0], dtype=bool)
    strong = (np.abs(cp) > 0.3) & off
    return {
        "noise": np.mean(scat / vn.mean(axis=0), axis=-1).tolist(),
        "total": np.mean(scat / vt.mean(axis=0), axis=-1).tolist(),
        "mse_total": np.mean(mse / vt.mean(axis=0), axis=-1).tolist(),
        "z_median": float(np.median(z)), "z_mean": float(np.mean(z)),
        "law_median": float(law.median()), "law_mean": float(law.mean()),
        "corr_all_max_diff": float(np.abs(ce - cp)[off].max()),
        "corr_all_mean_diff": float(np.abs(ce - cp)[off].mean()),
        "corr_strong": int(strong.sum()),
        "corr_max_diff": float(np.abs(ce - cp)[strong].max()) if strong.any() else None,
        "corr_mean_diff": float(np.abs(ce - cp)[strong].mean()) if strong.any() else None,
    }


OUTPUTS = ("beta", "gamma", "omega_h1", "omega_h2", "omega_h3", "omega_w1", "omega_w2",
           "omega_w3")


def print_table(name: str, r: dict) -> None:
    """One method's ratios per output (rows) and input (columns)."""
    print(f"\n{name}: scatter / var_noise | scatter / var_total | mse / var_total "
          f"(u1 u2 u3)")
    for i, o in enumerate(OUTPUTS):
        cells = ["  ".join(f"{r[k][i][j]:5.2f}" for j in range(3))
                 for k in ("noise", "total", "mse_total")]
        print(f"  {o:9s} " + "  |  ".join(cells))
    print(f"  |G - G0|^2/var_total: median {r['z_median']:.3f} (law {r['law_median']:.3f}), "
          f"mean {r['z_mean']:.3f} (law {r['law_mean']:.3f}); noise correlations: "
          f"all pairs max diff {r['corr_all_max_diff']:.3f} (mean "
          f"{r['corr_all_mean_diff']:.3f}); {r['corr_strong']} above 0.3: max diff "
          f"{r['corr_max_diff']}, mean {r['corr_mean_diff']}")


def main(argv: list[str] | None = None) -> dict:
    """Run the Monte Carlo and print (and optionally write) the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--cache", default=None, help="directory of cached simulated runs")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--simulate-only", action="store_true",
                    help="only fill the cache (needs --cache)")
    a = ap.parse_args(argv)
    seeds = list(range(a.first_seed, a.first_seed + a.runs))
    t0 = time.perf_counter()
    if a.simulate_only:
        if a.cache is None:
            ap.error("--simulate-only needs --cache")
        for s in seeds:
            simulate_run(s, a.cache)
            print(f"run {s} simulated at {time.perf_counter() - t0:.0f} s", flush=True)
        return {}
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as ex:
            res = list(ex.map(estimate_run, seeds, [a.cache] * len(seeds)))
    else:
        res = []
        for s in seeds:
            res.append(estimate_run(s, a.cache))
            print(f"run {s} done at {time.perf_counter() - t0:.0f} s", flush=True)
    G0 = truth()
    out = {"runs": a.runs, "seeds": [seeds[0], seeds[-1]], "setup": SETUP,
           "wall_s": time.perf_counter() - t0, "methods": {}}
    for name in METHODS:
        G, vt, vn, cn = (np.array([r[name][k] for r in res]) for k in range(4))
        out["methods"][name] = pair_ratios(G, vt, vn, cn, G0)
        print_table(name, out["methods"][name])
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
