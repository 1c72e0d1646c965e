"""Monte Carlo of the joint fit: the three edges alone, and the three edges with a corner FRF.

Every run simulates one experiment on each edge (the Cubli on the edges along B e1, e2, e3,
paper section IV) with the project's nonlinear closed-loop edge simulator on the edge model
of the true 3D plant (``edge_params(truth, k)``, the truth of ``mc_corner_fit.py``: every
inertia entry, c, a wheel inertia and two dampings off nominal), LQR from the nominal 3D
parameters' edge model, no Coulomb friction, the default design of ``design`` (0.1-5 Hz,
R = 4, P = 7, 0.15 A rms; a new random-phase design per edge and run) and the corner
simulator's sensor noise (:data:`EDGE_NOISE`; ``--edge-noise default`` for the edge
simulator's). Each FRF is estimated with the defaults of ``estimate`` and the three are
fitted together (``fit_joint``, default free set: Theta_kk, c, Theta_w, C_w; the
off-diagonal Theta_ij held at nominal, as the edges do not see them).

With ``--corner-dir DIR`` (the FRF files ``frf-<run>.h5`` that ``mc_corner_fit.py
generate --dir DIR`` writes: the corner experiment of the same truth) every run is also
fitted with its corner FRF (15 free parameters).

Per configuration and free parameter it reports the empirical std of the estimates, the
rms of the reported std and of the Cramer-Rao bound (square root), their ratios, the bias
over the empirical std; and the predicted std of the edges alone vs with the corner (from
the Fisher information of each run) next to the measured ones::

    python benchmarks/mc_joint_fit.py --runs 50                        # edges, ~2 min
    python benchmarks/mc_joint_fit.py --runs 50 --corner-dir mc-corner  # and the corner
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # tiny matrices: threads only cost
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cubli_sysid.corner.fitparams import value3d  # noqa: E402
from cubli_sysid.corner.model import edge_params  # noqa: E402
from cubli_sysid.corner.params import NOMINAL3D, CornerParams  # noqa: E402
from cubli_sysid.edge.simulation import SimSettings, simulate_edge_batch  # noqa: E402
from cubli_sysid.excitation.design import design_multisine  # noqa: E402
from cubli_sysid.fit.joint import corner_term, edge_term, fit_joint  # noqa: E402
from cubli_sysid.frf.estimator import estimate_frf  # noqa: E402


def _corner_benchmark():
    path = Path(__file__).resolve().with_name("mc_corner_fit.py")
    spec = importlib.util.spec_from_file_location("mc_corner_fit", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def truth() -> CornerParams:
    """The true plant: that of ``mc_corner_fit.py`` (so its corner FRFs fit in)."""
    return _corner_benchmark().truth()


#: Edge simulator noise: ``"corner"`` the corner simulator's (``CornerSettings``
#: defaults: wheel-rate noise 5e-3 rad/s, no process noise on the current; gyro 1e-3
#: rad/s as the edge default), so that the edges and the corner are compared at equal
#: sensor noise; ``"default"`` the edge simulator's defaults (wheel 0.05 rad/s, 0.02 A
#: on the current).
EDGE_NOISE = {"corner": {"wheel_noise": 5e-3, "input_noise": 0.0}, "default": {}}


def simulate_edges(runs: list[int], true: CornerParams, seed0: int,
                   noise: str = "corner") -> list[list]:
    """The three edge FRFs of every run (one batch of simulations per edge)."""
    out = [[None] * 3 for _ in runs]
    settings = SimSettings(coulomb=0.0, **EDGE_NOISE[noise])
    for k in range(3):
        seeds = [seed0 + 3 * r + k for r in runs]
        designs = [design_multisine(seed=s) for s in seeds]
        sims = simulate_edge_batch(designs, seeds, edge_params(true, k),
                                   controller_params=edge_params(NOMINAL3D, k),
                                   settings=settings)
        for i, (d, sim) in enumerate(zip(designs, sims, strict=True)):
            out[i][k] = estimate_frf(d, sim.experiment.realizations)
    return out


def _record(res) -> dict:
    pe = res.predicted["edges"]["crb"]
    pc = (res.predicted["corner"] or {}).get("crb", {})
    return {"values": {n: value3d(res.params, n) for n in res.free}, "std": dict(res.std),
            "crb": res.crb_std, "crb_edges": dict(pe), "crb_corner": dict(pc),
            "cost": res.cost,
            "expected": res.expected_cost, "verdict": res.verdict,
            "converged": res.converged}


def statistics(fits: list[dict], true: CornerParams) -> dict:
    """Per free parameter: empirical std, rms reported std and CRB, ratios, bias; cost
    over expected, false alarms, convergence."""
    out: dict = {"runs": len(fits), "parameters": {}}
    for n in fits[0]["values"]:
        v = np.array([f["values"][n] for f in fits])
        s = np.array([f["std"][n] for f in fits])
        c = np.array([f["crb"][n] for f in fits])
        t = value3d(true, n)
        emp = float(np.std(v, ddof=1))
        e = [f["crb_edges"].get(n) for f in fits]
        cc = [f["crb_corner"].get(n) for f in fits]
        out["parameters"][n] = {
            "truth": t, "mean": float(v.mean()), "empirical_std": emp,
            "reported_std": float(np.sqrt(np.mean(s**2))),
            "crb": float(np.sqrt(np.mean(c**2))),
            "std_ratio": emp / float(np.sqrt(np.mean(s**2))),
            "crb_ratio": emp / float(np.sqrt(np.mean(c**2))),
            "bias_over_std": float((v.mean() - t) / emp),
            "predicted_edges_crb": (float(np.sqrt(np.mean(np.square(e))))
                                    if all(x is not None for x in e) else None),
            "predicted_corner_crb": (float(np.sqrt(np.mean(np.square(cc))))
                                     if all(x is not None for x in cc) else None),
        }
    cost = np.array([f["cost"] for f in fits])
    exp = np.array([f["expected"] for f in fits])
    out["cost_over_expected"] = float(cost.mean() / exp.mean())
    out["false_alarms"] = float(np.mean([f["verdict"] != "consistent" for f in fits]))
    out["converged"] = float(np.mean([f["converged"] for f in fits]))
    return out


def run(runs: int, seed0: int = 50_000, corner_dir: Path | None = None,
        noise: str = "corner") -> dict:
    """Simulate and fit ``runs`` runs (module docstring; ``noise``: :data:`EDGE_NOISE`);
    returns the statistics per configuration (``"edges"``, and ``"edges+corner"`` with
    ``corner_dir``)."""
    from cubli_sysid.io.frf_file import read_frf

    true = truth()
    idx = list(range(runs))
    if corner_dir is not None:
        idx = [r for r in idx if (corner_dir / f"frf-{r}.h5").exists()]
    edges = simulate_edges(idx, true, seed0, noise)
    fits: dict[str, list] = {"edges": [], "edges+corner": []}
    for r, frfs in zip(idx, edges, strict=True):
        terms = [edge_term(f, k + 1) for k, f in enumerate(frfs)]
        fits["edges"].append(_record(fit_joint(terms, start=NOMINAL3D, n_starts=1)))
        if corner_dir is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cf = read_frf(corner_dir / f"frf-{r}.h5")
            res = fit_joint(terms + [corner_term(cf)], start=NOMINAL3D, n_starts=1)
            fits["edges+corner"].append(_record(res))
    return {k: statistics(v, true) for k, v in fits.items() if v}


def print_table(out: dict) -> None:
    for key, st in out.items():
        print(f"{key}: {st['runs']} runs; cost/expected {st['cost_over_expected']:.3f}, "
              f"false alarms {100 * st['false_alarms']:.0f} %, converged "
              f"{100 * st['converged']:.0f} %")
        print(f"  {'parameter':10s} {'emp. std':>10s} {'rep. std':>10s} {'CRB':>10s} "
              f"{'emp/rep':>7s} {'emp/CRB':>7s} {'bias/std':>8s}")
        for n, p in st["parameters"].items():
            print(f"  {n:10s} {p['empirical_std']:10.3g} {p['reported_std']:10.3g} "
                  f"{p['crb']:10.3g} {p['std_ratio']:7.3f} {p['crb_ratio']:7.3f} "
                  f"{p['bias_over_std']:+8.3f}")
    if "edges+corner" in out:
        e, c = out["edges"]["parameters"], out["edges+corner"]["parameters"]
        print("std of the edges alone vs with the corner, measured (predicted CRB); the "
              "CRB of the corner alone")
        for n, p in c.items():
            alone = f"{p['predicted_corner_crb']:.3g}"
            if n in e:
                ratio = e[n]["empirical_std"] / p["empirical_std"]
                print(f"  {n:10s} {e[n]['empirical_std']:10.3g} ({e[n]['crb']:.3g}) -> "
                      f"{p['empirical_std']:10.3g} ({p['crb']:.3g}): x{ratio:.1f} smaller; "
                      f"corner alone {alone}")
            else:
                print(f"  {n:10s} {'not seen':>10s} -> {p['empirical_std']:10.3g} "
                      f"({p['crb']:.3g}); corner alone {alone}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=50_000)
    ap.add_argument("--corner-dir", type=Path, default=None)
    ap.add_argument("--edge-noise", choices=tuple(EDGE_NOISE), default="corner")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    t0 = time.time()
    out = run(a.runs, a.seed, a.corner_dir, a.edge_noise)
    print_table(out)
    print(f"{time.time() - t0:.0f} s")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1, allow_nan=False))
    return 0 if all(math.isfinite(p["std_ratio"]) for st in out.values()
                    for p in st["parameters"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
