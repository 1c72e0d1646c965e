"""The result of a parameter fit (:class:`FitResult`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.fit.weighting import Weighting
from cubli_sysid.models import PlantModel

#: Schema of the fit JSON.
SCHEMA = "cubli-sysid/fit"


SCHEMA_VERSION = 1


#: The costs, in words (the fit JSON's ``cost_function.description``).
COST_DESCRIPTIONS = {
    "sml": ("sample maximum likelihood: equation errors of the mean spectra weighted by "
            "their covariance at the model (errors-in-variables)"),
    "paper": "paper eq. (31): FRF residuals weighted by the covariance of G_hat at G_hat",
}


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_frf`.

    Attributes
    ----------
    params : parameters of the model (EdgeParams for the edge)
        Fitted parameters (fixed ones as given).
    start : parameters of the model
        Start values (parameter file with ``fixed`` applied).
    nominal : parameters of the model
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
        Names of the fitted elements of vec(G) (the outputs for one input).
    lines : ndarray of int
    f : ndarray [Hz]
    fs : float [Hz]
    G_hat, G_model : ndarray, shape (n_rows, F), complex
        Measured and model FRF of the fitted elements.
    residual_var : ndarray, shape (n_rows, F)
        Per-element variance of the weighting (to normalise residuals).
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
    model : PlantModel
        The model fitted (its ``name`` is recorded as ``model_name``).
    cost_key : str
        ``"sml"`` (sample maximum likelihood, :mod:`cubli_sysid.fit.sml`) or ``"paper"``
        (eq. 31, weights at ``G_hat``).
    cost_note : str
        Why the cost is not the one requested (a fallback), else empty.
    crb : ndarray, shape (n, n), optional
        Cramer-Rao bound of the experiment for the free parameters
        (:func:`cubli_sysid.fit.crb.crb_from_frf`) [SI units squared].
    distortion : dict, optional
        The rank-one distortion weighting's record (``--distortion rank1``:
        :meth:`cubli_sysid.fit.distortion.DistortionVariance.record`), else None.
    """

    params: Any
    start: Any
    nominal: Any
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
    model: PlantModel = EDGE_MODEL
    cost_key: str = "paper"
    cost_note: str = ""
    crb: np.ndarray | None = None
    distortion: dict | None = None

    @property
    def crb_std(self) -> dict[str, float]:
        """Square root of the Cramer-Rao bound of each free parameter [its unit] (nan
        when not computed)."""
        if self.crb is None:
            return {n: float("nan") for n in self.free}
        return {n: float(math.sqrt(self.crb[i, i])) if self.crb[i, i] >= 0 else float("nan")
                for i, n in enumerate(self.free)}

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the free parameters."""
        s = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)

    @property
    def normalized_residuals(self) -> np.ndarray:
        """``(G_hat - G_model) / sqrt(residual_var)``, shape (n_rows, F), complex."""
        return (self.G_hat - self.G_model) / np.sqrt(self.residual_var)

    @property
    def cost_z(self) -> float:
        """``(cost - expected_cost) / cost_std``."""
        return (self.cost - self.expected_cost) / self.cost_std

    def table(self) -> list[dict[str, Any]]:
        """Rows for printing: name, value, std, crb (square root of the Cramer-Rao bound),
        rel_std, unit, nominal, change, free."""
        rows = []
        m = self.model
        crb = self.crb_std
        for name in self.free + tuple(n for n in m.fit_parameters if n not in self.free):
            v = m.value(self.params, name)
            nom = m.value(self.nominal, name)
            s = self.std.get(name)
            rows.append(
                {
                    "name": name,
                    "value": v,
                    "std": s,
                    "crb": crb.get(name),
                    "rel_std": (s / abs(v)) if (s is not None and v != 0) else None,
                    "unit": m.param_info[name].unit,
                    "nominal": nom,
                    "change": ((v - nom) / nom) if nom != 0 else None,
                    "free": name in self.free,
                }
            )
        return rows

    def to_json_dict(self) -> dict[str, Any]:
        """The fit JSON document (format in ``docs/fit.md``)."""
        from cubli_sysid import __version__

        m = self.model
        params = {}
        crb = self.crb_std
        for name, value in m.as_dict(self.params).items():
            s = self.std.get(name)
            params[name] = {
                "value": value,
                "std": _num(s) if name in self.free else None,
                "crb": _num(crb[name]) if name in self.free else None,
                "unit": m.param_info[name].unit,
                "free": name in self.free,
                "nominal": m.value(self.nominal, name),
                "start": m.value(self.start, name),
            }
        nr = self.normalized_residuals
        w = self.weighting
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "model_name": m.name,
            "model": m.fit_description(self.params, self.free, self.fs),
            "parameters": params,
            "correlation": {"names": list(self.free), "matrix": _nums(self.correlation)},
            "covariance": {"names": list(self.free), "matrix": _nums(self.covariance)},
            "cost_function": {
                "key": self.cost_key,
                "description": COST_DESCRIPTIONS.get(self.cost_key, self.cost_key),
                "note": self.cost_note,
            },
            "distortion": self.distortion,
            "crb": {"names": list(self.free),
                    "matrix": _nums(self.crb if self.crb is not None
                                    else np.full((len(self.free),) * 2, np.nan))},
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

    # ---- notebook API: summary and figures (drawn by cubli_sysid.plots)

    def summary(self):
        """The parameter table with value, std, 95 % interval, nominal and change, and the
        cost against its expectation (like statsmodels' ``summary()``).

        Returns
        -------
        cubli_sysid.frf.summary.ResultSummary
            Prints as a text table; shows as HTML in Jupyter.
        """
        from cubli_sysid.fit.summary import fit_summary_table

        return fit_summary_table(self)

    def _repr_html_(self) -> str:
        return self.summary()._repr_html_()

    def plot(self, kind: str = "frf", **kwargs):
        """Figure of the fit (matplotlib, no pyplot state).

        Parameters
        ----------
        kind : {"frf", "residuals", "correlation"}
            ``frf``: measured and model FRF of every fitted element with the absolute
            error and the standard deviations (``cubli_sysid.plots.frf_overview_figure``);
            ``residuals``: the normalized residuals (``plots.residual_figure``);
            ``correlation``: the correlation of the free parameters
            (``plots.correlation_figure``).
        **kwargs
            Passed to the plot function.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from cubli_sysid import plots  # lazy: the maths layer does not import matplotlib

        if kind == "frf":
            kwargs.setdefault("title", "measured FRF and fitted model")
            kwargs.setdefault("model_label", "fitted model")
            kwargs.setdefault("std_label", f"std ({self.weighting.key} variance)")
            m = self.model
            ins = list(m.input_units.values())
            kwargs.setdefault("units", [plots.g_unit(
                m.output_units.get(o.split("/")[0], ""),
                m.input_units.get(o.split("/")[1], "") if "/" in o else (ins[0] if ins else ""))
                for o in self.outputs])
            return plots.frf_overview_figure(self.f, self.G_hat, self.residual_var, None,
                                             self.outputs, G_model=self.G_model, **kwargs)
        if kind == "residuals":
            return plots.residual_figure(self.f, self.normalized_residuals, self.outputs,
                                         **kwargs)
        if kind == "correlation":
            return plots.correlation_figure(self.free, self.correlation, **kwargs)
        from cubli_sysid.errors import CubliError

        raise CubliError(f"plot kind {kind!r}: use frf, residuals or correlation")


def _num(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _nums(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=float)
    return [[_num(v) for v in row] for row in a] if a.ndim == 2 else [_num(v) for v in a]
