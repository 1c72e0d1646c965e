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
        """Rows for printing: name, value, std, rel_std, unit, nominal, change, free."""
        rows = []
        m = self.model
        for name in self.free + tuple(n for n in m.fit_parameters if n not in self.free):
            v = m.value(self.params, name)
            nom = m.value(self.nominal, name)
            s = self.std.get(name)
            rows.append(
                {
                    "name": name,
                    "value": v,
                    "std": s,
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
        for name, value in m.as_dict(self.params).items():
            s = self.std.get(name)
            params[name] = {
                "value": value,
                "std": _num(s) if name in self.free else None,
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


def _num(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _nums(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=float)
    return [[_num(v) for v in row] for row in a] if a.ndim == 2 else [_num(v) for v in a]
