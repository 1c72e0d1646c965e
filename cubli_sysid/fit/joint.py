"""Joint maximum-likelihood fit of several FRFs to one set of 3D parameters.

Each FRF is a *term* (:class:`JointTerm`): its own model (the edge model, or the corner
model) and the map from the shared parameter object, the 3D :class:`CornerParams`, to that
model's parameters. The paper's three edge experiments (section IV: the Cubli on the edges
along ``B e_1``, ``B e_2``, ``B e_3``) are edge models of the 3D parameters through
:func:`cubli_sysid.corner.model.edge_params`, so the edge FRF of the 3D parameters ``p`` is
exactly ``EDGE_MODEL.frf(edge_params(p, k), f, fs)``; a corner FRF is the corner model of
``p`` itself.

The cost is the sum of each term's cost with its own weighting (the weighting and cost of
:func:`cubli_sysid.fit.fit_frf`: the sample ML cost with the noise covariance by
default), minimised over the shared free parameters named as in
:data:`cubli_sysid.corner.fitparams.FIT_PARAMETERS3D`. The experiments are independent, so
the information adds: the covariance is the sandwich ``H^-1 (sum_t Mid_t) H^-1`` with
``H = sum_t H_t`` (or the realization-level form), the Cramer-Rao bound the inverse of the
summed Fisher information.

What the edges see. On edge k the body turns about ``B e_k`` only: the edge FRF depends on
``Theta_kk``, ``Theta_w_k``, ``C_w_k``, ``K_m_k`` and on the first mass moment through the
gravity moment ``g0 |c_perp,k|``, ``|c_perp,k|^2 = |c|^2 - c_k^2`` (the edge model's
``l_h`` is an effective lever that makes ``m g l`` exact, with the rest of the body's mass
lumped into its housing). The three edges give the three ``|c_perp,k|^2``, hence
``c_k^2 = (sum_j |c_perp,j|^2) / 2 - |c_perp,k|^2``; the signs follow from the geometry
(the centre of mass in the positive octant of the Cubli's frame: the fit searches ``c_k``
positive). The off-diagonal ``Theta_ij`` do not enter any edge FRF: an edges-only fit holds
them (at the start values) and says so; a corner FRF resolves them. As in the single-edge
fit, ``K_m`` scales out with every torque and inertia and stays fixed (the datasheet).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubli_sysid.corner.fitparams import (
    FIT_PARAMETERS3D,
    THETA_ENTRIES,
    value3d,
    values3d,
    with_values3d,
)
from cubli_sysid.corner.model import edge_params
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.crb import information_from_frf, scaled_covariance
from cubli_sysid.fit.estimator import _drop_singular_lines, _optimise, _single_threaded
from cubli_sysid.fit.joint_result import JointFitResult, TermResult, joint_validation
from cubli_sysid.fit.problem import LOG_RANGE, _Problem
from cubli_sysid.fit.sml import SMLProblem, resolve_cost, sml_weighting_frf
from cubli_sysid.fit.validation import cost_validation, nonlinear_ratio
from cubli_sysid.fit.weighting import Weighting, _select_outputs, make_weighting
from cubli_sysid.frf.data import FRFData
from cubli_sysid.models import MODELS, PlantModel

#: The off-diagonal entries of the inertia tensor (searched linearly; no edge sees them).
OFF_DIAGONAL: tuple[str, ...] = ("Theta_12", "Theta_13", "Theta_23")

#: The edge-model parameters that depend on the 3D parameters (mgl through l_h).
EDGE_NAMES: tuple[str, ...] = ("K_m", "C_w", "Theta", "Theta_w", "l_h")

#: Default free parameters: every fit parameter but the torque constants and, without a
#: corner FRF, the off-diagonal entries (see the module docstring).
DEFAULT_FREE3D: tuple[str, ...] = tuple(n for n in FIT_PARAMETERS3D if not n.startswith("K_m"))

#: Relative singular value below which a free set counts as not identifiable.
RANK_TOL = 1e-7


# --------------------------------------------------------------------------- terms


@dataclass(frozen=True)
class JointTerm:
    """One FRF of a joint fit and the map from the shared parameters to its model.

    Attributes
    ----------
    label : str
        Name in messages and tables (``"edge 1"``, ``"corner"``).
    frf : FRFData
    model : PlantModel
        The model of this FRF.
    to_model : callable
        ``CornerParams -> parameters of model``.
    model_names : tuple of str
        The model's parameters that depend on the shared ones.
    jacobian : callable
        ``(CornerParams, shared names) -> (len(model_names), len(names))``: derivatives of
        the model parameters by the shared ones [SI units].
    edge : int or None
        1, 2 or 3 for an edge FRF (the edge along ``B e_edge``), None for the corner.
    outputs : tuple of str or None
        Outputs fitted (default every model output the FRF has).
    weight : str or None
        Weighting (:func:`cubli_sysid.fit.weighting.make_weighting`; default ``"auto"``).
    frf_file, frf_sha256 : str or None
        Recorded in the result.
    """

    label: str
    frf: FRFData
    model: PlantModel
    to_model: Callable[[CornerParams], Any]
    model_names: tuple[str, ...]
    jacobian: Callable[[CornerParams, Sequence[str]], np.ndarray]
    edge: int | None = None
    outputs: tuple[str, ...] | None = None
    weight: str | None = None
    frf_file: str | None = None
    frf_sha256: str | None = None


def _check_edge(edge: int) -> int:
    if isinstance(edge, bool) or not isinstance(edge, (int, np.integer)) or edge not in (1, 2, 3):
        raise CubliError(f"edge must be 1, 2 or 3 (the cube edge along B e1, e2, e3), "
                         f"got {edge!r}")
    return int(edge)


def edge_jacobian(p: CornerParams, edge: int, names: Sequence[str]) -> np.ndarray:
    """Derivatives of the edge parameters :data:`EDGE_NAMES` of edge ``edge`` (1..3) by the
    3D fit parameters ``names``, shape (5, len(names)) [SI units].

    ``Theta = Theta_kk``, ``Theta_w``, ``C_w``, ``K_m`` of wheel k are copies; the lever
    ``l_h = (|c_perp| - m_w l_w) / m_rest`` has ``d l_h / d c_j = c_j / (|c_perp| m_rest)``
    for ``j != k`` (the masses and the wheel positions are not fitted).
    """
    k = _check_edge(edge) - 1
    e = np.eye(3)[k]
    c = np.asarray(p.c, dtype=float)
    n_perp = float(np.linalg.norm(c - (c @ e) * e))
    m_rest = p.m_total - float(p.m_w[k])
    J = np.zeros((len(EDGE_NAMES), len(names)))
    copies = {f"K_m_{k + 1}": 0, f"C_w_{k + 1}": 1, f"Theta_{k + 1}{k + 1}": 2,
              f"Theta_w_{k + 1}": 3}
    for j, name in enumerate(names):
        if name in copies:
            J[copies[name], j] = 1.0
        elif name in ("c_1", "c_2", "c_3") and int(name[2]) - 1 != k:
            J[4, j] = c[int(name[2]) - 1] / (n_perp * m_rest)
    return J


def edge_term(frf: FRFData, edge: int, outputs: Sequence[str] | None = None,
              weight: str | None = None, label: str | None = None,
              frf_file: str | None = None, frf_sha256: str | None = None) -> JointTerm:
    """The term of an edge FRF measured on the edge along ``B e_edge`` (edge 1, 2 or 3).

    Raises
    ------
    CubliError
        ``edge`` not 1, 2 or 3; the FRF is not an edge FRF (one input).
    """
    k = _check_edge(edge)
    if frf.nu != 1:
        raise CubliError(f"edge {k}: the FRF has {frf.nu} inputs; an edge FRF has one")
    return JointTerm(
        label=label or f"edge {k}", frf=frf, model=EDGE_MODEL,
        to_model=lambda p: edge_params(p, k - 1), model_names=EDGE_NAMES,
        jacobian=lambda p, names: edge_jacobian(p, k, names), edge=k,
        outputs=None if outputs is None else tuple(outputs), weight=weight,
        frf_file=frf_file, frf_sha256=frf_sha256)


def corner_term(frf: FRFData, outputs: Sequence[str] | None = None,
                weight: str | None = None, label: str = "corner",
                frf_file: str | None = None, frf_sha256: str | None = None) -> JointTerm:
    """The term of a corner FRF: the corner model (``MODELS["corner"]``) of the 3D
    parameters themselves.

    Raises
    ------
    CubliError
        No corner model is registered.
    """
    model = MODELS.get("corner")
    if model is None:
        raise CubliError("a corner FRF needs the corner model, which this installation "
                         "does not have; fit the edge FRFs alone")
    names = tuple(n for n in FIT_PARAMETERS3D if n in model.fit_parameters)

    def jac(p: CornerParams, free: Sequence[str]) -> np.ndarray:
        return np.array([[1.0 if a == b else 0.0 for b in free] for a in names])

    return JointTerm(label=label, frf=frf, model=model, to_model=lambda p: p,
                     model_names=names, jacobian=jac, edge=None,
                     outputs=None if outputs is None else tuple(outputs), weight=weight,
                     frf_file=frf_file, frf_sha256=frf_sha256)


# --------------------------------------------------------------------------- problem


@dataclass
class _Setup:
    """A term prepared for fitting: its rows, cost, weighting and problem."""

    term: JointTerm
    rows: list
    model_rows: list
    names: tuple
    cost_key: str
    cost_note: str
    weighting: Weighting
    prob: Any = None
    frf_w: FRFData | None = None
    left_out: str = ""


class _JointProblem:
    """The summed cost as stacked whitened residuals in shared coordinates.

    Positive parameters are searched as ``log(value / start)``; the off-diagonal
    ``Theta_ij`` linearly in units of the mean diagonal of the start's ``Theta``.
    """

    def __init__(self, setups: Sequence[_Setup], start: CornerParams, free: Sequence[str],
                 sml: bool):
        self.start = start
        self.free = tuple(free)
        self.setups = list(setups)
        self.linear = np.array([n in OFF_DIAGONAL for n in self.free])  # linear coordinates
        scale = float(np.trace(start.Theta)) / 3.0
        v = values3d(start, self.free)
        self.ref = np.where(self.linear, scale, v)
        if np.any(~self.linear & ~(v > 0)):
            bad = [n for n, lin, x in zip(self.free, self.linear, v, strict=True)
                   if not lin and not x > 0]
            raise CubliError(f"joint fit: start value of {', '.join(bad)} must be > 0 (the "
                             "centre of mass in the positive octant, positive inertias and "
                             "dampings)")
        self.subs, self.used = [], []
        for s in self.setups:
            # the model parameters that move with the free ones (structural: c > 0)
            used = np.flatnonzero(np.any(s.term.jacobian(start, self.free) != 0, axis=1))
            if used.size == 0:
                raise CubliError(f"{s.term.label}: none of the free parameters "
                                 f"({', '.join(self.free)}) enters this FRF")
            cls = SMLProblem if (sml and s.cost_key == "sml") else _Problem
            kw = {"key": s.weighting.key} if cls is SMLProblem else {}
            names = tuple(s.term.model_names[i] for i in used)
            self.subs.append(cls(s.term.frf, s.rows, s.model_rows, s.weighting,
                                 s.term.to_model(start), names, s.term.model, **kw))
            self.used.append(used)
        self.size = sum(2 * sub.G_hat.size for sub in self.subs)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.where(self.linear, -1.0, -LOG_RANGE)
        return lo, -lo

    def params(self, x: np.ndarray) -> CornerParams:
        vals = np.where(self.linear, x * self.ref, self.ref * np.exp(np.where(self.linear, 0, x)))
        return with_values3d(self.start, dict(zip(self.free, vals, strict=True)))

    def x_of(self, p: CornerParams) -> np.ndarray:
        v = values3d(p, self.free)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.linear, v / self.ref, np.log(np.maximum(v, 1e-300) / self.ref))

    def dparam_dx(self, p: CornerParams) -> np.ndarray:
        return np.where(self.linear, self.ref, values3d(p, self.free))

    def residual(self, x: np.ndarray) -> np.ndarray:
        try:
            p = self.params(x)
            parts = [sub.residual(sub.x_of(s.term.to_model(p)))
                     for s, sub in zip(self.setups, self.subs, strict=True)]
        except CubliError:  # no physical body, or an edge without an upright equilibrium
            return np.full(self.size, 1e6)
        return np.concatenate(parts)

    def term_jacobians(self, p: CornerParams, fixed_weights: bool = False) -> list[np.ndarray]:
        """Per term: Jacobian of its stacked whitened residual by the physical shared free
        parameters, (2 m F, n); ``fixed_weights``: without the change of the sample ML
        weights (the weights at the estimate as fixed weights, for the uncertainty)."""
        out = []
        for s, sub, used in zip(self.setups, self.subs, self.used, strict=True):
            pm = s.term.to_model(p)
            if fixed_weights or not isinstance(sub, SMLProblem):
                Jm = sub.jac_physical(pm)
            else:
                Jm = sub.jac(sub.x_of(pm)) / sub.dparam_dx(pm)[None, :]
            out.append(Jm @ s.term.jacobian(p, self.free)[used])
        return out

    def jac(self, x: np.ndarray) -> np.ndarray:
        p = self.params(x)
        return np.vstack(self.term_jacobians(p)) * self.dparam_dx(p)[None, :]


# --------------------------------------------------------------------------- checks


def _identifiability(prob: _JointProblem, labels: Sequence[str]) -> str:
    """Refuse a free set the FRFs do not determine (CubliError naming the parameters);
    returns a one-line description of the check."""
    J = prob.jac(prob.x_of(prob.start))
    free = prob.free
    unseen = [n for j, n in enumerate(free) if not np.any(J[:, j])]
    if unseen:
        off = [n for n in unseen if n in OFF_DIAGONAL]
        why = (" (the off-diagonal entries of the inertia tensor enter no edge FRF: an edge "
               "sees only Theta_kk of its own axis); add a corner FRF or leave them fixed"
               if off else "; fix them or add the FRF of that edge")
        raise CubliError(f"cannot fit {', '.join(unseen)} from {', '.join(labels)}: no FRF "
                         f"depends on {'it' if len(unseen) == 1 else 'them'}{why}")
    Jn = J / np.linalg.norm(J, axis=0)
    _, s, vt = np.linalg.svd(Jn, full_matrices=False)
    if s[-1] < RANK_TOL * s[0]:
        v = vt[-1]
        big = np.argsort(-np.abs(v))
        names = [free[i] for i in big if abs(v[i]) > 0.1 * np.abs(v).max()]
        c_only = all(n.startswith("c_") for n in names)
        hint = (": the edges see c only through |c_perp,k|^2 = |c|^2 - c_k^2 of each "
                "edge, so c needs all three edges (or a corner FRF)" if c_only else
                (": all torques and inertias scale together with K_m; hold K_m (the "
                 "datasheet)" if any(n.startswith("K_m") for n in names) else ""))
        raise CubliError(f"cannot fit {', '.join(free)} from {', '.join(labels)}: the "
                         f"combination of {', '.join(names)} leaves every FRF unchanged "
                         f"(relative singular value {s[-1] / s[0]:.1e}){hint}")
    return (f"locally identifiable: {len(free)} parameters, smallest relative singular "
            f"value {s[-1] / s[0]:.2e}")


def resolve_free3d(terms: Sequence[JointTerm], free: Sequence[str] | None,
                   fixed: Mapping[str, float]) -> tuple[str, ...]:
    """The shared free set: ``free`` (default :data:`DEFAULT_FREE3D`, without the
    off-diagonal ``Theta_ij`` when no term is a corner FRF, and without the parameters of
    edges no FRF was measured on when there is no corner FRF) minus ``fixed``."""
    unknown = [n for n in list(free or []) + list(fixed) if n not in FIT_PARAMETERS3D]
    if unknown:
        raise CubliError(f"unknown corner parameter(s) {', '.join(unknown)}; known: "
                         f"{', '.join(FIT_PARAMETERS3D)}")
    if free is None:
        corner = any(t.edge is None for t in terms)
        edges = {t.edge for t in terms if t.edge is not None}
        names = [n for n in DEFAULT_FREE3D if corner or (
            n not in OFF_DIAGONAL and _edge_of(n) in edges | {None})]
    else:
        names = list(free)
        if len(set(names)) != len(names):
            raise CubliError(f"--free: parameter listed twice in {', '.join(names)}")
    names = [n for n in names if n not in fixed]
    if not names:
        raise CubliError("no free parameters left after --fix")
    return tuple(names)


def _edge_of(name: str) -> int | None:
    """The edge whose FRF alone shows ``name`` (Theta_kk and wheel k's parameters); None
    for c (all three edges) and the off-diagonal entries (none)."""
    if name in THETA_ENTRIES:
        i, j = THETA_ENTRIES[name]
        return i + 1 if i == j else None
    return None if name.startswith("c_") else int(name[-1])


def _prepare(term: JointTerm, cost: str) -> _Setup:
    rows, model_rows, names = _select_outputs(term.frf, term.outputs, term.model)
    cost_key, note = resolve_cost(term.frf, cost)
    frf, left_out = _drop_singular_lines(term.frf, rows, term.weight)  # as fit_frf
    term = dataclasses.replace(term, frf=frf) if left_out else term
    w = make_weighting(term.frf, rows, "auto" if term.weight is None else term.weight)
    if w.key == "total":
        raise CubliError(
            f"{term.label}: the joint fit weights with the noise covariance, whose weights "
            f"do not depend on the errors (sandwich uncertainty); the total-variance "
            f"weighting of {', '.join(names)} needs the single-FRF bootstrap: fit more "
            "outputs or give the noise weighting")
    return _Setup(term, rows, model_rows, tuple(names), cost_key, note, w,
                  left_out=left_out)


def _starts(prob: _JointProblem, n_starts: int, seed: int) -> list[tuple[str, np.ndarray]]:
    """The given start and ``n_starts - 1`` spreads of up to a factor 2 in every positive
    parameter (the off-diagonal entries kept), drawn with ``seed``; a draw that describes
    no physical body (the housing inertia not positive definite) is drawn again."""
    x0 = prob.x_of(prob.start)
    rng = np.random.default_rng(seed)
    out = [("start", x0)]
    for i in range(max(0, n_starts - 1)):
        for _ in range(100):
            step = rng.uniform(-math.log(2.0), math.log(2.0), x0.size)
            x = np.where(prob.linear, x0, x0 + step)
            try:
                p = prob.params(x)
                for s in prob.setups:
                    s.term.to_model(p)
            except CubliError:
                continue
            out.append((f"spread {i + 1}", x))
            break
    return out


# --------------------------------------------------------------------------- uncertainty


@dataclass(frozen=True)
class _TermStats:
    """What a term adds to the uncertainty: information, sandwich middle, scatter."""

    H: np.ndarray
    Mid: np.ndarray
    info: np.ndarray
    g_cov: np.ndarray | None
    trace_total: float
    line_var: np.ndarray
    nl: tuple[float, float]


def _information(J: np.ndarray, frf: FRFData, rows: list) -> np.ndarray:
    """Fisher information of one FRF (:func:`cubli_sysid.fit.crb.information_from_frf`)
    for the unwhitened Jacobian ``J`` (m, F, n) of its fitted elements; nan without a
    total and noise covariance."""
    S = frf.cov_total[:, rows][:, :, rows]
    N = frf.cov_noise[:, rows][:, :, rows]
    n = J.shape[-1]
    if frf.realizations < 2 or not (np.all(np.isfinite(S)) and np.all(np.isfinite(N))):
        return np.full((n, n), np.nan)
    return information_from_frf(np.swapaxes(J, 0, 1), S, N, int(frf.realizations) - 1)


def _fix_weights(prob: _JointProblem, p_hat: CornerParams) -> None:
    """Freeze every sample ML term's weights at the estimate: the FRF with its covariances
    at the model (:func:`sml_weighting_frf`) and the weighting there, as fit_frf does."""
    for s, sub in zip(prob.setups, prob.subs, strict=True):
        if isinstance(sub, SMLProblem):
            frf_w = sml_weighting_frf(s.term.frf, s.rows, sub, s.term.to_model(p_hat))
            w = make_weighting(frf_w, s.rows, s.weighting.key)
            s.weighting = Weighting(w.key, w.description, w.dof, w.chol, w.S_white,
                                    w.line_var, s.weighting.note)
            sub.Linv = np.linalg.inv(w.chol)
            s.frf_w = frf_w
        else:
            s.frf_w = s.term.frf


def _term_stats(s: _Setup, sub: _Problem, used: np.ndarray, Jp: np.ndarray,
                p_hat: CornerParams, free: Sequence[str]) -> _TermStats:
    """Information, sandwich middle and realization scatter of one term at the estimate
    (``Jp``: its whitened Jacobian (2 m F, n) with the weights fixed)."""
    frf, rows = s.frf_w, s.rows
    m, F, n = len(rows), frf.f.size, Jp.shape[1]
    Dw = (Jp[: m * F] + 1j * Jp[m * F:]).reshape(m, F, n)
    Sw = s.weighting.S_white
    Mid = 0.5 * np.real(np.einsum("ifa,fij,jfb->ab", np.conj(Dw), Sw, Dw))
    pm = s.term.to_model(p_hat)
    g_cov = None
    if frf.G_realizations is not None and frf.G_realizations.shape[0] >= 2:
        Dg = sub.whiten(frf.vec("G_realizations")[:, rows] - sub.model(pm)[None])
        g = np.real(Dw.reshape(m * F, n).conj().T @ Dg.reshape(Dg.shape[0], m * F).T)
        g_cov = np.atleast_2d(np.cov(g, ddof=1)) / g.shape[1]
    J = np.einsum("amf,ab->mfb", sub.sensitivity(pm, sub.free),
                  s.term.jacobian(p_hat, free)[used])
    line_var = np.asarray(s.weighting.line_var)
    if not np.sum(line_var) > 0:
        # the unbiased estimate of tr((W Sigma)^2) from an R - 1 dof total covariance
        # clips at 0 for many elements (a corner FRF): the plug-in value instead
        line_var = np.real(np.einsum("fij,fji->f", Sw, Sw))
    return _TermStats(H=Jp.T @ Jp, Mid=Mid, info=_information(J, frf, rows), g_cov=g_cov,
                      trace_total=float(np.sum(np.real(np.einsum("fii->f", Sw)))),
                      line_var=line_var, nl=nonlinear_ratio(frf, rows))


def _inv(A: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.full(A.shape, np.nan)


def _covariance(stats: Sequence[_TermStats], uncertainty: str) -> dict:
    """The joint covariance (sandwich over lines, or realization-level variances with the
    lines' correlations), the expected cost and its spread, and the per-term shares of the
    expected cost."""
    H = sum(t.H for t in stats)
    Mid = sum(t.Mid for t in stats)
    Hinv = _inv(H)
    cov_lines = Hinv @ Mid @ Hinv
    cov_lines = 0.5 * (cov_lines + cov_lines.T)
    have_real = all(t.g_cov is not None for t in stats)
    cov_real = Hinv @ sum(t.g_cov for t in stats) @ Hinv if have_real else None
    nonlinear = any(t.nl[0] > t.nl[1] for t in stats)
    method = uncertainty
    if method == "auto":
        method = "realizations" if (have_real and nonlinear) else "lines"
    if method == "realizations" and not have_real:
        raise CubliError("--uncertainty realizations: every FRF needs per-realization FRFs "
                         "(G_realizations) from at least 2 realizations")
    trace = [t.trace_total for t in stats]
    expected_t = [tr - float(np.trace(Hinv @ t.Mid)) for tr, t in zip(trace, stats, strict=True)]
    cov = cov_lines
    if method == "realizations":
        cov = scaled_covariance(cov_real, cov_lines)  # variances from the realizations
        # the part of each term's error the fit removes, E ||P e||^2 = tr(H cov), from
        # the same realization-level covariance (as fit_frf)
        expected_t = [tr - float(np.trace(t.H @ cov_real))
                      for tr, t in zip(trace, stats, strict=True)]
    return {"cov": cov, "cov_lines": cov_lines, "cov_real": cov_real, "method": method,
            "expected_t": expected_t, "cost_std_t": [float(math.sqrt(np.sum(t.line_var)))
                                                     for t in stats]}


def _std(C: np.ndarray, names: Sequence[str]) -> dict[str, float]:
    return {n: float(math.sqrt(C[i, i])) if C[i, i] >= 0 else float("nan")
            for i, n in enumerate(names)}


def predicted_std(stats: Sequence[_TermStats], free: Sequence[str],
                  which: Sequence[int]) -> dict[str, dict[str, float]]:
    """Predicted std of the parameters the terms ``which`` see, from their information
    alone: ``crb`` (inverse of the summed Fisher information) and ``sandwich`` (the fit's
    covariance form). Parameters no term of ``which`` depends on (the off-diagonal
    ``Theta_ij`` for edges) are left out: such a fit holds them."""
    sel = [stats[i] for i in which]
    info = sum(t.info for t in sel)
    H = sum(t.H for t in sel)
    seen = [i for i in range(len(free)) if H[i, i] > 0]
    ix = np.ix_(seen, seen)
    names = [free[i] for i in seen]
    Hinv = _inv(H[ix])
    return {"crb": _std(_inv(info[ix]), names),
            "sandwich": _std(Hinv @ sum(t.Mid for t in sel)[ix] @ Hinv, names)}


@_single_threaded
def fit_joint(
    terms: Sequence[JointTerm],
    start: CornerParams | None = None,
    free: Sequence[str] | None = None,
    fixed: Mapping[str, float] | None = None,
    nominal: CornerParams | None = None,
    cost: str = "auto",
    uncertainty: str = "auto",
    n_starts: int = 4,
    seed: int = 0,
    max_nfev: int = 200,
) -> JointFitResult:
    """Fit the shared 3D parameters to several FRFs at once (module docstring).

    Parameters
    ----------
    terms : sequence of JointTerm
        The FRFs (:func:`edge_term`, :func:`corner_term`), independent experiments.
    start : CornerParams, optional
        Start values and the values of the fixed parameters (default the corner model's
        nominal); masses, wheel positions and transverse wheel inertias always come
        from it.
    free : sequence of str, optional
        Free parameters by the names of :data:`FIT_PARAMETERS3D`; default
        :func:`resolve_free3d` (everything the terms see but ``K_m``).
    fixed : mapping, optional
        ``{name: value}`` set before fitting and held.
    nominal : CornerParams, optional
        Reference values for the report (default ``start``).
    cost : {"auto", "sml", "paper"}
        The cost of every term (as :func:`cubli_sysid.fit.fit_frf`).
    uncertainty : {"auto", "lines", "realizations"}
        As :func:`cubli_sysid.fit.fit_frf`: ``auto`` takes the realization-level
        variances when any term shows nonlinear distortions.
    n_starts, seed, max_nfev
        Optimiser starts (the start and spreads of up to a factor 2), their seed, the
        evaluation budget of each.

    Returns
    -------
    JointFitResult

    Raises
    ------
    CubliError
        No terms or duplicate labels, unknown names, a free set the FRFs do not determine
        (the message names the parameters and why), a weighting the data cannot support.
    """
    terms = list(terms)
    if not terms:
        raise CubliError("joint fit: no FRF given")
    labels = [t.label for t in terms]
    if len(set(labels)) != len(labels):
        raise CubliError(f"joint fit: FRFs of the same experiment twice ({', '.join(labels)}); "
                         "each edge and the corner at most once")
    if uncertainty not in ("auto", "lines", "realizations"):
        raise CubliError(f"--uncertainty: unknown method {uncertainty!r}; choose auto, "
                         "lines, realizations")
    if int(n_starts) < 1:
        raise CubliError(f"--starts must be >= 1, got {n_starts}")
    fixed = {k: float(v) for k, v in (fixed or {}).items()}
    free_t = resolve_free3d(terms, free, fixed)
    start = with_values3d(MODELS["corner"].nominal if start is None else start, fixed)
    nominal = start if nominal is None else nominal
    setups = [_prepare(t, cost) for t in terms]
    paper = _JointProblem(setups, start, free_t, sml=False)
    ident = _identifiability(paper, labels)
    opt = _optimise(paper, int(n_starts), seed, max_nfev, starts=_starts(paper, n_starts, seed))
    prob = paper
    if any(s.cost_key == "sml" for s in setups):
        # as fit_frf: the paper's cost (weights fixed) gets close first
        prob = _JointProblem(setups, start, free_t, sml=True)
        starts = [("paper optimum", opt.res.x)] + (
            [("start", prob.x_of(start))] if int(n_starts) > 1 else [])
        opt = _optimise(prob, len(starts), seed, max_nfev, starts=starts)
    p_hat = prob.params(opt.res.x)
    _fix_weights(prob, p_hat)
    Jps = prob.term_jacobians(p_hat, fixed_weights=True)
    stats = [_term_stats(s, sub, used, Jp, p_hat, free_t)
             for s, sub, used, Jp in zip(prob.setups, prob.subs, prob.used, Jps, strict=True)]
    u = _covariance(stats, uncertainty)
    return _result(prob, opt, p_hat, stats, u, dict(
        start=start, nominal=nominal, fixed=fixed, ident=ident, uncertainty=uncertainty,
        n_starts=int(n_starts), seed=seed, max_nfev=max_nfev, cost=cost))


def _term_result(s: _Setup, sub: _Problem, p_hat: CornerParams, stats: _TermStats,
                 expected: float, cost_std: float) -> TermResult:
    """The record of one term at the estimate: its cost, validation and residuals."""
    pm = s.term.to_model(p_hat)
    r = sub.residual(sub.x_of(pm))
    cost = float(r @ r)
    val = cost_validation(s.frf_w, s.rows, s.weighting, sub.Linv, cost, expected, cost_std,
                          *stats.nl)
    key = "var_noise" if s.weighting.key == "noise" else "var_total"
    frf = s.term.frf
    return TermResult(
        label=s.term.label, edge=s.term.edge, model=s.term.model, model_params=pm,
        outputs=s.names, lines=np.asarray(frf.lines), f=np.asarray(frf.f), fs=float(frf.fs),
        G_hat=frf.vec("G")[s.rows], G_model=sub.model(pm),
        residual_var=s.frf_w.vec(key)[s.rows], weighting=s.weighting, cost_key=s.cost_key,
        cost_note=s.cost_note, cost=cost, expected_cost=expected, cost_std=cost_std,
        validation=val, realizations=int(frf.realizations), periods=int(frf.periods),
        frf_file=s.term.frf_file, frf_sha256=s.term.frf_sha256)


def _warnings(p_hat: CornerParams, free: Sequence[str], std: Mapping[str, float],
              at_bound: Sequence[str], terms: Sequence[TermResult], converged: bool,
              corner: bool) -> tuple[list[str], list[str]]:
    """Warnings (poorly determined parameters, bounds, model errors, non-convergence)
    and notes (what an edges-only fit holds)."""
    warnings_, notes = [], []
    poor = [n for n in free if not std[n] <= 0.5 * abs(value3d(p_hat, n))]
    if poor:
        warnings_.append(f"{', '.join(poor)} poorly determined (relative std above 50 % or "
                         "undefined): fix them from an independent source or add an FRF")
    if at_bound:
        warnings_.append(f"{', '.join(at_bound)} ended at a bound of the search range")
    for t in terms:
        if t.validation["verdict"] != "consistent":
            warnings_.append(f"{t.label}: {t.validation['detail']}")
    if not converged:
        warnings_.append("the optimiser did not converge; the values are the best found")
    held = [n for n in OFF_DIAGONAL if n not in free]
    if held and not corner:
        notes.append(f"{', '.join(held)} held at their start values: edge experiments do not "
                     "see the off-diagonal entries of the inertia tensor (a corner FRF does)")
    return warnings_, notes


def _result(prob: _JointProblem, opt, p_hat: CornerParams, stats: Sequence[_TermStats],
            u: dict, ctx: dict) -> JointFitResult:
    """Assemble the :class:`JointFitResult`."""
    free = prob.free
    terms = [_term_result(s, sub, p_hat, st, e, c) for s, sub, st, e, c in zip(
        prob.setups, prob.subs, stats, u["expected_t"], u["cost_std_t"], strict=True)]
    std = _std(u["cov"], free)
    lb, ub = prob.bounds()
    at_bound = [n for n, xi, lo, hi in zip(free, opt.res.x, lb, ub, strict=True)
                if xi <= lo + 1e-6 or xi >= hi - 1e-6]
    n_conv = sum(r["status"] > 0 for r in opt.runs)
    message = (f"converged ({opt.res.message.rstrip('.')}); {n_conv} of {len(opt.runs)} "
               "final start(s) converged" if opt.converged else
               f"did not converge: {opt.res.message}")
    corner = any(t.edge is None for t in terms)
    warnings_, notes = _warnings(p_hat, free, std, at_bound, terms, opt.converged, corner)
    warnings_ += [f"{s.term.label}: {s.left_out}" for s in prob.setups if s.left_out]
    edges = [i for i, t in enumerate(terms) if t.edge is not None]
    predicted = {"edges": predicted_std(stats, free, edges) if edges else None,
                 "corner": (predicted_std(stats, free, [i for i, t in enumerate(terms)
                                                        if t.edge is None])
                            if corner else None),
                 "all": predicted_std(stats, free, range(len(terms)))}
    R_min = min(t.realizations for t in terms)
    real = u["method"] == "realizations"
    settings = {"free": list(free), "fixed": ctx["fixed"], "n_starts": ctx["n_starts"],
                "seed": ctx["seed"], "max_nfev": ctx["max_nfev"], "cost": ctx["cost"],
                "uncertainty": ctx["uncertainty"], "identifiability": ctx["ident"]}
    uncertainty = {
        "method": u["method"], "requested": ctx["uncertainty"],
        "dof": R_min - 1 if real else None,
        "t95": _t95(R_min - 1) if real else 1.959963984540054,
        "std_lines": _std(u["cov_lines"], free),
        "std_realizations": None if u["cov_real"] is None else _std(u["cov_real"], free),
        "description": (
            "realization-level variances (each FRF's per-realization FRFs projected onto "
            "the parameters, summed over the experiments), correlations from the lines"
            if real else "sandwich over the lines of every FRF with its total covariance "
            "(summed information of independent experiments)"),
    }
    cost = float(sum(t.cost for t in terms))
    expected = float(sum(u["expected_t"]))
    cost_std = float(math.sqrt(sum(c**2 for c in u["cost_std_t"])))
    validation = joint_validation(cost, expected, cost_std,
                                  [dict(t.validation, label=t.label) for t in terms])
    if validation["verdict"] != "consistent":
        warnings_.insert(0, validation["detail"])
    return JointFitResult(
        params=p_hat, start=ctx["start"], nominal=ctx["nominal"], free=free,
        covariance=u["cov"], std=std, crb=_inv(sum(t.info for t in stats)), cost=cost,
        expected_cost=expected, cost_std=cost_std,
        validation=validation,
        terms=tuple(terms), converged=opt.converged, message=message, settings=settings,
        starts=opt.runs, warnings=warnings_, notes=notes, uncertainty=uncertainty,
        predicted=predicted, at_bound=tuple(at_bound))


def _t95(dof: int) -> float:
    import scipy.stats

    return float(scipy.stats.t.ppf(0.975, dof))
