"""Maximum-likelihood fit of physical parameters to an FRF (sample ML or paper eq. 31).

The fit works on the elements of ``vec(G)`` (column-major, element ``(i, j)`` at
``i + ny j``) through the model interface of :mod:`cubli_sysid.models`: the edge model is
``nu = 1``, where the elements are the outputs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from cubli_sysid.edge.plant import EDGE_MODEL, TAU_MAX
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.crb import crb_from_frf, scaled_covariance
from cubli_sysid.fit.distortion import (
    RankOneSMLProblem,
    distortion_for_fit,
    rank_one_weighting,
    resolve_distortion,
)
from cubli_sysid.fit.problem import LOG_RANGE, _Problem, _vec  # noqa: F401 (re-exported)
from cubli_sysid.fit.result import FitResult, _num
from cubli_sysid.fit.sml import SMLProblem, resolve_cost, sml_weighting_frf
from cubli_sysid.fit.validation import VERDICT_Z, cost_validation, nonlinear_ratio
from cubli_sysid.fit.weighting import (
    Weighting,
    _select_outputs,
    bootstrap_total_weighting,
    make_weighting,
    singular_noise_lines,
)
from cubli_sysid.frf.data import FRFData
from cubli_sysid.models import PlantModel, get_model, model_for

#: Default free parameters of the edge model (K_m fixed from the parameter file: the
#: datasheet value); other models give theirs as ``default_free``.
DEFAULT_FREE: tuple[str, ...] = EDGE_MODEL.default_free


#: Covariance methods accepted by :func:`fit_frf`.
UNCERTAINTY: tuple[str, ...] = ("auto", "lines", "realizations")




# --------------------------------------------------------------------------- set-up


def resolve_free(
    free: Sequence[str] | None, fixed: Mapping[str, float] | None, delay: bool,
    model: PlantModel = EDGE_MODEL,
) -> tuple[str, ...]:
    """The free parameter set from ``free`` (default the model's ``default_free``),
    ``fixed`` and ``delay``; unknown names are CubliErrors listing the known ones."""
    fixed = dict(fixed or {})
    known = model.param_info
    unknown = [n for n in fixed if n not in known]
    if unknown:
        raise CubliError(
            f"--fix: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(known)}"
        )
    names = list(model.default_free if free is None else free)
    if not names and free is not None:
        raise CubliError("--free: no parameter given")
    unknown = [n for n in names if n not in model.fit_parameters]
    if unknown:
        raise CubliError(
            f"--free: unknown or unfittable parameter(s) {', '.join(unknown)}; "
            f"fittable: {', '.join(model.fit_parameters)}"
        )
    if len(set(names)) != len(names):
        raise CubliError(f"--free: parameter listed twice in {', '.join(names)}")
    if delay and "tau" not in model.fit_parameters:
        raise CubliError(f"--delay: the {model.name} model has no input delay tau")
    if delay and "tau" in fixed:
        raise CubliError("--delay fits tau, but --fix also holds it: give one of them")
    if delay and "tau" not in names:
        names.append("tau")
    names = [n for n in names if n not in fixed]
    if not names:
        raise CubliError("no free parameters left after --fix")
    return tuple(names)


def _starts(problem: _Problem, n_starts: int, seed: int) -> list[np.ndarray]:
    """The given start and ``n_starts - 1`` deterministic spreads around it (a factor
    of up to 2 either way in every positive parameter, linear ones (tau) within 0 to 2
    of their unit step: 0 .. 2 samples)."""
    x0 = problem.x_of(problem.start)
    out = [x0]
    rng = np.random.default_rng(seed)
    for _ in range(max(0, n_starts - 1)):
        step = rng.uniform(-math.log(2.0), math.log(2.0), x0.size)
        x = np.where(problem.is_tau, rng.uniform(0.0, 2.0, x0.size), x0 + step)
        out.append(x)
    return out


@dataclass(frozen=True)
class _Optimum:
    """The best of the starts: optimiser result, cost, runs, convergence, bounds; ``first``
    the optimum of the plain SML fit a rank-one refit started from (else None)."""

    res: Any
    cost: float
    runs: list
    converged: bool
    lb: np.ndarray
    ub: np.ndarray
    first: _Optimum | None = None

    @property
    def all_runs(self) -> list:
        """Every start of both stages, each with its ``stage`` when there are two."""
        if self.first is None:
            return self.runs
        return ([{**r, "stage": "sample ML"} for r in self.first.runs]
                + [{**r, "stage": "rank-one refit"} for r in self.runs])


def _optimise(prob: _Problem, n_starts: int, seed: int, max_nfev: int,
              starts: Sequence[tuple[str, np.ndarray]] | None = None) -> _Optimum:
    """Minimise the whitened cost from every start (trust-region least squares): the
    given ``(label, x)`` starts, else :func:`_starts`."""
    lb, ub = prob.bounds()
    runs, results = [], []
    if starts is None:
        starts = [("", x) for x in _starts(prob, n_starts, seed)]
    for i, (label, x0) in enumerate(starts):
        x0 = np.clip(x0, lb, ub)
        try:
            prob.params(x0)
        except CubliError as exc:  # a spread start outside the physical domain
            runs.append({"start": i, "cost": None, "status": -1, "nfev": 0,
                         "message": f"skipped: {exc}"})
            continue
        res = scipy.optimize.least_squares(
            prob.residual, x0, jac=prob.jac, bounds=(lb, ub), method="trf",
            x_scale=1.0, xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=max_nfev,
        )
        cost = float(2.0 * res.cost)
        runs.append({"start": i, "cost": cost, "status": int(res.status), "nfev": int(res.nfev),
                     "message": str(res.message)})
        if label:
            runs[-1]["from"] = label
        results.append((res, cost))
    ok = [rc for rc in results if rc[0].status > 0]
    # the lowest cost among the converged starts, else the lowest cost found
    res, cost = min(ok or results, key=lambda rc: rc[1])
    return _Optimum(res, cost, runs, bool(ok), lb, ub)


# --------------------------------------------------------------------------- uncertainty


@dataclass(frozen=True)
class _Uncertainty:
    """Covariances of the estimate and the cost statistics they imply."""

    cov: np.ndarray
    cov_lines: np.ndarray
    cov_real: np.ndarray | None
    method: str
    expected: float
    cost_std: float
    nl_ratio: float
    nl_limit: float


def _line_covariance(frf: FRFData, prob: _Problem, weighting: Weighting, rows: list[int],
                     p_hat, n_boot: int, seed: int) -> tuple:
    """Covariance over lines: sandwich (noise weighting) or bootstrap (total weighting).

    Returns ``(cov_lines, expected, cost_std, trace_total, H, Dw)``.
    """
    Jp = prob.jac_physical(p_hat)  # (2 n_rows F, n) whitened, physical units
    H = Jp.T @ Jp
    ny, F, n = len(rows), frf.f.size, len(prob.free)
    Dw = (Jp[: ny * F] + 1j * Jp[ny * F:]).reshape(ny, F, n)  # complex whitened Jacobian
    Sw = weighting.S_white  # (F, ny, ny)
    Mid = 0.5 * np.real(np.einsum("ifa,fij,jfb->ab", np.conj(Dw), Sw, Dw))
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        Hinv = np.full((n, n), np.nan)
    trace_total = float(np.sum(np.real(np.einsum("fii->f", Sw))))
    if weighting.key == "noise":
        # W independent of S and of e: the plug-in sandwich is unbiased given W
        cov = Hinv @ Mid @ Hinv
        expected = trace_total - float(np.trace(Hinv @ Mid))
        cost_std = float(math.sqrt(np.sum(weighting.line_var)))
    else:
        # weights and plug-in covariance are the same R - 1 dof sample variances:
        # linearised parametric bootstrap of (weights, FRF errors) at this Jacobian
        J = -np.moveaxis(prob.sensitivity(p_hat, prob.free), 0, -1)  # (ny, F, n)
        S = frf.cov_total[:, rows][:, :, rows]
        cov, expected, cost_std = bootstrap_total_weighting(
            np.moveaxis(J, 1, 0), S, weighting.dof, n_boot, seed
        )
    return 0.5 * (cov + cov.T), float(expected), cost_std, trace_total, H, Dw


def _realization_covariance(frf: FRFData, prob: _Problem, rows: list[int], p_hat,
                            H: np.ndarray, Dw: np.ndarray) -> np.ndarray | None:
    """Each realization's FRF projected onto the parameters: their sample covariance."""
    if frf.G_realizations is None or frf.G_realizations.shape[0] < 2:
        return None
    ny, F, n = Dw.shape
    Dg = prob.whiten(frf.vec("G_realizations")[:, rows] - prob.model(p_hat)[None])
    g = Dw.reshape(ny * F, n).conj().T @ Dg.reshape(Dg.shape[0], ny * F).T
    d_r = np.linalg.solve(H, np.real(g)).T  # (R, n): the same normal equations
    return np.atleast_2d(np.cov(d_r.T, ddof=1)) / d_r.shape[0]


def _uncertainty(frf: FRFData, prob: _Problem, weighting: Weighting, rows: list[int], p_hat,
                 uncertainty: str, n_boot: int, seed: int) -> _Uncertainty:
    """The reported covariance: over lines, or from the realizations (see fit_frf)."""
    cov_lines, expected, cost_std, trace_total, H, Dw = _line_covariance(
        frf, prob, weighting, rows, p_hat, n_boot, seed)
    cov_real = _realization_covariance(frf, prob, rows, p_hat, H, Dw)
    nl_ratio, nl_limit = nonlinear_ratio(frf, rows)
    method = uncertainty
    if method == "auto":
        method = ("realizations" if (weighting.key == "noise" and cov_real is not None
                                     and nl_ratio > nl_limit) else "lines")
    cov = cov_lines
    if method == "realizations":
        cov = scaled_covariance(cov_real, cov_lines)  # variances from the realizations
    if method == "realizations" and weighting.key == "noise":
        # the fit removes the part of the error in the span of the Jacobian: its size
        # from the same realization-level covariance, E ||P e||^2 = tr(H cov)
        expected = trace_total - float(np.trace(H @ cov_real))
    return _Uncertainty(cov, cov_lines, cov_real, method, expected, cost_std, nl_ratio,
                        nl_limit)


def _uncertainty_record(u: _Uncertainty, requested: str, weighting: Weighting,
                        free: tuple[str, ...], R: int) -> dict:
    """The ``uncertainty`` entry of the fit JSON."""
    def stds(c):
        return None if c is None else {nm: _num(math.sqrt(max(c[i, i], 0.0)))
                                       for i, nm in enumerate(free)}

    real = u.method == "realizations"
    return {
        "method": u.method,
        "requested": requested,
        "dof": (R - 1) if real else None,
        "t95": _num(float(scipy.stats.t.ppf(0.975, R - 1)) if real else 1.959963984540054),
        "nonlinear_ratio": _num(u.nl_ratio),
        "nonlinear_limit": _num(u.nl_limit),
        "std_lines": stds(u.cov_lines),
        "std_realizations": stds(u.cov_real),
        "description": {
            "lines": ("sandwich over lines with the total covariance (lines independent)"
                      if weighting.key == "noise" else
                      "linearised bootstrap of the sample-variance weights over lines"),
            "realizations": (f"scatter of the R = {R} per-realization FRFs "
                             "projected onto the parameters (R - 1 degrees of freedom)"),
        }[u.method],
    }


# --------------------------------------------------------------------------- messages


def _messages(opt: _Optimum, free: tuple[str, ...], n_starts: int) -> tuple[str, list[str]]:
    """The optimiser's message and the free parameters that ended at a bound."""
    res = opt.res
    at_bound = [name for name, xi, lo, hi in zip(free, res.x, opt.lb, opt.ub, strict=True)
                if xi <= lo + 1e-6 or xi >= hi - 1e-6]
    if opt.converged:
        message = (f"converged ({res.message.rstrip('.')}); best of {n_starts} start(s), "
                   f"{sum(r['status'] > 0 for r in opt.runs)} converged")
    else:
        message = f"did not converge from any of {n_starts} start(s): {res.message}"
    if opt.first is not None:  # the rank-one refit from the plain SML fit
        f = opt.first
        message = (f"rank-one refit from the sample ML optimum: {message}; sample ML fit: "
                   f"best of {len(f.runs)} start(s), "
                   f"{sum(r['status'] > 0 for r in f.runs)} converged")
    if at_bound:
        message += (f"; {', '.join(at_bound)} at a bound (tau 0 .. {TAU_MAX:g} s, others "
                    f"within a factor {math.exp(LOG_RANGE):.0f} of the start): "
                    "its std is not meaningful")
    return message, at_bound


def _warnings(model: PlantModel, p_hat, std: dict, free: tuple[str, ...],
              out_names: tuple[str, ...], at_bound: list[str], u: _Uncertainty,
              requested: str, weighting: Weighting, validation: dict,
              converged: bool) -> list[str]:
    """Poorly determined parameters, bounds, unsupported uncertainty, non-convergence."""
    out = []
    poor = [name for name in free
            if not (std[name] <= 0.5 * abs(model.value(p_hat, name))) and name != "tau"]
    if poor:
        out.append(
            f"{', '.join(poor)} poorly determined from {', '.join(out_names)} (relative std "
            "above 50 % or undefined): fix one of them from an independent source or fit "
            "more outputs"
        )
    if at_bound:
        out.append(f"{', '.join(at_bound)} ended at a bound of the search range")
    if requested == "auto" and u.cov_real is None and weighting.key == "noise" \
            and u.nl_ratio > u.nl_limit:
        out.append(
            "nonlinear distortions show (total/noise variance "
            f"{u.nl_ratio:.2f} > {u.nl_limit:.2f}) but the FRF has no per-realization FRFs: "
            "the per-line uncertainty may be off when the distortions are correlated over "
            "the lines"
        )
    if validation["within_nonlinear"]:
        out.append(validation["detail"])
    if not converged:
        out.append("the optimiser did not converge; the values are the best found")
    return out


def _single_threaded(func):
    """Run ``func`` with the BLAS thread pools limited to one thread: the fit works on
    many small matrices, for which BLAS threads only cost (seen: 10 times slower on a
    loaded machine)."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            return func(*args, **kwargs)

    return wrapper


@_single_threaded
def fit_frf(
    frf: FRFData,
    start: Any = None,
    free: Sequence[str] | None = None,
    fixed: Mapping[str, float] | None = None,
    outputs: Sequence[str] | None = None,
    weight: str | None = None,
    delay: bool = False,
    nominal: Any = None,
    n_starts: int = 4,
    seed: int = 0,
    max_nfev: int = 200,
    n_boot: int = 4000,
    uncertainty: str = "auto",
    frf_file: str | None = None,
    frf_sha256: str | None = None,
    model: PlantModel | str | None = None,
    cost: str = "auto",
    distortion: str = "none",
) -> FitResult:
    """Fit a sampled-data model to an FRF by maximum likelihood (sample ML or eq. 31).

    Parameters
    ----------
    frf : FRFData
        Estimated FRF ``inputs -> outputs`` with its (co)variances.
    start : parameters of the model, optional
        Start values (default the model's nominal); the fixed parameters keep these
        values (unless in ``fixed``).
    free : sequence of str, optional
        Free parameters (any of the model's ``fit_parameters``); default its
        ``default_free`` (edge: :data:`DEFAULT_FREE`, K_m fixed: the datasheet value).
    fixed : mapping, optional
        ``{name: value}`` set before fitting and held (removed from the free set).
    outputs : sequence of str, optional
        FRF outputs fitted, for every input (default: all model outputs of the FRF).
    weight : {"auto", "total", "noise"}, optional
        Weighting of the cost (module docstring); default "auto".
    delay : bool
        Also fit the input delay ``tau`` [s] (bounded to 0 .. 0.2 s). The other free
        parameters are searched within a factor 1000 of their start.
    nominal : parameters of the model, optional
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
    model : PlantModel or str, optional
        The model (or its name in :data:`cubli_sysid.models.MODELS`); default the model
        whose inputs and outputs the FRF has (:func:`cubli_sysid.models.model_for`).
    cost : {"auto", "sml", "paper"}
        ``"sml"``: the sample maximum-likelihood cost, equation errors of the mean spectra
        weighted by their covariance at the model (:mod:`cubli_sysid.fit.sml`; needs the
        FRF's spectra covariances). ``"paper"``: eq. (31), FRF residuals weighted by the
        covariance of ``G_hat`` at ``G_hat``. ``"auto"`` (default): ``"sml"`` where the
        FRF has the spectra covariances, else ``"paper"`` (noted in ``cost_note``).
        ``weight`` chooses the noise or total covariance for either.
    distortion : {"none", "rank1"}
        ``"rank1"``: the sample ML cost weighted by the noise covariance plus a rank-one
        input-referred distortion ``s_k v v^H`` with ``v(eta) = G_0 + (G_0 - G(eta)) T_k``
        (wheel Coulomb friction; :mod:`cubli_sysid.fit.distortion`): ``s_k``, the loop
        response ``T_k`` and ``G_0`` estimated from the FRF's total and noise spectra
        covariances at the plain SML estimate, then the SML refitted from there. Needs
        the SML cost, the noise weighting and one input. Not chosen automatically: under
        wheel friction it understates the ``C_w`` std (docs/validation.md).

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
    if isinstance(model, str):
        model = get_model(model)
    model = model_for(frf.inputs, frf.outputs) if model is None else model
    fixed = dict(fixed or {})
    free_t = resolve_free(free, fixed, delay, model)
    start = model.nominal if start is None else start
    try:
        start = model.with_values(start, fixed)
    except (TypeError, ValueError) as exc:
        raise CubliError(f"--fix: {exc}") from None
    nominal = start if nominal is None else nominal
    rows, model_rows, out_names = _select_outputs(frf, outputs, model)
    n_starts = int(n_starts)
    if n_starts < 1:
        raise CubliError(f"--starts must be >= 1, got {n_starts}")
    ident = model.identifiability(start, free_t, frf.f, frf.fs, rows=model_rows)
    if not ident.identifiable:
        raise CubliError(f"cannot fit {', '.join(free_t)} from {', '.join(out_names)}: "
                         f"{ident.message}")
    cost_key, cost_note = resolve_cost(frf, cost)
    frf, left_out = _drop_singular_lines(frf, rows, weight)
    weighting = make_weighting(frf, rows, "auto" if weight is None else weight)
    dist_key = resolve_distortion(distortion, frf, cost_key, weighting.key)
    prob, opt, p_hat, frf_w, weighting = _minimise(
        frf, rows, model_rows, weighting, start, free_t, model, cost_key, n_starts, seed,
        max_nfev, dist_key)
    u = _uncertainty(frf_w, prob, weighting, rows, p_hat, uncertainty, n_boot, seed)
    std = {name: float(math.sqrt(u.cov[i, i])) if u.cov[i, i] >= 0 else float("nan")
           for i, name in enumerate(free_t)}
    validation = cost_validation(frf_w, rows, weighting, prob.Linv, opt.cost,
                                 float(u.expected), u.cost_std, u.nl_ratio, u.nl_limit)
    message, at_bound = _messages(opt, free_t, len(opt.runs))
    warnings_ = _warnings(model, p_hat, std, free_t, out_names, at_bound, u, uncertainty,
                          weighting, validation, opt.converged)
    if hasattr(model, "fit_warnings"):  # model-specific (the corner model: C_w)
        warnings_ += model.fit_warnings(p_hat, std)
    warnings_ += [left_out] if left_out else []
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
        "n_lines": int(frf.f.size),
        "verdict_z": VERDICT_Z,
        "identifiability": ident.message,
        "cost": cost,
        "distortion": distortion,
    }
    dist = getattr(prob, "distortion", None)
    return FitResult(
        params=p_hat, start=start, nominal=nominal, free=free_t, covariance=u.cov, std=std,
        cost=opt.cost, expected_cost=float(u.expected), cost_std=u.cost_std,
        verdict=validation["verdict"], outputs=out_names, lines=np.asarray(frf.lines),
        f=np.asarray(frf.f), fs=float(frf.fs), G_hat=frf.vec("G")[rows],
        G_model=prob.model(p_hat), residual_var=_residual_var(frf_w, rows, weighting, dist),
        converged=opt.converged,
        message=message, weighting=weighting, settings=settings, starts=opt.all_runs,
        warnings=warnings_,
        uncertainty=_uncertainty_record(u, uncertainty, weighting, free_t,
                                        int(frf.realizations)),
        validation=validation, frf_file=frf_file, frf_sha256=frf_sha256,
        at_bound=tuple(at_bound), model=model, cost_key=cost_key, cost_note=cost_note,
        crb=_crb(frf_w, prob, rows, p_hat),
        distortion=None if dist is None else dist.record(np.asarray(frf.f)),
    )


def _residual_var(frf_w: FRFData, rows: list[int], weighting: Weighting,
                  dist: Any) -> np.ndarray:
    """Per-element variance of the weighting (n_rows, F): ``var_total`` or ``var_noise``
    (for the sample ML cost at the model), with the rank-one distortion the diagonal of
    its weighting covariance."""
    if dist is not None:
        return np.real(np.einsum("fij,fij->if", weighting.chol, np.conj(weighting.chol)))
    return frf_w.vec("var_total" if weighting.key == "total" else "var_noise")[rows]


def _drop_singular_lines(frf: FRFData, rows: list[int],
                         weight: str | None) -> tuple[FRFData, str]:
    """The FRF without the few lines where the noise covariance of the fitted elements is
    singular (an input barely above its noise at a line, a wheel-speed direction the
    period scatter does not see), and the warning that says so. None dropped under the
    total weighting, and none when half the lines or more are singular: the weighting then
    refuses the FRF with the reason."""
    if weight == "total":
        return frf, ""
    bad = singular_noise_lines(frf, rows)
    if bad.size == 0 or 2 * bad.size >= frf.f.size:
        return frf, ""
    keep = np.setdiff1d(np.arange(frf.f.size), bad)
    at = ", ".join(f"{frf.f[k]:g}" for k in bad)
    return frf.select_lines(keep), (
        f"line(s) at {at} Hz left out: the noise covariance of the fitted elements is "
        f"singular there (the input barely above its noise); fitted on the other "
        f"{keep.size} lines")


def _minimise(frf: FRFData, rows: list[int], model_rows: list[int], weighting: Weighting,
              start: Any, free: tuple[str, ...], model: PlantModel, cost_key: str,
              n_starts: int, seed: int, max_nfev: int, distortion: str = "none") -> tuple:
    """Minimise the cost ``cost_key`` (``"paper"``: weights at G_hat, from ``n_starts``
    starts; ``"sml"``: at the model, :class:`cubli_sysid.fit.sml.SMLProblem`, from the
    paper cost's optimum over those starts and from the given start).

    Returns ``(problem, optimum, p_hat, frf_w, weighting)``: for the SML cost ``frf_w`` is
    the FRF with its covariances at the estimate (:func:`sml_weighting_frf`) and
    ``weighting`` the weighting there, which the uncertainty and validation then use as
    fixed weights; for the paper's cost they are ``frf`` and the given weighting. With
    ``distortion="rank1"`` the SML optimum is the preliminary estimate at which the
    distortion variance is estimated, and the rank-one weighted SML cost
    (:class:`cubli_sysid.fit.distortion.RankOneSMLProblem`) is minimised from there.
    """
    if cost_key == "paper":
        prob = _Problem(frf, rows, model_rows, weighting, start, free, model)
        opt = _optimise(prob, n_starts, seed, max_nfev)
        return prob, opt, prob.params(opt.res.x), frf, weighting
    # far from the optimum the weights at the model can lead the SML cost into a poor
    # local minimum (seen: C_w driven to its bound under friction from the nominal
    # start); the paper's cost, whose weights do not move, gets close first
    paper = _Problem(frf, rows, model_rows, weighting, start, free, model)
    near = _optimise(paper, n_starts, seed, max_nfev)
    prob = SMLProblem(frf, rows, model_rows, weighting, start, free, model,
                      key=weighting.key)
    opt = _optimise(prob, n_starts, seed, max_nfev, starts=[
        ("paper optimum", near.res.x), ("start", prob.x_of(prob.start))])
    p_hat = prob.params(opt.res.x)
    if distortion == "rank1":
        dist = distortion_for_fit(frf, rows, prob, p_hat)
        prob = RankOneSMLProblem(frf, rows, model_rows, weighting, start, free, dist, model)
        opt = dataclasses.replace(
            _optimise(prob, 1, seed, max_nfev, starts=[("sample ML optimum", opt.res.x)]),
            first=opt)
        p_hat = prob.params(opt.res.x)
    frf_w = sml_weighting_frf(frf, rows, prob, p_hat)
    w = make_weighting(frf_w, rows, weighting.key)
    if distortion == "rank1":
        w = rank_one_weighting(w, prob.covariance(prob.model(p_hat)),
                               frf_w.cov_total[:, rows][:, :, rows], int(frf.realizations))
    w = Weighting(w.key, w.description, w.dof, w.chol, w.S_white, w.line_var,
                  weighting.note)
    prob.Linv = np.linalg.inv(w.chol)
    return prob, opt, p_hat, frf_w, w


def _crb(frf: FRFData, prob: _Problem, rows: list[int], p_hat: Any) -> np.ndarray:
    """The Cramer-Rao bound of the experiment at the estimate (:func:`crb_from_frf`), from
    the total and noise covariances the fit weighted with."""
    J = np.moveaxis(prob.sensitivity(p_hat, prob.free), 0, -1)  # (m, F, n)
    S = frf.cov_total[:, rows][:, :, rows]
    N = frf.cov_noise[:, rows][:, :, rows]
    n = len(prob.free)
    if frf.realizations < 2 or not (np.all(np.isfinite(S)) and np.all(np.isfinite(N))):
        return np.full((n, n), np.nan)
    try:
        return crb_from_frf(np.swapaxes(J, 0, 1), S, N, int(frf.realizations) - 1)
    except np.linalg.LinAlgError:
        return np.full((n, n), np.nan)


def params_from_fit(doc: Mapping):
    """The fitted parameters of a fit JSON document (see :func:`read_fit_json`), as the
    parameter object of the model it names (``model_name``; edge when absent)."""
    model = get_model(doc.get("model_name", "edge"))
    return model.from_values({k: v["value"] for k, v in doc["parameters"].items()})
