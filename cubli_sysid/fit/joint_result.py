"""The result of a joint fit of several FRFs (:class:`JointFitResult`) and its fit JSON."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cubli_sysid.corner.fitparams import FIT_PARAM3D_INFO, FIT_PARAMETERS3D, value3d
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.fit.result import COST_DESCRIPTIONS, SCHEMA, SCHEMA_VERSION, _num, _nums
from cubli_sysid.fit.validation import VERDICT_Z
from cubli_sysid.fit.weighting import Weighting
from cubli_sysid.frf.summary import ResultSummary, fmt
from cubli_sysid.models import PlantModel


@dataclass(frozen=True, eq=False)
class TermResult:
    """One FRF of a joint fit at the estimate.

    Attributes
    ----------
    label : str
        ``"edge 1"`` .. ``"edge 3"``, ``"corner"``.
    edge : int or None
        The edge (1..3, along ``B e_edge``), None for the corner FRF.
    model : PlantModel
    model_params : parameters of ``model``
        The model's parameters at the estimate (for an edge, ``edge_params``).
    outputs : tuple of str
        Fitted elements of vec(G).
    lines, f, fs
        Lines, frequencies [Hz] and sample rate [Hz] of the FRF.
    G_hat, G_model : ndarray (n_rows, F), complex
    residual_var : ndarray (n_rows, F)
        Variance of the weighting of each element (normalises the residuals).
    weighting : Weighting
    cost_key, cost_note : str
    cost, expected_cost, cost_std : float
        This FRF's share of the cost, its expectation (the fit's removal split by each
        FRF's share of the information) and spread.
    validation : dict
        :func:`cubli_sysid.fit.validation.cost_validation` of this FRF.
    realizations, periods : int
    frf_file, frf_sha256 : str or None
    """

    label: str
    edge: int | None
    model: PlantModel
    model_params: Any
    outputs: tuple[str, ...]
    lines: np.ndarray
    f: np.ndarray
    fs: float
    G_hat: np.ndarray
    G_model: np.ndarray
    residual_var: np.ndarray
    weighting: Weighting
    cost_key: str
    cost_note: str
    cost: float
    expected_cost: float
    cost_std: float
    validation: dict
    realizations: int
    periods: int
    frf_file: str | None = None
    frf_sha256: str | None = None

    @property
    def normalized_residuals(self) -> np.ndarray:
        """``(G_hat - G_model) / sqrt(residual_var)``, (n_rows, F), complex."""
        return (self.G_hat - self.G_model) / np.sqrt(self.residual_var)

    def to_json_dict(self) -> dict[str, Any]:
        """This FRF's entry in the fit JSON's ``joint.terms``."""
        nr = self.normalized_residuals
        w = self.weighting
        return {
            "label": self.label, "edge": self.edge, "model_name": self.model.name,
            "model": self.model.fit_description(self.model_params, (), self.fs),
            "model_parameters": {k: _num(v) for k, v in
                                 self.model.as_dict(self.model_params).items()},
            "outputs": list(self.outputs), "lines": [int(k) for k in self.lines],
            "f": [float(x) for x in self.f], "fs": self.fs,
            "cost_function": {"key": self.cost_key,
                              "description": COST_DESCRIPTIONS.get(self.cost_key,
                                                                   self.cost_key),
                              "note": self.cost_note},
            "cost": _num(self.cost), "expected_cost": _num(self.expected_cost),
            "cost_std": _num(self.cost_std),
            "verdict": self.validation["verdict"],
            "validation": {k: (_num(v) if isinstance(v, float) else v)
                           for k, v in self.validation.items()},
            "weight": w.description, "weight_key": w.key, "weight_dof": w.dof,
            "weight_note": w.note, "realizations": self.realizations,
            "periods": self.periods,
            "residuals": {"normalized_re": _nums(nr.real), "normalized_im": _nums(nr.imag),
                          "variance": w.key},
            "frf_file": self.frf_file, "frf_sha256": self.frf_sha256,
        }


def joint_validation(cost: float, expected: float, cost_std: float,
                     terms: Sequence[Mapping]) -> dict[str, Any]:
    """The verdict of the summed cost: ``z = (V - E{V}) / std`` against
    :data:`VERDICT_Z`, with the nonlinear-distortion allowance the sum of the FRFs'
    (:func:`cubli_sysid.fit.validation.cost_validation`), ``z_nl = (V - E{V} - A) /
    (std (1 + A / E{V}))``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = float(np.float64(cost - expected) / np.float64(cost_std))
        allowance = float(sum(t["allowance"] for t in terms))
        share = allowance / expected if expected > 0 else 0.0
        z_nl = float(np.float64(cost - expected - allowance)
                     / np.float64(cost_std * (1.0 + share)))
    nonlinear = any(t["nonlinear"] for t in terms)
    error = bool(z > VERDICT_Z)
    within = bool(error and nonlinear and not z_nl > VERDICT_Z)
    bad = [t.get("label", "") for t in terms if t["verdict"] != "consistent"]
    if within:
        detail = (f"model error below the nonlinear-distortion level (z = {z:.1f}, "
                  f"z_nl = {z_nl:.1f})")
    elif error:
        detail = f"model error: the summed cost exceeds its expectation by {z:.1f} std"
    else:
        detail = f"consistent: the summed cost is within {VERDICT_Z:g} std of its expectation"
    if bad and any(bad):
        detail += f"; flagged FRFs: {', '.join(b for b in bad if b)}"
    return {"z": z, "z_nonlinear": z_nl, "threshold": VERDICT_Z, "nonlinear": nonlinear,
            "nonlinear_share": float(share), "allowance": allowance,
            "within_nonlinear": within, "verdict": "model error" if error else "consistent",
            "detail": detail}


