"""Maximum-likelihood fit of the physical parameters to an FRF (paper eq. 31)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import scipy.optimize
import scipy.stats

from cubli_sysid import edge as models
from cubli_sysid.edge.params import FIT_PARAMETERS, NOMINAL, OUTPUTS, PARAM_INFO, EdgeParams
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.result import FitResult, _num
from cubli_sysid.fit.validation import VERDICT_Z, cost_validation, nonlinear_ratio
from cubli_sysid.fit.weighting import _select_outputs, bootstrap_total_weighting, make_weighting
from cubli_sysid.frf.data import FRFData

#: Default free parameters (K_m fixed from the parameter file: the datasheet value).
DEFAULT_FREE: tuple[str, ...] = ("C_w", "Theta", "Theta_w", "l_h")


#: Covariance methods accepted by :func:`fit_frf`.
UNCERTAINTY: tuple[str, ...] = ("auto", "lines", "realizations")


#: Upper bound of the fitted delay [s].
TAU_MAX = 0.2


#: Positive parameters stay within a factor exp(LOG_RANGE) = 1000 of their start.
LOG_RANGE = math.log(1e3)


# --------------------------------------------------------------------------- set-up


def resolve_free(
    free: Sequence[str] | None, fixed: Mapping[str, float] | None, delay: bool
) -> tuple[str, ...]:
    """The free parameter set from ``free`` (default :data:`DEFAULT_FREE`), ``fixed`` and
    ``delay``; unknown names are CubliErrors listing the known ones."""
    fixed = dict(fixed or {})
    unknown = [n for n in fixed if n not in PARAM_INFO]
    if unknown:
        raise CubliError(
            f"--fix: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(PARAM_INFO)}"
        )
    names = list(DEFAULT_FREE if free is None else free)
    if not names and free is not None:
        raise CubliError("--free: no parameter given")
    unknown = [n for n in names if n not in FIT_PARAMETERS]
    if unknown:
        raise CubliError(
            f"--free: unknown or unfittable parameter(s) {', '.join(unknown)}; "
            f"fittable: {', '.join(FIT_PARAMETERS)}"
        )
    if len(set(names)) != len(names):
        raise CubliError(f"--free: parameter listed twice in {', '.join(names)}")
    if delay and "tau" in fixed:
        raise CubliError("--delay fits tau, but --fix also holds it: give one of them")
    if delay and "tau" not in names:
        names.append("tau")
    names = [n for n in names if n not in fixed]
    if not names:
        raise CubliError("no free parameters left after --fix")
    return tuple(names)


# --------------------------------------------------------------------------- optimiser


class _Problem:
    """Whitened residuals and Jacobian in the optimiser's coordinates."""

    def __init__(self, frf, rows, model_rows, weighting, start, free):
        self.fs = float(frf.fs)
        self.f = np.asarray(frf.f, dtype=float)
        self.G_hat = frf.G[rows]  # (ny, F)
        self.model_rows = list(model_rows)
        self.Linv = np.linalg.inv(weighting.chol)  # (F, ny, ny)
        self.start = start
        self.free = tuple(free)
        self.T = 1.0 / self.fs
        ref = []
        for n in self.free:
            v = getattr(start, n)
            if n == "tau":
                ref.append(self.T)
            else:
                ref.append(v if v > 0 else getattr(NOMINAL, n))
        self.ref = np.array(ref)
        self.is_tau = np.array([n == "tau" for n in self.free])
        self.n_eval = 0

    def params(self, x: np.ndarray) -> EdgeParams:
        vals = np.where(self.is_tau, x * self.T, self.ref * np.exp(np.where(self.is_tau, 0, x)))
        return self.start.replace(**{n: float(v) for n, v in zip(self.free, vals, strict=True)})

    def x_of(self, p: EdgeParams) -> np.ndarray:
        v = np.array([getattr(p, n) for n in self.free])
        with np.errstate(divide="ignore"):
            return np.where(self.is_tau, v / self.T, np.log(np.maximum(v, 1e-300) / self.ref))

    def dparam_dx(self, p: EdgeParams) -> np.ndarray:
        v = np.array([getattr(p, n) for n in self.free])
        return np.where(self.is_tau, self.T, v)

    def whiten(self, e: np.ndarray) -> np.ndarray:
        """``L_k^-1 e_k`` for e of shape (..., ny, F) -> (..., ny, F)."""
        return np.einsum("fij,...jf->...if", self.Linv, e)

    @staticmethod
    def stack(w: np.ndarray) -> np.ndarray:
        return np.concatenate([w.real.reshape(*w.shape[:-2], -1),
                               w.imag.reshape(*w.shape[:-2], -1)], axis=-1)

    def model(self, p: EdgeParams) -> np.ndarray:
        return models.frf_sampled(p, self.f, self.fs)[self.model_rows]

    def residual(self, x: np.ndarray) -> np.ndarray:
        self.n_eval += 1
        try:
            p = self.params(x)
        except CubliError:  # left the physical domain (e.g. Theta <= Theta_w)
            return np.full(2 * self.G_hat.size, 1e6)
        return self.stack(self.whiten(self.G_hat - self.model(p)))

    def jac_physical(self, p: EdgeParams) -> np.ndarray:
        """Jacobian of the stacked whitened residual w.r.t. the physical free parameters."""
        _, dG = models.frf_sampled_sensitivity(p, self.f, self.fs, self.free)
        Dw = -self.whiten(dG[:, self.model_rows, :])  # (n, ny, F)
        return self.stack(Dw).T  # (2 ny F, n)

    def jac(self, x: np.ndarray) -> np.ndarray:
        p = self.params(x)
        return self.jac_physical(p) * self.dparam_dx(p)[None, :]


