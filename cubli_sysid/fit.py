"""Maximum-likelihood fit of the physical edge parameters to an estimated FRF (paper eq. 31).

The cost is ``V = sum_k e_k^H W_k e_k`` with ``e_k = G_hat(f_k) - G(f_k, eta)`` the complex
residual of the fitted outputs at line ``k`` and ``W_k`` the inverse of an estimated
covariance of ``G_hat(f_k)`` (no factor 1/2). The model ``G`` is the *sampled-data* edge
model of :func:`cubli_sysid.models.frf_sampled` (zero-order hold at the FRF's sample
rate, optional input delay), its Jacobian the analytic one of
:func:`cubli_sysid.models.frf_sampled_sensitivity`.

Weightings (``weight=``):

``"total"``
    per-output total variances ``var_total`` (diagonal ``W_k``). With one output this is
    the paper's fit of ``G_2``. The variances have only ``M = R - 1`` complex degrees of
    freedom, so the weights are random and tied to the plug-in covariance; covariance,
    expected cost and its spread come from a linearised parametric bootstrap of
    (weights, FRF errors) (:func:`bootstrap_total_weighting`). Needs ``R >= 4``.
``"noise"``
    the full ``ny x ny`` noise covariance ``cov_noise`` (``M = R (P-1)`` complex degrees
    of freedom, independent of the realization means). The per-line covariance is the
    sandwich ``H^-1 J' W S W J H^-1`` with ``S = cov_total`` (noise *and* nonlinear
    distortions), unbiased given ``W`` when the lines are independent. When nonlinear
    distortions show, the covariance is instead the scatter of the per-realization FRFs
    projected onto the parameters (see ``uncertainty`` of :func:`fit_frf`).
``"auto"`` (default)
    ``"total"`` for a single output (the paper), ``"noise"`` for several: the full total
    covariance of several outputs from ``R = 4`` realizations (3 degrees of freedom) is
    singular or has no finite inverse mean, so it is never used as a weight.

Validation (:func:`cost_validation`): ``z = (V - E{V}) / std`` for an exact model; when
nonlinear distortions are significant a significant ``z`` is a "model error" only if the
excess also exceeds the distortions' share of ``E{V}`` (a linear model cannot represent
the best linear approximation of a nonlinear closed loop exactly; ``docs/fit.md``).

Physical parameters are optimised in log coordinates (they stay positive), the delay
``tau`` linearly with a lower bound 0; :func:`scipy.optimize.least_squares` minimises the
whitened residuals ``L_k^{-1} e_k`` (``C_k = L_k L_k^H`` the weighting covariance) from
several deterministic starts.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from . import models
from .errors import CubliError
from .frf import FRFData
from .models import FIT_PARAMETERS, NOMINAL, OUTPUTS, PARAM_INFO, EdgeParams

#: Default free parameters (K_m fixed from the parameter file: the datasheet value).
DEFAULT_FREE: tuple[str, ...] = ("C_w", "Theta", "Theta_w", "l_h")
#: Weightings accepted by :func:`fit_frf`.
WEIGHTS: tuple[str, ...] = ("auto", "total", "noise")
#: Schema of the fit JSON.
SCHEMA = "cubli-sysid/fit"
SCHEMA_VERSION = 1
#: Standardised cost excess ``(V - E{V}) / std`` above which the verdict is "model error"
#: (with nonlinear distortions also the excess over their allowance: :func:`cost_validation`).
VERDICT_Z = 3.0
#: Covariance methods accepted by :func:`fit_frf`.
UNCERTAINTY: tuple[str, ...] = ("auto", "lines", "realizations")
#: Upper bound of the fitted delay [s].
TAU_MAX = 0.2
#: Positive parameters stay within a factor exp(LOG_RANGE) = 1000 of their start.
LOG_RANGE = math.log(1e3)


@dataclass(frozen=True)
class Weighting:
    """The weighting of the cost and the matching uncertainty corrections.

    Attributes
    ----------
    key : str
        ``"total"`` or ``"noise"``.
    description : str
        What weights the cost, in words (recorded in the fit JSON).
    dof : int
        Complex degrees of freedom of the weighting covariance.
    chol : ndarray, shape (F, ny, ny), complex
        Lower Cholesky factors ``L_k`` of the weighting covariances ``C_k = W_k^-1``.
    S_white : ndarray, shape (F, ny, ny), complex
        Plug-in covariance of the whitened residual ``L_k^-1 e_k``:
        ``L_k^-1 S_k L_k^-H`` with ``S_k`` the total covariance of ``G_hat``.
    line_var : ndarray, shape (F,)
        Variance of each line's contribution to the cost at the true parameters (used
        for the noise weighting; the total weighting takes it from the bootstrap).
    note : str
        Fallbacks or cautions.
    """

    key: str
    description: str
    dof: int
    chol: np.ndarray
    S_white: np.ndarray
    line_var: np.ndarray
    note: str = ""


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_frf`.

    Attributes
    ----------
    params : EdgeParams
        Fitted parameters (fixed ones as given).
    start : EdgeParams
        Start values (parameter file with ``fixed`` applied).
    nominal : EdgeParams
        Reference values for the "change from nominal" column.
    free : tuple of str
        Free parameters, in the order of ``covariance``.
    covariance : ndarray, shape (n, n)
        Covariance of the free parameters [SI units squared].
    std : dict
        Standard deviation of each free parameter [its unit].
    cost, expected_cost, cost_std : float
        ``V_ML`` at the optimum, its expectation and standard deviation for a correct
        model under the weighting used.
    verdict : str
        ``"consistent"`` or ``"model error"`` (see :func:`cost_validation`).
    outputs : tuple of str
    lines : ndarray of int
    f : ndarray [Hz]
    fs : float [Hz]
    G_hat, G_model : ndarray, shape (ny, F), complex
    residual_var : ndarray, shape (ny, F)
        Per-output variance of the weighting (to normalise residuals).
    converged : bool
    message : str
    weighting : Weighting
    settings : dict
    starts : list of dict
        Start index, final cost and status of every start tried.
    warnings : list of str
        Poorly determined parameters, non-convergence.
    uncertainty : dict
        Covariance method and the alternatives (see :func:`fit_frf`).
    validation : dict
        ``z``, ``z_nonlinear``, nonlinear allowance and verdict detail
        (:func:`cost_validation`).
    frf_file, frf_sha256 : str or None
    at_bound : tuple of str
        Free parameters that ended at a bound of the search range (their std is not
        meaningful).
    """

    params: EdgeParams
    start: EdgeParams
    nominal: EdgeParams
    free: tuple[str, ...]
    covariance: np.ndarray
    std: dict[str, float]
    cost: float
    expected_cost: float
    cost_std: float
    verdict: str
    outputs: tuple[str, ...]
    lines: np.ndarray
    f: np.ndarray
    fs: float
    G_hat: np.ndarray
    G_model: np.ndarray
    residual_var: np.ndarray
    converged: bool
    message: str
    weighting: Weighting
    settings: dict = field(default_factory=dict)
    starts: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    uncertainty: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    frf_file: str | None = None
    frf_sha256: str | None = None
    at_bound: tuple[str, ...] = ()

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the free parameters."""
        s = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)

    @property
    def normalized_residuals(self) -> np.ndarray:
        """``(G_hat - G_model) / sqrt(residual_var)``, shape (ny, F), complex."""
        return (self.G_hat - self.G_model) / np.sqrt(self.residual_var)

    @property
    def cost_z(self) -> float:
        """``(cost - expected_cost) / cost_std``."""
        return (self.cost - self.expected_cost) / self.cost_std

    def table(self) -> list[dict[str, Any]]:
        """Rows for printing: name, value, std, rel_std, unit, nominal, change, free."""
        rows = []
        for name in self.free + tuple(n for n in _TABLE_FIXED if n not in self.free):
            v = getattr(self.params, name)
            nom = getattr(self.nominal, name)
            s = self.std.get(name)
            rows.append(
                {
                    "name": name,
                    "value": v,
                    "std": s,
                    "rel_std": (s / abs(v)) if (s is not None and v != 0) else None,
                    "unit": PARAM_INFO[name].unit,
                    "nominal": nom,
                    "change": ((v - nom) / nom) if nom != 0 else None,
                    "free": name in self.free,
                }
            )
        return rows

    def to_json_dict(self) -> dict[str, Any]:
        """The fit JSON document (format in ``docs/fit.md``)."""
        from . import __version__

        params = {}
        for name, value in self.params.as_dict().items():
            s = self.std.get(name)
            params[name] = {
                "value": value,
                "std": _num(s) if name in self.free else None,
                "unit": PARAM_INFO[name].unit,
                "free": name in self.free,
                "nominal": getattr(self.nominal, name),
                "start": getattr(self.start, name),
            }
        nr = self.normalized_residuals
        w = self.weighting
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "model": (
                f"sampled-data edge model (zero-order hold at fs = {self.fs:g} Hz, "
                + ("input delay tau fitted" if "tau" in self.free else
                   f"input delay tau = {self.params.tau:g} s fixed")
                + ")"
            ),
            "parameters": params,
            "correlation": {"names": list(self.free), "matrix": _nums(self.correlation)},
            "covariance": {"names": list(self.free), "matrix": _nums(self.covariance)},
            "cost": _num(self.cost),
            "expected_cost": _num(self.expected_cost),
            "cost_std": _num(self.cost_std),
            "cost_z": _num(self.cost_z),
            "verdict": self.verdict,
            "validation": {k: (_num(v) if isinstance(v, float) else v)
                           for k, v in self.validation.items()},
            "outputs": list(self.outputs),
            "lines": [int(k) for k in self.lines],
            "f": [float(x) for x in self.f],
            "fs": self.fs,
            "converged": bool(self.converged),
            "message": self.message,
            "weight": w.description,
            "weight_key": w.key,
            "weight_dof": w.dof,
            "weight_note": w.note,
            "settings": self.settings,
            "starts": self.starts,
            "warnings": list(self.warnings),
            "uncertainty": self.uncertainty,
            "residuals": {
                "normalized_re": _nums(nr.real),
                "normalized_im": _nums(nr.imag),
                "variance": w.key,
            },
            "frf_file": self.frf_file,
            "frf_sha256": self.frf_sha256,
            "tool_version": __version__,
        }


#: Parameters shown in the table after the free ones.
_TABLE_FIXED: tuple[str, ...] = ("K_m", "C_w", "Theta", "Theta_w", "l_h", "tau")


def _num(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _nums(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=float)
    return [[_num(v) for v in row] for row in a] if a.ndim == 2 else [_num(v) for v in a]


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


def _select_outputs(frf: FRFData, outputs: Sequence[str] | None) -> list[int]:
    if outputs is None:
        outputs = [o for o in frf.outputs if o in OUTPUTS]
        if not outputs:
            raise CubliError(
                f"the FRF has outputs {', '.join(frf.outputs)}; none is a model output "
                f"({', '.join(OUTPUTS)})"
            )
    outputs = list(outputs)
    if not outputs:
        raise CubliError("--outputs: no output given")
    for o in outputs:
        if o not in OUTPUTS:
            raise CubliError(f"--outputs: unknown output {o!r}; known: {', '.join(OUTPUTS)}")
        if o not in frf.outputs:
            raise CubliError(
                f"--outputs: {o!r} is not in the FRF; it has {', '.join(frf.outputs)}"
            )
    if len(set(outputs)) != len(outputs):
        raise CubliError("--outputs: output listed twice")
    return [frf.outputs.index(o) for o in outputs]


def _f_variance(M: int) -> float:
    """Variance of ``|e|^2 / sigma_hat^2`` with ``e ~ CN(0, s^2)`` and ``sigma_hat^2`` a
    complex sample variance of ``M`` degrees of freedom: ``F(2, 2M)``."""
    d2 = 2.0 * M
    return d2**3 / ((d2 - 2.0) ** 2 * (d2 - 4.0))


def make_weighting(frf: FRFData, rows: Sequence[int], weight: str = "auto") -> Weighting:
    """Build the weighting of the cost for the FRF rows ``rows`` (see module docstring).

    Raises
    ------
    CubliError
        Unknown weighting, too few realizations/periods for it, non-positive or
        non-finite variances.
    """
    if weight not in WEIGHTS:
        raise CubliError(f"--weight: unknown weighting {weight!r}; choose {', '.join(WEIGHTS)}")
    rows = list(rows)
    ny = len(rows)
    R, P = int(frf.realizations), int(frf.periods)
    M_t, M_n = R - 1, R * (P - 1)
    note = ""
    key = weight
    if weight == "auto":
        key = "total" if ny == 1 else "noise"
        if key == "total" and M_t < 3:
            key = "noise"
            note = (
                f"total variances from R = {R} realizations have {M_t} degrees of freedom "
                "(need R >= 4); weighted with the noise variance instead"
            )
    S = frf.cov_total[:, rows][:, :, rows]
    S = 0.5 * (S + np.conj(np.swapaxes(S, 1, 2)))
    _check_variances(frf, rows)
    F = frf.f.size
    if key == "total":
        if M_t < 3:
            raise CubliError(
                f"--weight total: the total variances come from R = {R} realizations "
                f"({M_t} degrees of freedom); honest uncertainties need R >= 4. "
                "Use --weight noise"
            )
        sd = np.sqrt(frf.var_total[rows].T)  # (F, ny)
        chol = np.zeros((F, ny, ny), dtype=complex)
        chol[:, np.arange(ny), np.arange(ny)] = sd
        Sw = S / (sd[:, :, None] * sd[:, None, :])
        # per-line variance of sum_o |e_o|^2/var_o: F(2, 2M) terms with correlation |rho|^2
        rho2 = np.abs(Sw) ** 2
        rho2[:, np.arange(ny), np.arange(ny)] = 1.0
        line_var = _f_variance(M_t) * rho2.sum(axis=(1, 2))
        if ny == 1:
            desc = f"total variance (R - 1 = {M_t} degrees of freedom), as the paper"
        else:
            desc = (
                f"per-output total variances, diagonal (R - 1 = {M_t} degrees of freedom; "
                "the full total covariance is not usable as a weight)"
            )
        return Weighting(
            "total", desc, M_t, chol, Sw, line_var, note
        )
    # noise weighting
    if P < 2:
        raise CubliError(
            f"--weight noise: the FRF has P = {P} period(s) per realization, so no noise "
            "covariance; use --weight total"
        )
    if M_n < ny + 2:
        raise CubliError(
            f"--weight noise: a {ny} x {ny} noise covariance from R (P-1) = {M_n} degrees "
            f"of freedom is too poorly determined (need >= {ny + 2}); fit fewer outputs"
        )
    C = frf.cov_noise[:, rows][:, :, rows]
    C = 0.5 * (C + np.conj(np.swapaxes(C, 1, 2)))
    d = np.sqrt(np.real(np.einsum("fii->fi", C)))  # (F, ny)
    Cn = C / (d[:, :, None] * d[:, None, :])  # correlation matrices
    ev = np.linalg.eigvalsh(Cn)
    bad = np.flatnonzero(~(ev[:, 0] > 1e-10 * ev[:, -1]))
    if bad.size:
        k = bad[0]
        raise CubliError(
            f"--weight noise: the noise covariance of outputs "
            f"{', '.join(frf.outputs[r] for r in rows)} is singular at {frf.f[k]:g} Hz "
            f"(and {bad.size - 1} other line(s)); fit fewer outputs or use --weight total"
        )
    chol = np.linalg.cholesky(Cn) * d[:, :, None]
    Linv = np.linalg.inv(chol)
    Sw = Linv @ S @ np.conj(np.swapaxes(Linv, 1, 2))
    Sw = 0.5 * (Sw + np.conj(np.swapaxes(Sw, 1, 2)))
    # Var of e^H W e at the truth: tr((W Sigma)^2), estimated without bias from the
    # complex Wishart moments of S (M_t dof): E tr(X^2) = t2 + t1^2/M, E t1^2 = t1^2 + t2/M
    a = np.real(np.einsum("fij,fji->f", Sw, Sw))
    b = np.real(np.einsum("fii->f", Sw)) ** 2
    if M_t >= 2:
        line_var = np.clip((a - b / M_t) / (1.0 - 1.0 / M_t**2), 0.0, None)
        line_var = line_var * (1.0 + 1.0 / M_t)  # plus the scatter of the plug-in E{V}
    else:
        line_var = a
    desc = (
        f"full {ny} x {ny} noise covariance (R (P-1) = {M_n} degrees of freedom)"
        if ny > 1
        else f"noise variance (R (P-1) = {M_n} degrees of freedom)"
    )
    return Weighting("noise", desc, M_n, chol, Sw, line_var, note)


def nonlinear_ratio(frf: FRFData, rows: Sequence[int]) -> tuple[float, float]:
    """Mean of ``var_total / var_noise`` over the lines and outputs ``rows``, and the
    level above which it shows nonlinear distortions.

    Without distortions each ratio is ``F(2(R-1), 2R(P-1))`` distributed (mean
    ``d2/(d2-2)``); the limit is that mean plus 4 standard deviations of a mean over
    the lines (outputs at one line counted as one, being correlated).

    Returns
    -------
    ratio, limit : float
        ``inf`` limit when there is no noise variance (P < 2).
    """
    R, P = int(frf.realizations), int(frf.periods)
    d1, d2 = 2.0 * (R - 1), 2.0 * R * (P - 1)
    vn = frf.var_noise[list(rows)]
    if d2 <= 4 or not np.all(vn > 0):
        return float("nan"), float("inf")
    ratio = float(np.mean(frf.var_total[list(rows)] / vn))
    mean = d2 / (d2 - 2)
    var = 2 * d2**2 * (d1 + d2 - 2) / (d1 * (d2 - 2) ** 2 * (d2 - 4))
    return ratio, float(mean + 4 * math.sqrt(var / frf.f.size))


def cost_validation(
    frf: FRFData, rows: Sequence[int], weighting: Weighting, Linv: np.ndarray, cost: float,
    expected: float, cost_std: float, nl_ratio: float, nl_limit: float,
) -> dict[str, Any]:
    """The model-validation verdict from the cost, and where a model error sits relative
    to the nonlinear distortions.

    ``z = (V - E{V}) / std`` tests the hypothesis that the model *is* the best linear
    approximation (BLA) of the plant; the verdict is "model error" when ``z`` exceeds
    :data:`VERDICT_Z`. With nonlinear distortions a linear model of the physical form
    generally cannot represent the BLA exactly (wheel Coulomb friction in the closed
    loop: the excess cost grows in proportion to R, see ``docs/fit.md``): such a model
    error is real and biases the parameters by up to about their std, so it is reported,
    never hidden. To tell it from a gross error, the excess is compared with the share of
    the expected cost due to the stochastic nonlinear distortions (significant when
    ``nl_ratio > nl_limit``, :func:`nonlinear_ratio`),
    ``A = E{V} (1 - T_noise / T_total)`` with ``T_x = sum_k tr(W_k X_k)`` over the noise
    and the total covariance (``T_noise`` is scaled to the mean of ``T_total`` without
    distortions: by ``(M-1)/M`` for sample-variance weights, by ``M/(M-ny)`` for the
    inverse of an M-dof noise covariance). ``A`` is estimated from the same ``R - 1`` dof total
    covariances as ``E{V}`` and scales with it, so the spread at that boundary is taken
    as ``std (1 + A / E{V})``::

        z_nl = (V - E{V} - A) / (std (1 + A / E{V}))

    Without significant distortions ``A = 0`` and ``z_nl = z``. A "model error" with
    ``z_nl <= VERDICT_Z`` is flagged ``within_nonlinear``: an error no larger than the
    FRF's own nonlinear-distortion level (the detail says so).

    Parameters
    ----------
    frf : FRFData
    rows : sequence of int
        Fitted FRF rows.
    weighting : Weighting
    Linv : ndarray, shape (F, ny, ny), complex
        Inverse Cholesky factors of the weighting covariances.
    cost, expected, cost_std : float
        ``V`` at the optimum, its exact-model expectation and standard deviation.
    nl_ratio, nl_limit : float
        From :func:`nonlinear_ratio`.

    Returns
    -------
    dict
        ``z``, ``z_nonlinear``, ``nonlinear``, ``nonlinear_share``, ``allowance``,
        ``within_nonlinear`` (significant ``z`` tolerated), ``verdict``, ``detail``.
    """
    rows = list(rows)

    def _ratio(a: float, b: float) -> float:  # a zero spread: +-inf (or nan for 0/0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return float(np.float64(a) / np.float64(b))

    z = _ratio(cost - expected, cost_std)
    nonlinear = bool(nl_ratio > nl_limit)
    share = 0.0
    if nonlinear:
        if weighting.key == "noise":
            N = frf.cov_noise[:, rows][:, :, rows]
            t_noise = float(np.sum(np.real(np.einsum(
                "fij,fjk,fik->f", Linv, N, np.conj(Linv)))))
            # tr(C_n^-1 S) with the inverse of an M-dof sample covariance has the mean
            # M / (M - ny) tr(C^-1 S): scale the noise trace alike, so that the share is
            # about 0 without distortions
            M, ny_w = weighting.dof, len(rows)
            if M > ny_w:
                t_noise *= M / (M - ny_w)
        else:
            M = weighting.dof
            t_noise = float(np.sum(frf.var_noise[rows] / frf.var_total[rows])) * (M - 1) / M
        t_total = float(np.sum(np.real(np.einsum("fii->f", weighting.S_white))))
        share = min(1.0, max(0.0, 1.0 - t_noise / t_total)) if t_total > 0 else 0.0
    allowance = share * max(expected, 0.0)
    z_nl = _ratio(cost - expected - allowance, cost_std * (1.0 + share))
    error = bool(z > VERDICT_Z)
    within = bool(error and nonlinear and not z_nl > VERDICT_Z)
    if within:
        detail = (f"model error below the nonlinear-distortion level: the cost exceeds its "
                  f"exact-model expectation by {z:.1f} std, but by less than the share "
                  f"{allowance:.4g} of the expected cost due to nonlinear distortions "
                  f"(z_nl = {z_nl:.1f}); the linear model does not represent the best "
                  "linear approximation of this nonlinear plant exactly, so the parameters "
                  "can be biased by about their std")
    elif error:
        detail = (f"model error: the cost exceeds its expectation by {z:.1f} std"
                  + (f" and the nonlinear-distortion allowance {allowance:.4g} by "
                     f"{z_nl:.1f} std" if nonlinear else ""))
    else:
        detail = f"consistent: the cost is within {VERDICT_Z:g} std of its expectation"
    return {
        "z": float(z),
        "z_nonlinear": float(z_nl),
        "threshold": VERDICT_Z,
        "nonlinear": nonlinear,
        "nonlinear_share": float(share),
        "allowance": float(allowance),
        "within_nonlinear": within,
        "verdict": "model error" if error else "consistent",
        "detail": detail,
    }


def _check_variances(frf: FRFData, rows: Sequence[int]) -> None:
    for name, v in (("var_total", frf.var_total), ("var_noise", frf.var_noise)):
        for r in rows:
            bad = np.flatnonzero(~(np.isfinite(v[r]) & (v[r] > 0)))
            if bad.size and name == "var_total":
                raise CubliError(
                    f"FRF {name} of {frf.outputs[r]} is zero or not finite at "
                    f"{frf.f[bad[0]]:g} Hz ({bad.size} line(s)): cannot weight the fit"
                )
    for r in rows:
        if not np.all(np.isfinite(frf.G[r])):
            raise CubliError(f"FRF G of {frf.outputs[r]} has non-finite values")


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


def bootstrap_total_weighting(
    J: np.ndarray, S: np.ndarray, M: int, n_boot: int = 4000, seed: int = 0,
    plug_in: bool = True,
) -> tuple[np.ndarray, float, float]:
    """Covariance and cost statistics of a fit weighted by sample variances.

    The weights ``W_k = diag(S_hat_k)^-1`` and the FRF errors come from the same R
    realizations: ``e_k ~ CN(0, S_k)`` and ``S_hat_k = X^H X / M`` with ``M`` rows of
    ``X ~ CN(0, S_k)``, independent of ``e_k``. The estimate is a ratio of random sums
    over lines, for which first-order sample-ML factors (``M/(M-2)``) overstate the
    variance when a few lines dominate; this draws the linearised problem instead::

        delta = (sum Re J^H W J)^-1 sum Re J^H W e,    V = sum (e - J delta)^H W (e - J delta)

    with the plug-in ``M/(M-1) S_k`` as the truth: ``S_k`` is itself a sample covariance
    of ``M`` degrees of freedom, whose inverse overstates the information of line ``k``
    by ``E{sigma^2 / sigma_hat^2} = M/(M-1)`` on average; the factor makes the per-line
    information unbiased (``plug_in=False`` takes ``S`` as the exact truth). The cost is
    invariant to that factor.

    Parameters
    ----------
    J : ndarray, shape (F, ny, n), complex
        ``-dG/d eta`` of the fitted outputs.
    S : ndarray, shape (F, ny, ny), complex
        Covariance of ``G_hat`` at each line (``cov_total``).
    M : int
        Complex degrees of freedom of the sample variances (``R - 1``).
    n_boot : int
        Draws.
    seed : int
        Seed of the draws.
    plug_in : bool
        ``S`` is an estimate with ``M`` degrees of freedom (scale it by ``M/(M-1)``).

    Returns
    -------
    cov : ndarray (n, n)
        Covariance of the estimate.
    expected_cost, cost_std : float
        Mean and standard deviation of the cost at the optimum.
    """
    rng = np.random.default_rng(seed)
    F, ny, n = J.shape
    S = 0.5 * (S + np.conj(np.swapaxes(S, 1, 2)))
    if plug_in:
        S = S * (M / (M - 1.0))
    lam, vec = np.linalg.eigh(S)
    root = vec * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]  # S = root root^H
    chunk = max(1, min(n_boot, 2_000_000 // max(1, F * ny * (M + 1))))
    deltas, costs = [], []
    done = 0
    while done < n_boot:
        b = min(chunk, n_boot - done)
        Z = (rng.standard_normal((b, F, M + 1, ny))
             + 1j * rng.standard_normal((b, F, M + 1, ny))) / math.sqrt(2.0)
        X = np.einsum("fij,bfmj->bfmi", root, Z)  # rows ~ CN(0, S_k)
        e = X[:, :, 0, :]  # (b, F, ny)
        w = 1.0 / (np.sum(np.abs(X[:, :, 1:, :]) ** 2, axis=2) / M)  # (b, F, ny)
        A = np.real(np.einsum("foa,zfo,foc->zac", np.conj(J), w, J))
        g = np.real(np.einsum("foa,zfo,zfo->za", np.conj(J), w, e))
        d = np.linalg.solve(A, g[..., None])[..., 0]
        r = e - np.einsum("foa,za->zfo", J, d)
        costs.append(np.sum(w * np.abs(r) ** 2, axis=(1, 2)))
        deltas.append(d)
        done += b
    D = np.concatenate(deltas)
    V = np.concatenate(costs)
    return np.cov(D.T).reshape(n, n), float(V.mean()), float(V.std(ddof=1))


# --------------------------------------------------------------------------- files


def write_fit_json(path: str | Path, result: FitResult, force: bool = False,
                   inputs: Sequence[str | Path] = ()) -> Path:
    """Write the fit JSON atomically (refuses an existing file without ``force``)."""
    from .io.files import atomic_output

    text = json.dumps(result.to_json_dict(), indent=1, allow_nan=False) + "\n"
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def read_fit_json(path: str | Path) -> dict:
    """Read and check a fit JSON file; returns the document as a dict.

    Raises
    ------
    CubliError
        Missing file, not JSON, wrong schema, missing keys or malformed parameters.
    """
    p = Path(path)
    if not p.is_file():
        raise CubliError(f"fit file not found: {p}")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CubliError(f"{p}: not a valid JSON file: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise CubliError(f"{p}: not a fit file (schema is not {SCHEMA!r})")
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise CubliError(
            f"{p}: fit schema_version {doc.get('schema_version')!r}, expected {SCHEMA_VERSION}"
        )
    for key in ("parameters", "correlation", "cost", "expected_cost", "outputs", "lines",
                "converged", "verdict", "weight"):
        if key not in doc:
            raise CubliError(f"{p}: missing key {key!r}")
    params = doc["parameters"]
    if not isinstance(params, dict):
        raise CubliError(f"{p}: 'parameters' must be an object")
    for name, entry in params.items():
        if name not in PARAM_INFO:
            raise CubliError(f"{p}: unknown parameter {name!r}")
        if not isinstance(entry, dict) or not isinstance(entry.get("value"), (int, float)):
            raise CubliError(f"{p}: parameter {name} has no numeric 'value'")
    return doc


def params_from_fit(doc: Mapping) -> EdgeParams:
    """The fitted :class:`EdgeParams` of a fit JSON document (see :func:`read_fit_json`)."""
    return EdgeParams(**{k: v["value"] for k, v in doc["parameters"].items()})


def run_fit(
    frf_path: str | Path,
    out_path: str | Path,
    params_path: str | Path | None = None,
    params_out: str | Path | None = None,
    force: bool = False,
    **kwargs: Any,
) -> FitResult:
    """Read an FRF file, fit it (:func:`fit_frf` keyword arguments), write the fit JSON
    and optionally the fitted parameter file. Used by ``cubli-sysid fit``."""
    from .io.files import check_input_file, check_output_path, require_suffix, sha256_file
    from .io.hdf5 import read_frf

    frf_path = check_input_file(frf_path, "FRF file")
    inputs = [frf_path] + ([params_path] if params_path else [])
    require_suffix(out_path, (".json",), "a fit file")
    check_output_path(out_path, force=force, inputs=inputs)
    if params_out is not None:
        require_suffix(params_out, (".toml",), "a parameter file (--params-out)")
        check_output_path(params_out, force=force, inputs=inputs)
        if Path(params_out).resolve() == Path(out_path).resolve():
            raise CubliError("--params-out must differ from -o/--output")
    start = models.read_params(params_path) if params_path else models.load_nominal()
    frf = read_frf(frf_path)
    result = fit_frf(frf, start=start, nominal=start, frf_file=Path(frf_path).name,
                     frf_sha256=sha256_file(frf_path), **kwargs)
    write_fit_json(out_path, result, force=force, inputs=inputs)
    if params_out is not None:
        desc = (f"fitted by cubli-sysid fit from {Path(frf_path).name} "
                f"(free: {', '.join(result.free)}; verdict: {result.verdict})")
        sources = {n: f"fit, std {result.std[n]:.3g} {PARAM_INFO[n].unit}"
                   for n in result.free}
        models.write_params(params_out, result.params, description=desc, sources=sources,
                            force=force)
    return result


__all__ = [
    "DEFAULT_FREE",
    "WEIGHTS",
    "FitResult",
    "cost_validation",
    "Weighting",
    "fit_frf",
    "make_weighting",
    "params_from_fit",
    "read_fit_json",
    "resolve_free",
    "run_fit",
    "write_fit_json",
]
