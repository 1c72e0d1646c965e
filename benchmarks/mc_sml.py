"""Monte Carlo validation of the default estimate + fit: the sample ML cost, its efficiency
against the Cramer-Rao bound, and the transient removal by the local polynomial method.

Every experiment is a new random-phase design (0.1 to 5 Hz, R = 4, P = 7, one transient
period unless ``--transient-periods``) and a new seed of the project's nonlinear
closed-loop simulator (``simulate_edge``: true plant off nominal, LQR from the nominal
parameters). Each experiment is estimated twice, with the default ``transient="lpm"`` and
with ``"skip"`` (the period-scatter estimator), and fitted with both costs on the same
data:

- ``default/sml``: ``fit_frf`` defaults (three outputs, noise weighting, sample ML cost)
  on the LPM FRF -- what ``estimate`` + ``fit`` do by default;
- ``default/paper``: the same FRF with the paper's cost (eq. 31);
- ``default/paper/skip``: eq. 31 on the skip FRF (the behaviour before the LPM);
- ``g2/sml``, ``g2/paper``: omega_h alone with the total variance, Theta_w held (the
  paper's G2 fit), on the LPM FRF;
- ``default/rank1``: ``fit_frf(distortion="rank1")`` on the LPM FRF: the sample ML cost
  weighted by the noise covariance plus the friction's distortion as a rank-one
  input-referred term ``s_k v v^H``, ``v = G_0 + (G_0 - G) T_k``
  (:mod:`cubli_sysid.fit.distortion`);
- ``default/rank1_deg1``: the same with ``s_k`` and ``T_k`` smoothed by straight lines
  in ``log f`` instead of cubics (a candidate with more degrees of freedom per
  coefficient); ``default/rank1_pool3``: the cubics, of the 3-dof variances first
  averaged over 3 neighbouring lines;
- ``default/rank1_oracle``: the same with every run given the case's mean ``s_k`` and
  ``T_k`` over the runs' ``default/rank1`` fits (a second pass; ``G_0`` stays each run's
  own), which isolates how much the runs' own estimates of them cost;
- ``total/sml``: the three outputs with the per-output total variances.

``--fits`` runs a subset (``default/sml`` always); the three diagnostic variants of
``default/rank1`` run only when named.

Under nonlinear distortions the fits are also compared with the best linear
approximation (:func:`bla_targets`: the mean of the runs' FRFs fitted with the Monte
Carlo's own covariance, and with the mean noise covariance as the weight).

Per fit and free parameter it reports the bias of the mean over the empirical std of the
estimates (against the linearised truth: the plant's ``C_w`` plus the Bussgang damping of
the Coulomb friction, per run), the empirical std over the rms reported std, the coverage
of the 95 % intervals (``value +- t95 std`` around the run's linearised truth), the
empirical std over the Cramer-Rao bound
computed from the Monte Carlo's own FRF covariance (the scatter of G over the runs: the
physical limit of the experiment) and over the bound the fit JSON reports, the mean cost
over its mean expectation, the z statistics, the verdict rates and how often the
nonlinear-distortion detector fired. Per FRF and output: the mean var_noise and var_total
over the scatter of G (median over the lines, and the lowest line), the bias of G per line
over its std, and how often the LPM's transient check was significant.

Run by hand (2 worker processes)::

    python benchmarks/mc_sml.py --runs 100                        # both friction cases
    python benchmarks/mc_sml.py --runs 200 --coulomb 0 --transient-periods 0 --frf-only
    python benchmarks/mc_sml.py --runs 100 --coulomb 0 --slow-loop --frf-only
    python benchmarks/mc_sml.py --runs 200 --fits default/sml,default/paper,default/rank1
    python benchmarks/mc_sml.py --runs 200 --coulomb 0.0006 \\
        --fits default/rank1,default/rank1_oracle,default/rank1_deg1,default/rank1_pool3
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # tiny matrices: threads only cost
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402

from cubli_sysid import edge  # noqa: E402
from cubli_sysid.edge.simulation import SimSettings, simulate_edge  # noqa: E402
from cubli_sysid.excitation.design import design_multisine  # noqa: E402
from cubli_sysid.fit import distortion as fit_distortion  # noqa: E402
from cubli_sysid.fit import estimator as fit_estimator  # noqa: E402
from cubli_sysid.fit.crb import crb_from_covariance  # noqa: E402
from cubli_sysid.fit.estimator import fit_frf  # noqa: E402
from cubli_sysid.frf.estimator import estimate_frf  # noqa: E402

NOM = edge.NOMINAL
#: The simulated plant: off nominal by -8 % to +40 % (as benchmarks/mc_fit.py).
TRUE = NOM.replace(C_w=0.07e-3, Theta=5.8e-3, Theta_w=0.52e-3, l_h=0.08)
#: A controller designed from a badly wrong model (l_h x 4, K_m x 0.35): its wheel-speed
#: loop has a time constant of 7.3 s (the nominal LQR's: 1.1 s), so one 10 s transient
#: period leaves about a quarter of the start-up transient and the slow mode wanders.
SLOW_CONTROLLER = NOM.replace(l_h=NOM.l_h * 4, K_m=NOM.K_m * 0.35)
OUTPUTS = ("theta_h", "omega_h", "omega_w")
FITS = {
    "default": {"outputs": None, "weight": None, "fixed": None},
    "g2": {"outputs": ["omega_h"], "weight": "total", "fixed": {"Theta_w": TRUE.Theta_w}},
    "total": {"outputs": None, "weight": "total", "fixed": None},
}
#: (name, FRF, fit configuration, cost)
RUNS = (("default/sml", "lpm", "default", "sml"),
        ("default/paper", "lpm", "default", "paper"),
        ("default/paper/skip", "skip", "default", "paper"),
        ("g2/sml", "lpm", "g2", "sml"),
        ("g2/paper", "lpm", "g2", "paper"),
        ("default/rank1", "lpm", "default", "rank1"),
        ("default/rank1_deg1", "lpm", "default", "rank1_deg1"),
        ("default/rank1_pool3", "lpm", "default", "rank1_pool3"),
        ("default/rank1_oracle", "lpm", "default", "rank1_oracle"),
        ("total/sml", "lpm", "total", "sml"))
#: Fits refitted in a second pass, with what the first pass of the whole case gave.
SECOND_PASS = ("default/rank1_oracle",)
#: Diagnostic variants of ``default/rank1``, run only when ``--fits`` names them.
ON_REQUEST = ("default/rank1_deg1", "default/rank1_pool3", "default/rank1_oracle")


def _pooled(smooth_log, pool: int):
    """``_smooth_log`` of the means of ``t_k`` over ``pool`` neighbouring lines (fewer at
    the band's edges), as if each had ``pool`` times the degrees of freedom."""
    def pooled(x, t, M):
        k = np.ones(pool)
        tp = np.convolve(t, k, "same") / np.convolve(np.ones_like(t), k, "same")
        return smooth_log(x, tp, pool * M)
    return pooled


def _fit_rank1(frf, case: dict, cfg: str, degree: int | None = None,
               given: tuple[np.ndarray, np.ndarray] | None = None, pool: int = 1):
    """``fit_frf(distortion="rank1")``; with ``degree`` the smoothing polynomials of
    ``s_k`` and ``T_k`` of that degree (instead of
    :data:`cubli_sysid.fit.distortion.SMOOTH_DEGREE`), with ``given = (s, T)`` these
    ``s_k`` and ``T_k`` instead of the run's own (``G_0`` stays the run's plain SML fit),
    with ``pool > 1`` the 3-dof variances averaged over ``pool`` neighbouring lines
    before their cubic (:func:`_pooled`).
    Benchmark-only: each is set by patching the modules in this (worker) process for the
    one call, not through the package's interface."""
    orig_deg, orig_for_fit = fit_distortion.SMOOTH_DEGREE, fit_estimator.distortion_for_fit
    orig_smooth = fit_distortion._smooth_log

    def for_fit(frf_, rows, prob, p0):
        d = orig_for_fit(frf_, rows, prob, p0)
        if d.s.shape != given[0].shape:
            raise ValueError("rank1_oracle: the run fitted a different set of lines")
        return dataclasses.replace(d, s=given[0], T=given[1])

    try:
        if degree is not None:
            fit_distortion.SMOOTH_DEGREE = degree
        if given is not None:
            fit_estimator.distortion_for_fit = for_fit
        if pool > 1:
            fit_distortion._smooth_log = _pooled(orig_smooth, pool)
        return fit_frf(frf, cost="sml", distortion="rank1", n_starts=case["starts"],
                       **FITS[cfg])
    finally:
        fit_distortion.SMOOTH_DEGREE = orig_deg
        fit_estimator.distortion_for_fit = orig_for_fit
        fit_distortion._smooth_log = orig_smooth


def run_one(job: tuple) -> dict:
    """One experiment: simulate, estimate (lpm and skip), fit (:data:`RUNS`)."""
    i, case = job
    seed = case["seed"] + i
    design = design_multisine(seed=1 + seed, transient_periods=case["transient_periods"])
    settings = SimSettings(coulomb=case["coulomb"], **case.get("noise", {}))
    ctrl = SLOW_CONTROLLER if case["slow_loop"] else NOM
    sim = simulate_edge(design, TRUE, controller_params=ctrl, settings=settings, seed=seed)
    reals = sim.experiment.realizations
    out: dict = {"truth": sim.experiment.metadata["true_params_linear"], "frf": {},
                 "fits": {}}
    frfs = {k: estimate_frf(design, reals, transient=k) for k in ("lpm", "skip")}
    out["frf_data"] = frfs["lpm"]
    for k, frf in frfs.items():
        tr = frf.quality["transient_removal"]["signals"]
        out["frf"][k] = {"G": frf.G[:, 0], "var_noise": frf.var_noise[:, 0],
                         "var_total": frf.var_total[:, 0],
                         "flag": [bool(tr[s]["significant"]) for s in OUTPUTS],
                         "level_db": [tr[s]["level_db"] for s in OUTPUTS],
                         "statistic": [tr[s]["statistic"] for s in OUTPUTS]}
    if case["frf_only"]:
        return out
    for name, fk, cfg, cost in RUNS:
        if name in case["fits"] and name not in SECOND_PASS:
            out["fits"][name] = _fit_record(frfs[fk], case, cfg, cost)
    return out


def refit_oracle(job: tuple) -> dict:
    """Second pass of one experiment: ``default/rank1_oracle``, the rank-one fit with the
    case's mean ``s_k`` and ``T_k`` (``job = (frf, case, s, T)``)."""
    frf, case, s, T = job
    return _fit_record(frf, case, "default", "rank1_oracle", given=(s, T))


def _fit_record(frf, case: dict, cfg: str, cost: str, given: tuple | None = None) -> dict:
    """One fit of one experiment (:data:`RUNS`) and what the summaries need of it."""
    t_fit = time.process_time()
    if cost.startswith("rank1"):
        res = _fit_rank1(frf, case, cfg, degree=1 if cost == "rank1_deg1" else None,
                         given=given, pool=3 if cost == "rank1_pool3" else 1)
    else:
        res = fit_frf(frf, cost=cost, n_starts=case["starts"], **FITS[cfg])
    u, v = res.uncertainty, res.validation
    dist = res.distortion or {}
    return {
        "free": list(res.free), "est": [getattr(res.params, n) for n in res.free],
        "std": [res.std[n] for n in res.free], "t95": u["t95"],
        "crb": [res.crb_std[n] for n in res.free], "cost": res.cost,
        "expected": res.expected_cost, "cost_std": res.cost_std, "z": v["z"],
        "model_error": res.verdict == "model error",
        "beyond_nonlinear": bool(res.verdict == "model error"
                                 and not v["within_nonlinear"]),
        "nonlinear": bool(v["nonlinear"]), "method": u["method"],
        "converged": bool(res.converged), "seconds": time.process_time() - t_fit,
        "s": np.array(dist.get("s", [])),
        "T": np.array(dist.get("T_re", [])) + 1j * np.array(dist.get("T_im", []))}


def _mc_crb(G: np.ndarray, truth: dict, rows: list[int], free: list[str],
            fs: float = 50.0) -> dict:
    """Cramer-Rao bound from the Monte Carlo's own FRF covariance: the sample covariance
    of G (runs, 3, F) at each line, information unbiased by (nu - p) / nu."""
    f = np.arange(1, G.shape[-1] + 1) * 0.1
    p_true = NOM.replace(**{k: v for k, v in truth.items() if k in NOM.as_dict()})
    _, dG = edge.frf_sampled_sensitivity(p_true, f, fs, free)  # (n, 3, F)
    J = np.moveaxis(dG[:, rows], 0, -1).swapaxes(0, 1)  # (F, m, n)
    d = G[:, rows] - G[:, rows].mean(0)  # (runs, m, F)
    nu = G.shape[0] - 1
    Sigma = np.einsum("rif,rjf->fij", d, np.conj(d)) / nu
    crb = crb_from_covariance(J, Sigma, (nu - len(rows)) / nu)
    return {n: float(np.sqrt(crb[i, i])) for i, n in enumerate(free)}


def summarize_frfs(recs: list[dict]) -> dict:
    """var_noise / var_total over the scatter of G, bias of G per line, transient flags."""
    out = {}
    G0 = edge.frf_sampled(NOM.replace(**{k: v for k, v in recs[0]["truth"].items()
                                         if k in NOM.as_dict()}), np.arange(1, 51) * 0.1,
                          50.0)
    for k in ("lpm", "skip"):
        G = np.array([r["frf"][k]["G"] for r in recs])
        vn = np.array([r["frf"][k]["var_noise"] for r in recs]).mean(0)
        vt = np.array([r["frf"][k]["var_total"] for r in recs]).mean(0)
        emp = np.var(G, axis=0, ddof=1)
        bias = np.abs(G.mean(0) - G0) / np.sqrt(emp)
        flag = np.array([r["frf"][k]["flag"] for r in recs]).mean(0)
        stat = np.array([[np.nan if x is None else x for x in r["frf"][k]["statistic"]]
                         for r in recs])
        level = np.array([[x if x is not None else np.nan for x in r["frf"][k]["level_db"]]
                          for r in recs])
        out[k] = {o: {
            "var_noise_over_scatter_median": float(np.median(vn[i] / emp[i])),
            "var_noise_over_scatter_line1": float(vn[i, 0] / emp[i, 0]),
            "var_total_over_scatter_median": float(np.median(vt[i] / emp[i])),
            "bias_over_std_max": float(bias[i].max()),
            "bias_over_std_line1": float(bias[i, 0]),
            "bias_chi2_p": float(scipy.stats.chi2.sf(len(recs) * np.sum(bias[i] ** 2) * 2,
                                                     2 * bias[i].size)),
            "transient_flag_fraction": float(flag[i]),
            "transient_level_db_mean": float(np.nanmean(level[:, i])),
            "transient_statistic_median": float(np.nanmedian(stat[:, i])),
            "transient_statistic_q99": float(np.nanquantile(stat[:, i], 0.99)),
            "var_noise_over_scatter_lines1_4": [float(x) for x in vn[i, :4] / emp[i, :4]],
        } for i, o in enumerate(OUTPUTS)}
    out["bias_standard_error"] = float(1 / np.sqrt(len(recs)))
    return out


def bla_targets(recs: list[dict], free: list[str]) -> dict:
    """The asymptotic targets of the default fit under nonlinear distortions.

    The best linear approximation (BLA) is the mean of the runs' LPM FRFs; the model is
    fitted to it (``fit_frf``, paper cost, fixed weights) twice: weighted by the Monte
    Carlo's own covariance of G over the runs (``oracle``: what an estimator that knew the
    total covariance converges to) and by the mean of the runs' noise covariances
    (``noise``: the weighting the default fit uses). Returns per weighting the fitted
    values, the cost and its expectation for an exact model (``ny F - n / 2``, in units of
    the mean's covariance)."""
    import dataclasses

    frf0 = recs[0]["frf_data"]
    G = np.array([r["frf_data"].G for r in recs])  # (runs, 3, 1, F)
    n = G.shape[0]
    Gm = G.mean(0)
    d = (G - Gm)[:, :, 0]
    sig = np.einsum("rif,rjf->fij", d, np.conj(d)) / (n - 1) / n
    cn = np.mean([r["frf_data"].cov_noise for r in recs], axis=0) / n
    out = {"distortion": _distortion_shape(sig - cn, cn, Gm[:, 0].T)}
    for key, C in (("oracle", sig), ("noise", cn)):
        v = np.real(np.einsum("fii->if", C))[:, None, :]
        frf = dataclasses.replace(frf0, G=Gm, Y_R=Gm * frf0.U_R[0, 0], cov_noise=C,
                                  cov_total=C, var_noise=v, var_total=v,
                                  G_realizations=None, spectra_cov_noise=None,
                                  spectra_cov_total=None)
        res = fit_frf(frf, start=TRUE, free=free, cost="paper", weight="noise", n_starts=1)
        out[key] = {"values": {k: float(getattr(res.params, k)) for k in free},
                    "cost": float(res.cost),
                    "exact_model_cost": float(3 * Gm.shape[-1] - len(free) / 2)}
    return out


def _distortion_shape(D: np.ndarray, N: np.ndarray, g: np.ndarray) -> dict:
    """How far the distortion covariance ``D`` (total minus noise, (F, 3, 3)) is rank one
    along G (``g`` (F, 3)): the largest ratio of its second to its first eigenvalue, the
    smallest alignment ``|<v_1, g>| / |g|`` over the lines, and its size along G over the
    noise's there (``g^H N^-1 D N^-1 g / g^H N^-1 g``, per line)."""
    lam, V = np.linalg.eigh(D)
    gn = g / np.linalg.norm(g, axis=1, keepdims=True)
    align = np.abs(np.einsum("fi,fi->f", np.conj(V[:, :, -1]), gn))
    ni = np.linalg.inv(N)
    a = np.real(np.einsum("fi,fij,fj->f", np.conj(g), ni, g))
    b = np.real(np.einsum("fi,fij,fjk,fkl,fl->f", np.conj(g), ni, D, ni, g))
    return {"second_over_first_max": float(np.max(np.abs(lam[:, 1]) / lam[:, 2])),
            "alignment_min": float(align.min()),
            "over_noise_along_G": [float(x) for x in b / a]}


def _bla_stats(bla: dict, name: str, est: np.ndarray, std: np.ndarray, t95: np.ndarray,
               truth: float) -> dict:
    """Bias and coverage against the oracle BLA target (:func:`bla_targets`), the offset
    of that target from the (linearised) plant and the bias the noise weighting predicts
    (its BLA target's offset), all over the empirical std of ``est``."""
    emp = est.std(ddof=1)
    t_or, t_no = bla["oracle"]["values"][name], bla["noise"]["values"][name]
    return {"bias_over_std_bla": float((est.mean() - t_or) / emp),
            "coverage_95_bla": float(np.mean(np.abs(est - t_or) <= t95 * std)),
            "bla_target_minus_truth_over_std": float((t_or - truth) / emp),
            "noise_weighted_bla_target_over_std": float((t_no - t_or) / emp)}


def _on_truth(est: np.ndarray, truth: np.ndarray) -> dict:
    """Slope and correlation of the estimates on the runs' own (linearised) truths, where
    those vary (``C_w`` under friction: the equivalent damping of each run)."""
    if np.ptp(truth) <= 0:
        return {}
    c = np.cov(est, truth)
    return {"slope_on_truth": float(c[0, 1] / c[1, 1]),
            "correlation_with_truth": float(c[0, 1] / np.sqrt(c[0, 0] * c[1, 1]))}


def summarize_fits(recs: list[dict]) -> dict:
    """Per fit: bias, std ratio, coverage, CRB efficiency, cost, verdicts, detector."""
    out = {}
    truth = [r["truth"] for r in recs]
    mean_truth = {k: float(np.mean([t[k] for t in truth])) for k in truth[0]}
    bla = bla_targets(recs, recs[0]["fits"]["default/sml"]["free"])
    for name, fk, cfg, _cost in RUNS:
        if name not in recs[0]["fits"]:
            continue
        fr = [r["fits"][name] for r in recs]
        free = fr[0]["free"]
        est, std = np.array([x["est"] for x in fr]), np.array([x["std"] for x in fr])
        crb_rep = np.array([x["crb"] for x in fr])
        tv = np.array([[t[n] for n in free] for t in truth])
        t95 = np.array([x["t95"] for x in fr])[:, None]
        err = est - tv
        emp = est.std(0, ddof=1)  # scatter of the estimates (as the reported std claims)
        rows = [1] if cfg == "g2" else [0, 1, 2]
        G = np.array([r["frf"][fk]["G"] for r in recs])
        crb_mc = _mc_crb(G, mean_truth, rows, free)
        cost, exp_ = np.array([x["cost"] for x in fr]), np.array([x["expected"] for x in fr])
        z = np.array([x["z"] for x in fr])
        out[name] = {
            "parameters": {n: {
                "bias_over_std": float(err[:, j].mean() / emp[j]),
                "std_ratio": float(emp[j] / np.sqrt(np.mean(std[:, j] ** 2))),
                "coverage_95": float(np.mean(np.abs(err[:, j]) <= t95[:, 0] * std[:, j])),
                "std_over_crb_mc": float(emp[j] / crb_mc[n]),
                "std_over_crb_reported": float(emp[j] / np.sqrt(np.mean(crb_rep[:, j] ** 2))),
                "empirical_std": float(emp[j]), "crb_mc": crb_mc[n],
                "error_std_ratio": float(err[:, j].std(ddof=1)
                                         / np.sqrt(np.mean(std[:, j] ** 2))),
                "variance_dispersion": float(np.var(std[:, j] ** 2)
                                             / np.mean(std[:, j] ** 2) ** 2),
                **_on_truth(est[:, j], tv[:, j]),
                **(_bla_stats(bla, n, est[:, j], std[:, j], t95[:, 0], mean_truth[n])
                   if cfg != "g2" else {}),
            } for j, n in enumerate(free)},
            "cost_ratio": float(cost.mean() / exp_.mean()),
            "z_mean": float(z.mean()), "z_std": float(z.std(ddof=1)),
            "cost_std_empirical": float(cost.std(ddof=1)),
            "cost_std_reported_mean": float(np.mean([x["cost_std"] for x in fr])),
            "model_error_fraction": float(np.mean([x["model_error"] for x in fr])),
            "beyond_nonlinear_fraction": float(np.mean([x["beyond_nonlinear"] for x in fr])),
            "detector_fired_fraction": float(np.mean([x["nonlinear"] for x in fr])),
            "realization_level_fraction": float(np.mean([x["method"] == "realizations"
                                                         for x in fr])),
            "converged_fraction": float(np.mean([x["converged"] for x in fr])),
            "cpu_seconds_mean": float(np.mean([x["seconds"] for x in fr])),
        }
        if len(fr[0]["T"]):  # the rank-one fits: the estimated T_k, median per line
            T = np.array([x["T"] for x in fr])
            out[name]["T_median_re"] = np.median(T.real, axis=0).tolist()
            out[name]["T_median_im"] = np.median(T.imag, axis=0).tolist()
    out["bla"] = bla
    return out


def run_case(runs: int, coulomb: float, seed: int, transient_periods: int = 1,
             slow_loop: bool = False, frf_only: bool = False, starts: int = 4,
             workers: int = 2, noise: dict | None = None,
             fits: list[str] | None = None) -> dict:
    """``runs`` experiments of one case, on ``workers`` processes; the summaries
    (``fits``: the :data:`RUNS` names to fit, default all but :data:`ON_REQUEST`;
    ``default/sml`` always)."""
    names = [r[0] for r in RUNS]
    fits = ([n for n in names if n not in ON_REQUEST] if fits is None
            else ["default/sml"] + [f for f in fits if f != "default/sml"])
    unknown = [f for f in fits if f not in names]
    if unknown:
        raise SystemExit(f"--fits: unknown {', '.join(unknown)}; choose {', '.join(names)}")
    if "default/rank1_oracle" in fits and "default/rank1" not in fits:
        fits = [*fits, "default/rank1"]  # the oracle's s_k and T_k are its mean
    case = {"coulomb": coulomb, "seed": seed, "transient_periods": transient_periods,
            "slow_loop": slow_loop, "frf_only": frf_only, "starts": starts,
            "noise": noise or {}, "fits": fits}
    with ProcessPoolExecutor(workers) as ex:
        recs = list(ex.map(run_one, [(i, case) for i in range(runs)], chunksize=4))
        if "default/rank1_oracle" in fits and not frf_only:
            s = np.mean([r["fits"]["default/rank1"]["s"] for r in recs], axis=0)
            T = np.mean([r["fits"]["default/rank1"]["T"] for r in recs], axis=0)
            jobs = [(r["frf_data"], case, s, T) for r in recs]
            for r, rec in zip(recs, ex.map(refit_oracle, jobs, chunksize=4), strict=True):
                r["fits"]["default/rank1_oracle"] = rec
    out = {"case": case, "runs": runs, "frf": summarize_frfs(recs)}
    if not frf_only:
        out["fits"] = summarize_fits(recs)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="experiments per case")
    ap.add_argument("--coulomb", type=float, action="append",
                    help="Coulomb torque(s) [N m] (default: 0 and the simulator default)")
    ap.add_argument("--seed", type=int, default=170_000, help="seed of the first experiment")
    ap.add_argument("--transient-periods", type=int, default=1)
    ap.add_argument("--slow-loop", action="store_true",
                    help="controller with a 7.3 s wheel-speed loop (SLOW_CONTROLLER), input "
                         "noise 2 mA and wheel-speed noise 5 mrad/s")
    ap.add_argument("--frf-only", action="store_true", help="estimate only, no fits")
    ap.add_argument("--starts", type=int, default=4, help="optimiser starts of each fit")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fits", help="comma-separated fits to run (default all but "
                    f"{', '.join(ON_REQUEST)}): "
                    + ", ".join(r[0] for r in RUNS))
    args = ap.parse_args(argv)
    cases = args.coulomb if args.coulomb is not None else [0.0, SimSettings().coulomb]
    noise = {"input_noise": 0.002, "wheel_noise": 0.005} if args.slow_loop else None
    t0 = time.time()
    result = {"benchmark": "mc_sml", "true": TRUE.as_dict(), "cases": {}}
    for cc in cases:
        result["cases"][f"coulomb={cc:g}"] = run_case(
            args.runs, cc, args.seed, args.transient_periods, args.slow_loop, args.frf_only,
            args.starts, args.workers, noise,
            None if args.fits is None else args.fits.split(","))
    result["seconds"] = round(time.time() - t0, 1)
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