def _starts(problem: _Problem, n_starts: int, seed: int) -> list[np.ndarray]:
    """The given start and ``n_starts - 1`` deterministic spreads around it (a factor
    of up to 2 either way in every positive parameter, tau within 0..2 samples)."""
    x0 = problem.x_of(problem.start)
    out = [x0]
    rng = np.random.default_rng(seed)
    for _ in range(max(0, n_starts - 1)):
        step = rng.uniform(-math.log(2.0), math.log(2.0), x0.size)
        x = np.where(problem.is_tau, rng.uniform(0.0, 2.0, x0.size), x0 + step)
        out.append(x)
    return out


def fit_frf(
    frf: FRFData,
    start: EdgeParams = NOMINAL,
    free: Sequence[str] | None = None,
    fixed: Mapping[str, float] | None = None,
    outputs: Sequence[str] | None = None,
    weight: str | None = None,
    delay: bool = False,
    nominal: EdgeParams | None = None,
    n_starts: int = 4,
    seed: int = 0,
    max_nfev: int = 200,
    n_boot: int = 4000,
    uncertainty: str = "auto",
    frf_file: str | None = None,
    frf_sha256: str | None = None,
) -> FitResult:
    """Fit the sampled-data edge model to an FRF by minimising ``V_ML`` (paper eq. 31).

    Parameters
    ----------
    frf : FRFData
        Estimated FRF ``u -> outputs`` with its (co)variances.
    start : EdgeParams
        Start values; the fixed parameters keep these values (unless in ``fixed``).
    free : sequence of str, optional
        Free parameters (any of :data:`cubli_sysid.models.FIT_PARAMETERS`); default
        :data:`DEFAULT_FREE` (K_m fixed: the datasheet value).
    fixed : mapping, optional
        ``{name: value}`` set before fitting and held (removed from the free set).
    outputs : sequence of str, optional
        FRF rows fitted (default: all model outputs of the FRF).
    weight : {"auto", "total", "noise"}, optional
        Weighting of the cost (module docstring); default "auto".
    delay : bool
        Also fit the input delay ``tau`` [s] (bounded to 0 .. 0.2 s). The other free
        parameters are searched within a factor 1000 of their start.
    nominal : EdgeParams, optional
        Reference values for the report (default ``start``).
    n_starts : int
        Starts tried: ``start`` plus ``n_starts - 1`` deterministic spreads of up to a
        factor 2 around it; the lowest cost wins.
    seed : int
        Seed of the spread starts.
    max_nfev : int
        Evaluation budget of each start.
    n_boot : int
        Draws of the linearised bootstrap that gives the covariance and the expected
        cost under the total weighting (see :func:`bootstrap_total_weighting`).
    uncertainty : {"auto", "lines", "realizations"}
        Covariance reported. ``lines``: the per-line form (sandwich with the total
        covariance, or the bootstrap for the total weighting), which treats lines as
        independent. ``realizations``: the scatter of the per-realization FRFs projected
        onto the parameters (``R - 1`` degrees of freedom), which also holds when the
        nonlinear distortions are correlated over the lines (Coulomb friction: the
        equivalent damping changes from realization to realization). ``auto``:
        ``realizations`` for the noise weighting when the total variance significantly
        exceeds the noise variance (:func:`nonlinear_ratio`), else ``lines``.
    frf_file, frf_sha256 : str, optional
        Recorded in the result.

    Returns
    -------
    FitResult

    Raises
    ------
    CubliError
        Unknown names, an unidentifiable free set (message names the invariance and
        what to fix), a weighting the data cannot support.
    """
    if uncertainty not in UNCERTAINTY:
        raise CubliError(f"--uncertainty: unknown method {uncertainty!r}; choose "
                         f"{', '.join(UNCERTAINTY)}")
    if uncertainty == "realizations" and (frf.G_realizations is None
                                          or frf.G_realizations.shape[0] < 2):
        raise CubliError("--uncertainty realizations: the FRF has no per-realization "
                         "FRFs (G_realizations) from at least 2 realizations")
    fixed = dict(fixed or {})
    free_t = resolve_free(free, fixed, delay)
    try:
        start = start.replace(**{k: float(v) for k, v in fixed.items()})
    except (TypeError, ValueError) as exc:
        raise CubliError(f"--fix: {exc}") from None
    nominal = start if nominal is None else nominal
    rows = _select_outputs(frf, outputs)
    out_names = tuple(frf.outputs[r] for r in rows)
    model_rows = [OUTPUTS.index(o) for o in out_names]
    n_starts = int(n_starts)
    if n_starts < 1:
        raise CubliError(f"--starts must be >= 1, got {n_starts}")

    ident = models.identifiability(start, free_t, frf.f, frf.fs, outputs=model_rows)
    if not ident.identifiable:
        raise CubliError(f"cannot fit {', '.join(free_t)} from {', '.join(out_names)}: "
                         f"{ident.message}")
    weighting = make_weighting(frf, rows, "auto" if weight is None else weight)
    prob = _Problem(frf, rows, model_rows, weighting, start, free_t)

    lb = np.where(prob.is_tau, 0.0, -LOG_RANGE)
    ub = np.where(prob.is_tau, TAU_MAX / prob.T, LOG_RANGE)
    runs, results = [], []
    for i, x0 in enumerate(_starts(prob, n_starts, seed)):
        x0 = np.clip(x0, lb, ub)
        res = scipy.optimize.least_squares(
            prob.residual, x0, jac=prob.jac, bounds=(lb, ub), method="trf",
            x_scale=1.0, xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=max_nfev,
        )
        cost = float(2.0 * res.cost)
        runs.append({"start": i, "cost": cost, "status": int(res.status), "nfev": int(res.nfev),
                     "message": str(res.message)})
        results.append((res, cost))
    ok = [rc for rc in results if rc[0].status > 0]
    converged = bool(ok)
    # the lowest cost among the converged starts, else the lowest cost found
    best = min(ok or results, key=lambda rc: rc[1])
    res, cost = best
    p_hat = prob.params(res.x)
    n = len(free_t)

    # uncertainty over lines: sandwich with the plug-in total covariance, or bootstrap
    Jp = prob.jac_physical(p_hat)  # (2 ny F, n) whitened, physical units
    G_model_hat = prob.model(p_hat)
    H = Jp.T @ Jp
    ny, F = len(rows), frf.f.size
    Dw = Jp[: ny * F] + 1j * Jp[ny * F:]  # complex whitened Jacobian, (ny F, n)
    Dw = Dw.reshape(ny, F, n)
    Sw = weighting.S_white  # (F, ny, ny)
    Mid = 0.5 * np.real(np.einsum("ifa,fij,jfb->ab", np.conj(Dw), Sw, Dw))
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        Hinv = np.full((n, n), np.nan)
    if weighting.key == "noise":
        # W independent of S and of e: the plug-in sandwich is unbiased given W
        cov = Hinv @ Mid @ Hinv
        trace_total = float(np.sum(np.real(np.einsum("fii->f", Sw))))
        expected = trace_total - float(np.trace(Hinv @ Mid))
        cost_std = float(math.sqrt(np.sum(weighting.line_var)))
    else:
        # weights and plug-in covariance are the same R - 1 dof sample variances:
        # linearised parametric bootstrap of (weights, FRF errors) at this Jacobian
        _, dG = models.frf_sampled_sensitivity(p_hat, prob.f, prob.fs, free_t)
        J = -np.moveaxis(dG[:, model_rows, :], 0, -1)  # (ny, F, n)
        S = frf.cov_total[:, rows][:, :, rows]
        cov, expected, cost_std = bootstrap_total_weighting(
            np.moveaxis(J, 1, 0), S, weighting.dof, n_boot, seed
        )
    cov_lines = 0.5 * (cov + cov.T)
    # realization level: each realization's FRF projected onto the parameters
    cov_real = None
    if frf.G_realizations is not None and frf.G_realizations.shape[0] >= 2:
        Dg = prob.whiten(frf.G_realizations[:, rows] - G_model_hat[None])  # (R, ny, F)
        g = Dw.reshape(ny * F, n).conj().T @ Dg.reshape(Dg.shape[0], ny * F).T
        d_r = np.linalg.solve(H, np.real(g)).T  # (R, n): the same normal equations
        cov_real = np.atleast_2d(np.cov(d_r.T, ddof=1)) / d_r.shape[0]
    nl_ratio, nl_limit = nonlinear_ratio(frf, rows)
    method = uncertainty
    if method == "auto":
        method = ("realizations" if (weighting.key == "noise" and cov_real is not None
                                     and nl_ratio > nl_limit) else "lines")
    cov = cov_lines
    if method == "realizations":
        # variances from the scatter of the R realizations (they hold the distortions),
        # correlations from the lines: an R - 1 dof sample covariance of n > R - 1
        # parameters is singular and would claim some combinations known exactly
        d = np.sqrt(np.clip(np.diag(cov_real), 0.0, None))
        dl = np.sqrt(np.clip(np.diag(cov_lines), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            corr = cov_lines / np.outer(dl, dl)
        cov = np.outer(d, d) * np.where(np.isfinite(corr), corr, 0.0)
    if method == "realizations" and weighting.key == "noise":
        # the fit removes the part of the error in the span of the Jacobian: its size
        # from the same realization-level covariance, E ||P e||^2 = tr(H cov)
        expected = trace_total - float(np.trace(H @ cov_real))
    std = {name: float(math.sqrt(cov[i, i])) if cov[i, i] >= 0 else float("nan")
           for i, name in enumerate(free_t)}
    validation = cost_validation(frf, rows, weighting, prob.Linv, cost, float(expected),
                                 cost_std, nl_ratio, nl_limit)
    verdict = validation["verdict"]

    at_bound = [name for name, xi, lo, hi in zip(free_t, res.x, lb, ub, strict=True)
                if xi <= lo + 1e-6 or xi >= hi - 1e-6]
    if converged:
        message = (f"converged ({res.message.rstrip('.')}); best of {n_starts} start(s), "
                   f"{sum(r['status'] > 0 for r in runs)} converged")
    else:
        message = f"did not converge from any of {n_starts} start(s): {res.message}"
    if at_bound:
        message += (f"; {', '.join(at_bound)} at a bound (tau 0 .. {TAU_MAX:g} s, others "
                    f"within a factor {math.exp(LOG_RANGE):.0f} of the start): "
                    "its std is not meaningful")

    warnings_ = []
    poor = [name for name in free_t
            if not (std[name] <= 0.5 * abs(getattr(p_hat, name))) and name != "tau"]
    if poor:
        warnings_.append(
            f"{', '.join(poor)} poorly determined from {', '.join(out_names)} (relative std "
            "above 50 % or undefined): fix one of them from an independent source or fit "
            "more outputs"
        )
    if at_bound:
        warnings_.append(f"{', '.join(at_bound)} ended at a bound of the search range")
    if uncertainty == "auto" and cov_real is None and weighting.key == "noise" \
            and nl_ratio > nl_limit:
        warnings_.append(
            "nonlinear distortions show (total/noise variance "
            f"{nl_ratio:.2f} > {nl_limit:.2f}) but the FRF has no per-realization FRFs: "
            "the per-line uncertainty may be off when the distortions are correlated over "
            "the lines"
        )
    if validation["within_nonlinear"]:
        warnings_.append(validation["detail"])
    if not converged:
        warnings_.append("the optimiser did not converge; the values are the best found")
    def _stds(c):
        return None if c is None else {nm: _num(math.sqrt(max(c[i, i], 0.0)))
                                       for i, nm in enumerate(free_t)}

    unc = {
        "method": method,
        "requested": uncertainty,
        "dof": (int(frf.realizations) - 1) if method == "realizations" else None,
        "t95": _num(float(scipy.stats.t.ppf(0.975, int(frf.realizations) - 1))
                    if method == "realizations" else 1.959963984540054),
        "nonlinear_ratio": _num(nl_ratio),
        "nonlinear_limit": _num(nl_limit),
        "std_lines": _stds(cov_lines),
        "std_realizations": _stds(cov_real),
        "description": {
            "lines": ("sandwich over lines with the total covariance (lines independent)"
                      if weighting.key == "noise" else
                      "linearised bootstrap of the sample-variance weights over lines"),
            "realizations": (f"scatter of the R = {frf.realizations} per-realization FRFs "
                             "projected onto the parameters (R - 1 degrees of freedom)"),
        }[method],
    }
    G_model = G_model_hat
    rv = (frf.var_total if weighting.key == "total" else frf.var_noise)[rows]
    settings = {
        "free": list(free_t),
        "fixed": {k: float(v) for k, v in fixed.items()},
        "outputs": list(out_names),
        "weight_requested": "auto" if weight is None else weight,
        "delay": "tau" in free_t,
        "n_starts": n_starts,
        "seed": seed,
        "max_nfev": max_nfev,
        "n_boot": n_boot if weighting.key == "total" else None,
        "uncertainty": uncertainty,
        "realizations": int(frf.realizations),
        "periods": int(frf.periods),
        "n_lines": int(F),
        "verdict_z": VERDICT_Z,
        "identifiability": ident.message,
    }
    return FitResult(
        params=p_hat, start=start, nominal=nominal, free=free_t, covariance=cov, std=std,
        cost=cost, expected_cost=float(expected), cost_std=cost_std, verdict=verdict,
        outputs=out_names, lines=np.asarray(frf.lines), f=np.asarray(frf.f), fs=float(frf.fs),
        G_hat=frf.G[rows], G_model=G_model, residual_var=rv, converged=converged,
        message=message, weighting=weighting, settings=settings, starts=runs,
        warnings=warnings_, uncertainty=unc, validation=validation, frf_file=frf_file,
        frf_sha256=frf_sha256, at_bound=tuple(at_bound),
    )


def params_from_fit(doc: Mapping) -> EdgeParams:
    """The fitted :class:`EdgeParams` of a fit JSON document (see :func:`read_fit_json`)."""
    return EdgeParams(**{k: v["value"] for k, v in doc["parameters"].items()})