def _z(t: TermResult) -> float:
    """``(cost - expected) / std`` of one FRF (nan for a zero spread)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.float64(t.cost - t.expected_cost) / np.float64(t.cost_std))


@dataclass(frozen=True, eq=False)
class JointFitResult:
    """Outcome of :func:`cubli_sysid.fit.joint.fit_joint`.

    Attributes
    ----------
    params, start, nominal : CornerParams
        Fitted, start and reference parameters.
    free : tuple of str
        Free parameters (names of :data:`FIT_PARAMETERS3D`), the order of ``covariance``.
    covariance, crb : ndarray (n, n)
        Covariance of the estimate and the Cramer-Rao bound of the experiments together
        [SI units squared].
    std : dict
        Standard deviation of each free parameter [its unit].
    cost, expected_cost, cost_std : float
        Summed cost, its expectation and spread for correct models.
    validation : dict
        :func:`joint_validation`.
    terms : tuple of TermResult
    converged : bool
    message : str
    settings, uncertainty : dict
    starts : list of dict
    warnings, notes : list of str
    predicted : dict
        Predicted std per parameter from the information of the edges alone
        (``"edges"``), the corner alone (``"corner"``) and all FRFs (``"all"``), each
        ``{"crb": {...}, "sandwich": {...}}`` over the parameters those FRFs see (None
        when there is no such FRF).
    at_bound : tuple of str
    """

    params: CornerParams
    start: CornerParams
    nominal: CornerParams
    free: tuple[str, ...]
    covariance: np.ndarray
    std: dict
    crb: np.ndarray
    cost: float
    expected_cost: float
    cost_std: float
    validation: dict
    terms: tuple[TermResult, ...]
    converged: bool
    message: str
    settings: dict = field(default_factory=dict)
    starts: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    uncertainty: dict = field(default_factory=dict)
    predicted: dict = field(default_factory=dict)
    at_bound: tuple[str, ...] = ()

    @property
    def verdict(self) -> str:
        """``"consistent"`` or ``"model error"`` of the summed cost."""
        return self.validation["verdict"]

    @property
    def cost_z(self) -> float:
        """``(cost - expected_cost) / cost_std`` (nan for a zero spread)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return float(np.float64(self.cost - self.expected_cost)
                         / np.float64(self.cost_std))

    @property
    def crb_std(self) -> dict[str, float]:
        """Square root of the Cramer-Rao bound of each free parameter [its unit]."""
        return {n: float(math.sqrt(self.crb[i, i])) if self.crb[i, i] >= 0 else float("nan")
                for i, n in enumerate(self.free)}

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the free parameters."""
        s = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)

    @property
    def labels(self) -> tuple[str, ...]:
        """The FRFs' labels."""
        return tuple(t.label for t in self.terms)

    def table(self) -> list[dict[str, Any]]:
        """Rows: name, value, std, crb, rel_std, unit, nominal, change, free, and the
        predicted std (CRB) from the edges alone and from all FRFs."""
        rows = []
        crb = self.crb_std
        edges = (self.predicted.get("edges") or {}).get("crb", {})
        names = self.free + tuple(n for n in FIT_PARAMETERS3D if n not in self.free)
        for name in names:
            v, nom = value3d(self.params, name), value3d(self.nominal, name)
            s = self.std.get(name)
            rows.append({
                "name": name, "value": v, "std": s, "crb": crb.get(name),
                "rel_std": (s / abs(v)) if (s is not None and v != 0) else None,
                "unit": FIT_PARAM3D_INFO[name][0], "nominal": nom,
                "change": ((v - nom) / abs(nom)) if nom != 0 else None,
                "free": name in self.free, "crb_edges": edges.get(name),
            })
        return rows

    def summary(self) -> ResultSummary:
        """The parameter table with value, std, 95 % interval, the predicted std of the
        edges alone and of all FRFs (CRB), nominal and change; the cost against its
        expectation (like :meth:`cubli_sysid.fit.FitResult.summary`)."""
        t95 = float(self.uncertainty.get("t95", 1.96) or 1.96)
        facts = (
            ("FRFs", "; ".join(f"{t.label}: {len(t.outputs)} elements, {len(t.lines)} lines "
                               f"({t.cost_key}, {t.weighting.key} weighting)"
                               for t in self.terms)),
            ("cost V", f"{fmt(self.cost, '.1f')} (expected {fmt(self.expected_cost, '.1f')} "
                       f"+- {fmt(self.cost_std, '.1f')} for correct models, z = "
                       f"{fmt(self.cost_z, '.2f')})"),
            ("per FRF", "; ".join(f"{t.label} z = {fmt(_z(t), '.2f')}" for t in self.terms)),
            ("verdict", self.verdict),
            ("converged", f"{'yes' if self.converged else 'NO'} ({self.message})"),
            ("uncertainty", f"{self.uncertainty.get('method', '-')}, 95 % interval = value "
                            f"+- {t95:.3g} std"),
        )
        rows = []
        for r in self.table():
            v, s, free = r["value"], r["std"], r["free"]
            rows.append((
                r["name"], fmt(v), fmt(s) if free else "fixed",
                fmt(100 * r["rel_std"], ".2g") + " %" if free and r["rel_std"] is not None
                else "-",
                f"[{fmt(v - t95 * s)}, {fmt(v + t95 * s)}]" if free and s is not None else "-",
                fmt(r["crb"]) if free else "-",
                fmt(r["crb_edges"]) if r["crb_edges"] is not None else "-",
                r["unit"], fmt(r["nominal"]),
                fmt(100 * r["change"], "+.1f") + " %" if r["change"] is not None else "-"))
        notes = tuple(self.notes) + tuple(f"warning: {w}" for w in self.warnings)
        return ResultSummary(
            f"Joint fit of {', '.join(self.labels)} (corner parameters)", facts,
            ("parameter", "value", "std", "rel. std", "95 % interval", "CRB",
             "CRB edges", "unit", "nominal", "change"), tuple(rows), notes)

    def __str__(self) -> str:
        return self.summary().as_text()

    def _repr_html_(self) -> str:
        return self.summary()._repr_html_()

    def to_json_dict(self) -> dict[str, Any]:
        """The fit JSON (``model_name`` ``"corner"``: the corner model's parameter names,
        so the corner tools read it; the FRFs under ``joint.terms``). The top-level
        ``outputs``, ``lines``, ``f``, ``fs`` and ``residuals`` are those of the corner FRF
        when there is one, else of the first FRF."""
        from cubli_sysid import __version__

        crb = self.crb_std
        params = {}
        for name in FIT_PARAMETERS3D:
            free = name in self.free
            params[name] = {
                "value": value3d(self.params, name),
                "std": _num(self.std.get(name)) if free else None,
                "crb": _num(crb[name]) if free else None,
                "unit": FIT_PARAM3D_INFO[name][0], "free": free,
                "nominal": value3d(self.nominal, name), "start": value3d(self.start, name),
            }
        main = next((t for t in self.terms if t.edge is None), self.terms[0])
        terms = [t.to_json_dict() for t in self.terms]
        top = terms[self.terms.index(main)]
        free = list(self.free)

        def pred(d):
            return None if d is None else {k: {n: _num(x) for n, x in v.items()}
                                           for k, v in d.items()}

        return {
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "model_name": "corner",
            "model": "joint fit of " + "; ".join(f"{t['label']}: {t['model']}"
                                                 for t in terms),
            "parameters": params,
            "correlation": {"names": free, "matrix": _nums(self.correlation)},
            "covariance": {"names": free, "matrix": _nums(self.covariance)},
            "crb": {"names": free, "matrix": _nums(self.crb)},
            "cost_function": top["cost_function"],
            "cost": _num(self.cost), "expected_cost": _num(self.expected_cost),
            "cost_std": _num(self.cost_std), "cost_z": _num(self.cost_z),
            "verdict": self.verdict,
            "validation": {k: (_num(v) if isinstance(v, float) else v)
                           for k, v in self.validation.items()},
            "outputs": top["outputs"], "lines": top["lines"], "f": top["f"], "fs": top["fs"],
            "converged": bool(self.converged), "message": self.message,
            "weight": "; ".join(f"{t['label']}: {t['weight']}" for t in terms),
            "weight_key": top["weight_key"], "weight_dof": top["weight_dof"],
            "weight_note": top["weight_note"], "settings": self.settings,
            "starts": self.starts, "warnings": list(self.warnings), "notes": list(self.notes),
            "uncertainty": self.uncertainty, "residuals": top["residuals"],
            "frf_file": top["frf_file"], "frf_sha256": top["frf_sha256"],
            "joint": {"terms": terms,
                      "predicted_std": {k: pred(v) for k, v in self.predicted.items()}},
            "tool_version": __version__,
        }
