"""Optimal excitation design: the power per line that minimises the predicted covariance.

The fit's parameter covariance is, to first order, the inverse of the Fisher information
of the FRF errors (:func:`cubli_sysid.fit.crb.crb_from_covariance`):
``I = 2 sum_k Re J_k^H Sigma_k^-1 J_k`` with ``J_k = dG/d eta`` at line k (the model
sensitivities the fit uses) and ``Sigma_k`` the covariance of vec(G_hat) at line k.

**How the excitation enters.** The multisine r is added to the controller's output,
``u = r - K y`` (paper Fig. 7), and the plant sees ``u`` plus the input noise w; the
outputs are measured with noise v. In closed loop, ``u = S r - S K (G w + v)`` and
``y = G u + G w + v`` with ``S = 1 / (1 + K G)`` the input sensitivity, so the
reference-aligned ratio ``G_hat = Y_R / U_R`` has the error ``(G w + v) / U`` at first
order: the noise terms do not depend on the excitation, and the covariance of G_hat falls
as ``1 / |U_k|^2`` with ``U_k = S_k A_k`` the current's line amplitude for a reference
line of amplitude ``A_k``. It also falls as ``1 / (R P)`` (the mean over realizations and
periods) and, for a fixed sample rate, as ``1 / N`` (the DFT of N samples of white noise
scaled by 2/N has variance ``4 sigma^2 / N``). :class:`LineNoise` holds the part that is
independent of the design, ``level_k = Sigma_k |U_k|^2 R P N``, taken from a previous FRF
(:func:`noise_from_frf`) or from the simulator's white noises (:func:`noise_from_settings`:
``level_k = 4 (G_k G_k^H sigma_w^2 + diag(sigma_v^2))``).

The information is then linear in the line powers ``p_k = A_k^2 / 2`` (rms of r
``sqrt(sum p_k)``): ``I(p) = sum_k p_k M_k`` with
``M_k = 4 R P N |S_k|^2 Re(J_k^H level_k^-1 J_k)``, here in relative units (``J_k`` times
the parameter values; one sample for the delay ``tau``), and :func:`optimize_power`
minimises a convex criterion of ``C(p) = I(p)^-1`` over ``sum p_k = rms^2``,
``p_k >= floor``: D-optimal ``log det C`` (scale invariant), A-optimal ``tr C`` (the sum of
relative variances), or the sum of the relative variances of named parameters. The
algorithm combines the classical multiplicative (exponentiated-gradient) update of
D-optimal input design on the power distribution, with a monotone step control, with
Frank-Wolfe steps (which bring back emptied lines) and Newton steps on the lines that
carry power; the Frank-Wolfe gap, a bound on the distance to the optimum, is the stopping
rule (the equivalence theorem: at the D-optimum ``tr(C M_k) rms^2 <= n`` on every line,
with equality where power is above the floor). :func:`optimize_power_blocks` is the same
with a budget per block of lines (the corner's wheels, :mod:`.design_optimal3d`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from cubli_sysid.edge.control import closed_loop_frf, lqr_edge
from cubli_sysid.edge.params import NOMINAL, EdgeParams
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import OrthogonalDesign
from cubli_sysid.fit.crb import ill_posed_information
from cubli_sysid.frf.data import FRFData
from cubli_sysid.models import PlantModel

#: Criteria of :func:`optimize_power`.
CRITERIA: tuple[str, ...] = ("D", "A", "targets")

#: Default smallest power of a line, as a fraction of the flat design's power per line
#: (amplitude 10 % of flat): every line stays measurable (the FRF estimator needs
#: ``U_R != 0`` and first-order error propagation needs a fair signal-to-noise ratio).
DEFAULT_FLOOR = 0.01


@dataclass(frozen=True)
class LineNoise:
    """The excitation-independent noise of vec(G) per line (module docstring).

    Attributes
    ----------
    f : ndarray, shape (F0,)
        Frequencies [Hz], increasing.
    outputs : tuple of str
        The elements of vec(G) (outputs of the edge's one input), in row order.
    level : ndarray, shape (F0, m, m), complex
        ``Sigma_k |U_k|^2 R P N``: the covariance of vec(G_hat) at line k times the
        squared current line amplitude [A^2], the realizations, periods and samples per
        period [output unit^2].
    source : str
        Where it came from (for the design file's record).
    """

    f: np.ndarray
    outputs: tuple[str, ...]
    level: np.ndarray
    source: str

    def at(self, f: np.ndarray) -> np.ndarray:
        """The level at the frequencies ``f`` [Hz], shape (F, m, m): linear interpolation
        of every element (a convex combination of covariances stays one).

        Raises
        ------
        CubliError
            A frequency outside the range of :attr:`f` (no extrapolation).
        """
        f = np.asarray(f, dtype=float)
        tol = 1e-9 * max(1.0, float(self.f[-1]))
        if f.min() < self.f[0] - tol or f.max() > self.f[-1] + tol:
            raise CubliError(
                f"--noise-frf: the noise level covers {self.f[0]:g} to {self.f[-1]:g} Hz, the "
                f"design's lines span {f.min():g} to {f.max():g} Hz (no extrapolation)")
        m = self.level.shape[1]
        out = np.empty((f.size, m, m), dtype=complex)
        for i in range(m):
            for j in range(m):
                out[:, i, j] = (np.interp(f, self.f, self.level[:, i, j].real)
                                + 1j * np.interp(f, self.f, self.level[:, i, j].imag))
        return out


def noise_from_frf(frf: FRFData, outputs: Sequence[str] | None = None) -> LineNoise:
    """The noise level of a previous edge FRF: ``cov_noise |U_R|^2 R P N``.

    Parameters
    ----------
    frf : FRFData
        A one-input FRF (its ``cov_noise``, ``U_R``, R, P and N).
    outputs : sequence of str, optional
        Outputs to keep (default every output of the FRF).

    Raises
    ------
    CubliError
        Several inputs, an unknown output, or non-finite or non-positive noise.
    """
    if frf.nu != 1:
        raise CubliError(f"--noise-frf: an FRF of {frf.nu} inputs; only edge (one-input) FRFs "
                         "are supported")
    outputs = tuple(frf.outputs if outputs is None else outputs)
    for o in outputs:
        if o not in frf.outputs:
            raise CubliError(f"--noise-frf: output {o!r} not in the FRF ({', '.join(frf.outputs)})")
    rows = [frf.outputs.index(o) for o in outputs]
    cov = frf.cov_noise[:, rows][:, :, rows]
    u2 = np.abs(frf.U_R[0, 0]) ** 2
    scale = u2 * frf.realizations * frf.periods * frf.samples_per_period
    level = cov * scale[:, None, None]
    diag = np.real(np.einsum("fii->fi", level))
    if not (np.all(np.isfinite(level)) and np.all(diag > 0)):
        raise CubliError("--noise-frf: the FRF's noise covariance must be finite and positive "
                         "at every line")
    return LineNoise(np.asarray(frf.f, dtype=float), outputs, level, "FRF noise covariance")


def nominal_gain(fs: float) -> np.ndarray:
    """The nominal controller's gain (the LQR of the nominal parameters, as the simulator
    and the hardware use), shape (3,) [A/rad, A s/rad, A s/rad]."""
    return lqr_edge(NOMINAL, fs).K


def input_sensitivity(params: EdgeParams, f: np.ndarray, fs: float,
                      K: np.ndarray | None = None) -> np.ndarray:
    """``S = U / R = 1 / (1 + K G)`` at ``f`` [Hz], shape (F,), complex: the current per
    unit reference in closed loop with the gain ``K`` (default :func:`nominal_gain`)."""
    K = nominal_gain(fs) if K is None else np.asarray(K, dtype=float)
    return closed_loop_frf(params, K, np.asarray(f, dtype=float), fs)[0]


def noise_from_settings(params: EdgeParams, f: np.ndarray, fs: float, input_noise: float,
                        meas_noise: Sequence[float], outputs: Sequence[str]) -> LineNoise:
    """The noise level of the simulator's white noises (module docstring).

    Parameters
    ----------
    params : EdgeParams
        The plant (its sampled-data FRF ``G``, input delay included).
    f : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    input_noise : float
        Std of the white noise on the applied current [A].
    meas_noise : sequence of 3 floats
        Std of the white measurement noise of theta_h [rad], omega_h [rad/s] and
        omega_w [rad/s].
    outputs : sequence of str
        Outputs kept, among theta_h, omega_h, omega_w.
    """
    from cubli_sysid.edge.model import frf_sampled
    from cubli_sysid.edge.params import OUTPUTS

    f = np.asarray(f, dtype=float)
    rows = [OUTPUTS.index(o) for o in outputs]
    G = frf_sampled(params, f, fs)[rows]  # (m, F)
    sv2 = np.asarray(meas_noise, dtype=float)[rows] ** 2
    level = 4.0 * (input_noise**2 * np.einsum("if,jf->fij", G, np.conj(G))
                   + np.diag(sv2)[None])
    return LineNoise(f, tuple(outputs), level, "simulator noise settings")


@dataclass(frozen=True)
class DesignInformation:
    """The Fisher information of a design per unit line power, in relative units.

    Attributes
    ----------
    names : tuple of str
        The free parameters.
    values : ndarray, shape (n,)
        Their prior values [SI].
    scales : ndarray, shape (n,)
        The unit of the relative coordinates [SI]: ``|value|``, or for a linear coordinate
        (the delay ``tau``) the model's step (one sample).
    f : ndarray, shape (F,)
        The design's lines [Hz].
    M : ndarray, shape (F, n, n)
        Information of line k per unit power ``p_k = A_k^2 / 2`` [1/A^2], relative units:
        ``I(p) = sum_k p_k M_k``.
    S : ndarray, shape (F,), complex
        Input sensitivity (current per unit reference) at the lines.
    """

    names: tuple[str, ...]
    values: np.ndarray
    scales: np.ndarray
    f: np.ndarray
    M: np.ndarray
    S: np.ndarray

    def covariance(self, power: np.ndarray) -> np.ndarray:
        """Predicted covariance of the relative parameter errors, shape (n, n)."""
        return np.linalg.inv(np.einsum("f,fab->ab", np.asarray(power, dtype=float), self.M))

    def std(self, power: np.ndarray) -> np.ndarray:
        """Predicted std of every free parameter [SI], shape (n,)."""
        return np.sqrt(np.diag(self.covariance(power))) * self.scales

    def current_rms(self, power: np.ndarray) -> float:
        """Rms of the current's excited part ``sum_k |S_k|^2 p_k`` (square root) [A]."""
        return math.sqrt(float(np.sum(np.abs(self.S) ** 2 * power)))


def design_information(model: PlantModel, params, names: Sequence[str], f: np.ndarray,
                       fs: float, noise: LineNoise, realizations: int, periods: int,
                       samples_per_period: int, K: np.ndarray | None = None
                       ) -> DesignInformation:
    """The information per unit power of each line of a design (module docstring).

    Parameters
    ----------
    model : PlantModel
        The edge model (its ``frf_sensitivity``, as the fit uses it).
    params : EdgeParams
        The prior plant.
    names : sequence of str
        Free parameters.
    f : ndarray, shape (F,)
        The design's lines [Hz].
    fs : float
        Sample rate [Hz].
    noise : LineNoise
        Its ``outputs`` are the fitted outputs.
    realizations, periods, samples_per_period : int
        R, P and N of the design.
    K : ndarray, optional
        Controller gain (default :func:`nominal_gain`).
    """
    names = tuple(names)
    f = np.asarray(f, dtype=float)
    _, dG = model.frf_sensitivity(params, f, fs, names)  # (n, ny, 1, F)
    rows = [model.outputs.index(o) for o in noise.outputs]
    values = model.to_vector(params, names)
    scales = relative_scales(model, names, values, fs)
    J = np.moveaxis(dG[:, rows, 0, :], (0, 1, 2), (2, 1, 0)) * scales  # (F, m, n) relative
    W = np.linalg.inv(noise.at(f))
    S = input_sensitivity(params, f, fs, K)
    scale = 4.0 * realizations * periods * samples_per_period * np.abs(S) ** 2
    M = scale[:, None, None] * np.real(np.einsum("fia,fij,fjb->fab", np.conj(J), W, J))
    return DesignInformation(names, values, scales, f, 0.5 * (M + np.swapaxes(M, 1, 2)), S)


def relative_scales(model: PlantModel, names: Sequence[str], values: np.ndarray,
                    fs: float) -> np.ndarray:
    """The unit of each relative coordinate [SI]: ``|value|``, or the model's step for a
    linear coordinate; CubliError for a zero prior value."""
    scales = np.array([model.linear_scale(n, fs) if model.coordinate(n) == "linear"
                       else abs(v) for n, v in zip(names, values, strict=True)])
    if np.any(scales == 0):
        zero = names[int(np.flatnonzero(scales == 0)[0])]
        raise CubliError(f"the prior value of {zero} is 0: its relative variance is undefined "
                         "(give a prior with a positive value or leave it out of --free)")
    return scales


def check_optimize(options: dict, floor: float, names: Sequence[str], criterion: str,
                   targets: Sequence[str]) -> tuple[float, tuple[str, ...], np.ndarray | None]:
    """The checked floor, free names and criterion weights of an optimization; CubliError
    for ``--amplitudes`` or a floor outside [0, 1)."""
    if options.get("amplitude_spectrum") is not None:
        raise CubliError("--amplitudes cannot be combined with --optimize (the optimization "
                         "chooses the amplitudes)")
    floor = float(floor)
    if not 0.0 <= floor < 1.0:
        raise CubliError(f"the line power floor must be in [0, 1), got {floor:g}")
    names = tuple(names)
    return floor, names, criterion_weights(names, criterion, targets)


def criterion_weights(names: Sequence[str], criterion: str,
                      targets: Sequence[str] = ()) -> np.ndarray | None:
    """The weight matrix of ``tr(W C)`` (None for D): identity for A, the targets' diagonal.

    Raises
    ------
    CubliError
        Unknown criterion, no target or a target that is not free.
    """
    if criterion not in CRITERIA:
        raise CubliError(f"--criterion must be one of D, A, got {criterion!r}")
    n = len(names)
    if criterion == "D":
        return None
    if criterion == "A":
        return np.eye(n)
    if not targets:
        raise CubliError("--target: no parameter given")
    w = np.zeros(n)
    for t in targets:
        if t not in names:
            raise CubliError(f"--target: {t!r} is not a free parameter; free: {', '.join(names)}")
        w[names.index(t)] = 1.0
    return np.diag(w)


def criterion_value(M: np.ndarray, power: np.ndarray, W: np.ndarray | None) -> float:
    """``log det C`` (``W`` None) or ``tr(W C)`` with ``C = (sum p_k M_k)^-1``; inf where
    the information is singular."""
    info = np.einsum("f,fab->ab", power, M)
    sign, logdet = np.linalg.slogdet(info)
    if sign <= 0 or not np.isfinite(logdet):
        return math.inf
    if W is None:
        return -float(logdet)
    return float(np.trace(W @ np.linalg.inv(info)))


def _gain(M: np.ndarray, power: np.ndarray, W: np.ndarray | None) -> np.ndarray:
    """``-d criterion / d p_k`` (>= 0), shape (F,)."""
    C = np.linalg.inv(np.einsum("f,fab->ab", power, M))
    B = C if W is None else C @ W @ C
    return np.einsum("ab,fba->f", B, M)


@dataclass(frozen=True)
class PowerDesign:
    """Outcome of :func:`optimize_power`.

    Attributes
    ----------
    power : ndarray, shape (F,)
        Line powers ``A_k^2 / 2`` [A^2]; ``sum = rms^2``.
    value : float
        The criterion at ``power``.
    gap : float
        Frank-Wolfe gap at the end (a bound on ``value - optimum``).
    iterations : int
    converged : bool
    """

    power: np.ndarray
    value: float
    gap: float
    iterations: int
    converged: bool


def optimize_power(M: np.ndarray, total: float, W: np.ndarray | None = None,
                   floor: float | np.ndarray = 0.0, tol: float = 1e-8,
                   max_iter: int = 20000) -> PowerDesign:
    """Minimise ``log det C`` (``W`` None) or ``tr(W C)`` over the line powers.

    Parameters
    ----------
    M : ndarray, shape (F, n, n)
        Information per unit power of each line (symmetric, positive semidefinite).
    total : float
        ``sum_k p_k`` (the squared rms of the design) [A^2].
    W : ndarray, shape (n, n), optional
        Weights of the A-type criterion; None: D-optimal.
    floor : float or ndarray, shape (F,)
        Smallest power of each line [A^2] (``sum floor < total``).
    tol : float
        Stop when the Frank-Wolfe gap (a bound on the distance to the optimum) is below
        ``tol`` (D: in log det units) or ``tol`` times the criterion (A-type).
    max_iter : int

    Returns
    -------
    PowerDesign

    Raises
    ------
    CubliError
        The flat distribution has singular information (the parameters are not
        identifiable from these lines), or the floor leaves no power to distribute.
    """
    r = optimize_power_blocks(M[None], np.array([float(total)]), W,
                              np.asarray(floor, dtype=float), tol, max_iter)
    return PowerDesign(r.power[0], r.value, r.gap, r.iterations, r.converged)


def optimize_power_blocks(M: np.ndarray, totals: np.ndarray, W: np.ndarray | None = None,
                          floor: np.ndarray | float = 0.0, tol: float = 1e-8,
                          max_iter: int = 20000) -> PowerDesign:
    """:func:`optimize_power` with a budget per block of lines (the corner's wheels): the
    powers lie on a product of simplices; the multiplicative step renormalises within
    every block, the Frank-Wolfe step moves in the block of the largest gap, the Newton
    step has one multiplier per block, the stopping rule is the summed gap.

    Parameters
    ----------
    M : ndarray, shape (B, F, n, n)
        Information per unit power of line k of block b (a wheel).
    totals : ndarray, shape (B,)
        ``sum_k p_bk`` of each block [A^2].
    W : ndarray, shape (n, n), optional
        Weights of the A-type criterion; None: D-optimal.
    floor : float or ndarray, shape (B, F)
        Smallest power of each line [A^2].
    tol, max_iter
        As :func:`optimize_power` (the gap is summed over the blocks).

    Returns
    -------
    PowerDesign
        ``power`` of shape (B, F).

    Raises
    ------
    CubliError
        A floor that leaves a block no power; a singular information at the flat start.
    """
    B, F = M.shape[:2]
    Mf = M.reshape(B * F, *M.shape[2:])
    lo = np.broadcast_to(np.asarray(floor, dtype=float), (B, F)).reshape(-1).copy()
    free = np.asarray(totals, dtype=float) - lo.reshape(B, F).sum(1)
    if not np.all(free > 0):
        raise CubliError("the smallest line powers leave no power to distribute"
                         + (" on a wheel" if B > 1 else ""))
    block = np.repeat(np.arange(B), F)
    q = np.repeat(free / F, F)
    value = criterion_value(Mf, lo + q, W)
    if not math.isfinite(value) or ill_posed_information(np.einsum("f,fab->ab", lo + q, Mf)):
        raise CubliError("the Fisher information of the flat design is singular: the free "
                         "parameters are not identifiable from these lines and outputs")
    eta, gap, it = 1.0, math.inf, 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        g = _gain(Mf, lo + q, W)
        gaps = free * g.reshape(B, F).max(1) - (q * g).reshape(B, F).sum(1)
        gap = float(gaps.sum())
        if gap <= _tolerance(value, W, tol):
            break
        q, value, eta = _eg_step(Mf, lo, q, free, block, W, value, g, eta)
        q, value = _fw_step(Mf, lo, q, free, block, W, value, g, gaps)
        q, value = _newton_step(Mf, lo, q, block, W, value)
    converged = gap <= _tolerance(value, W, tol)
    return PowerDesign((lo + q).reshape(B, F), value, float(gap), it, bool(converged))


def _tolerance(value: float, W: np.ndarray | None, tol: float) -> float:
    """Gap tolerance: absolute for D (log det: a relative change of the determinant),
    relative for the A-type criteria."""
    return tol if W is None else tol * abs(value)


def _eg_step(M, lo, q, free, block, W, value, g, eta):  # noqa: ANN001, ANN202
    """Multiplicative step within every block (gains relative to the block's mean),
    halving ``eta`` until the criterion does not increase."""
    mean = np.bincount(block, q * g) / free
    z = g / np.maximum(mean[block], 1e-300)
    logq = np.log(np.maximum(q, 1e-300))
    while eta > 1e-14:
        step = logq + eta * (z - 1.0)
        q_new = np.exp(step - step.max())
        q_new *= (free / np.bincount(block, q_new))[block]
        v_new = criterion_value(M, lo + q_new, W)
        if v_new <= value:
            return q_new, v_new, min(eta * 1.5, 1e6)
        eta *= 0.5
    return q, value, eta


def _fw_step(M, lo, q, free, block, W, value, g, gaps):  # noqa: ANN001, ANN202
    """Frank-Wolfe step in the block of the largest gap, towards all its free power on
    its line of largest gain, when that line is (nearly) empty."""
    b = int(np.argmax(gaps))
    idx = np.flatnonzero(block == b)
    k = int(idx[np.argmax(g[idx])])
    if q[k] > 1e-6 * free[b]:
        return q, value
    e = q.copy()
    e[idx] = 0.0
    e[k] = free[b]

    def crit(t: float) -> float:
        return criterion_value(M, lo + (1 - t) * q + t * e, W)

    t = float(minimize_scalar(crit, bounds=(0.0, 1.0), method="bounded",
                              options={"xatol": 1e-10}).x)
    v = crit(t)
    return ((1 - t) * q + t * e, v) if v < value else (q, value)


def _hessian(M: np.ndarray, power: np.ndarray, W: np.ndarray | None) -> np.ndarray:
    """Second derivatives of the criterion in the line powers, shape (F, F)."""
    C = np.linalg.inv(np.einsum("f,fab->ab", power, M))
    X = np.einsum("ab,fbc->fac", C, M)  # C M_k
    if W is None:  # d2(-log det I) = tr(C M_k C M_l)
        return np.einsum("kab,lba->kl", X, X, optimize=True)
    Y = X @ C  # C M_k C
    T = np.einsum("ab,lbc,kca->kl", W, X, Y, optimize=True)
    return T + T.T


def _newton_step(M, lo, q, block, W, value):  # noqa: ANN001, ANN202
    """Newton step on the lines above the floor, every block's total held (one
    multiplier per block), kept feasible, accepted only if the criterion decreases."""
    tot = np.bincount(block, q)
    S = np.flatnonzero(q > 1e-9 * tot[block])
    if S.size < 2:
        return q, value
    p = lo + q
    d = -_gain(M, p, W)[S]
    H = _hessian(M, p, W)[np.ix_(S, S)]
    blocks = np.unique(block[S])
    A = (block[S][None, :] == blocks[:, None]).astype(float)  # (nb, |S|)
    nb = blocks.size
    K = np.zeros((S.size + nb, S.size + nb))
    K[:S.size, :S.size], K[:S.size, S.size:], K[S.size:, :S.size] = H, A.T, A
    dq = np.linalg.lstsq(K, np.concatenate([-d, np.zeros(nb)]), rcond=None)[0][:S.size]
    neg = dq < 0
    t = min(1.0, float(np.min(q[S][neg] / -dq[neg])) * (1 - 1e-6)) if neg.any() else 1.0
    for _ in range(30):
        q_new = q.copy()
        q_new[S] = np.maximum(q[S] + t * dq, 0.0)
        v_new = criterion_value(M, lo + q_new, W)
        if v_new < value:
            return q_new, v_new
        t *= 0.5
    return q, value


# --------------------------------------------------------------------------- the design


def predicted_std(model: PlantModel, params, names: Sequence[str], design: Design,
                  noise: LineNoise | None = None, K: np.ndarray | None = None
                  ) -> dict[str, float]:
    """The predicted std of the free parameters a fit of ``design``'s experiment reports.

    Parameters
    ----------
    model : PlantModel
        The edge model.
    params : EdgeParams
        The plant (prior or true).
    names : sequence of str
        Free parameters.
    design : Design
        An edge design (its lines, amplitudes, R, P and N).
    noise : LineNoise, optional
        Default: the simulator's default white noises, every output.
    K : ndarray, optional
        Controller gain (default :func:`nominal_gain`).

    Returns
    -------
    dict
        ``{name: std}`` [SI].
    """
    if noise is None:
        noise = default_noise(params, design.f, design.fs, model.outputs)
    info = design_information(model, params, names, design.f, design.fs, noise,
                              design.realizations, design.periods, design.samples_per_period, K)
    return dict(zip(info.names, (float(v) for v in info.std(0.5 * design.amplitudes**2)),
                    strict=True))


def default_noise(params: EdgeParams, f: np.ndarray, fs: float,
                  outputs: Sequence[str]) -> LineNoise:
    """:func:`noise_from_settings` with the simulator's default noises
    (:class:`cubli_sysid.edge.simulation.SimSettings`)."""
    from cubli_sysid.edge.simulation import SimSettings

    s = SimSettings()
    return noise_from_settings(params, f, fs, s.input_noise,
                               (s.tilt_noise, s.gyro_noise, s.wheel_noise), outputs)


@dataclass(frozen=True)
class StudyPrediction:
    """The predicted std of a Monte Carlo study's free parameters (:func:`study_prediction`).

    Attributes
    ----------
    names : tuple of str
        The study's free parameters.
    std : ndarray, shape (n,)
        Their predicted std [SI]: the ``predicted_std`` recorded by ``design --optimize``
        (at its prior plant and noise level).
    std_flat : ndarray, shape (n,), or None
        The design's ``predicted_std_flat`` (the flat design at the same rms), if recorded.
    """

    names: tuple[str, ...]
    std: np.ndarray
    std_flat: np.ndarray | None = None


def recorded_prediction(extra: dict) -> tuple[dict[str, float], tuple[str, ...]] | None:
    """The ``predicted_std`` a design's record holds, ``{name: std}`` [SI], and the
    outputs it was computed for (``optimized_free``, ``optimized_outputs``); None when the
    design records no (readable) prediction."""

    def names(key: str) -> list | None:
        v = extra.get(key)
        try:
            v = json.loads(v) if isinstance(v, (str, bytes)) else v
        except json.JSONDecodeError:
            return None
        return list(v) if isinstance(v, (list, tuple)) else None

    free, outputs = names("optimized_free"), names("optimized_outputs")
    std = np.atleast_1d(np.asarray(extra.get("predicted_std", []), dtype=float))
    if not free or std.shape != (len(free),) or not np.all(np.isfinite(std) & (std > 0)):
        return None
    return dict(zip(free, std.tolist(), strict=True)), tuple(outputs or ())


def study_prediction(design, settings: dict, free: Sequence[str]
                     ) -> StudyPrediction | None:
    """The predicted std of a study's free parameters, to set beside its Monte Carlo std.

    The design's recorded prediction (``design --optimize``: the predicted std of its fit
    at its prior plant and noise level), when it is for the study's fit: the same free
    parameters (a marginal std depends on which others are free) and fitted outputs.

    Parameters
    ----------
    design : Design or OrthogonalDesign
        The study's design (its ``extra`` holds the record).
    settings : dict
        The study's settings (``model``, ``fitted``).
    free : sequence of str
        The study's free parameters.

    Returns
    -------
    StudyPrediction or None
        None when the design records no prediction or one for another fit (other free
        parameters or outputs). Edge designs for edge studies, orthogonal (corner)
        designs of ``design --optimize --inputs 3`` for corner studies.
    """
    free = tuple(free)
    kind = ("edge" if isinstance(design, Design) else
            "corner" if isinstance(design, OrthogonalDesign) else None)
    if kind is None or settings.get("model", "edge") != kind:
        return None
    rec = recorded_prediction(design.extra)
    if rec is None:
        return None
    std, outputs = rec
    fitted = set(settings.get("fitted") or ())
    if set(std) != set(free) or (outputs and set(outputs) != fitted):
        return None
    flat = np.atleast_1d(np.asarray(design.extra.get("predicted_std_flat", []), dtype=float))
    flat_std = (np.array([dict(zip(std, flat.tolist(), strict=True))[n] for n in free])
                if flat.shape == (len(std),) else None)
    return StudyPrediction(free, np.array([std[n] for n in free]), flat_std)


@dataclass(frozen=True)
class OptimalDesign:
    """Outcome of :func:`optimal_design`.

    Attributes
    ----------
    design : Design
        The optimized multisine (its ``extra`` records the optimization).
    flat : Design
        The flat design of the same options at the same rms (the comparison).
    info : DesignInformation
    criterion : str
        ``"D"``, ``"A"`` or ``"targets"``.
    targets : tuple of str
    std, std_flat : ndarray, shape (n,)
        Predicted std of the free parameters [SI] for the optimized and the flat design.
    value, value_flat : float
        The criterion for both.
    optimum : PowerDesign
        The power distribution before the peak check.
    rms_scale : float
        Factor on the amplitudes the peak limit imposed (1: none).
    """

    design: Design
    flat: Design
    info: DesignInformation
    criterion: str
    targets: tuple[str, ...]
    std: np.ndarray
    std_flat: np.ndarray
    value: float
    value_flat: float
    optimum: PowerDesign
    rms_scale: float


def _fit_peak(options: dict, f: np.ndarray, amplitudes: np.ndarray) -> tuple[Design, float]:
    """The design of ``amplitudes`` with the phases of ``options``, scaled down until its
    peak is within ``max_current`` (the rms of r only falls); the factor applied."""
    limit = options.get("max_current")
    limit = 5.0 if limit is None else float(limit)
    rms = math.sqrt(0.5 * float(np.sum(amplitudes**2)))
    opts = {**options, "amplitude_spectrum": (f, amplitudes)}
    scale = 1.0
    for _ in range(4):
        trial = design_multisine(**{**opts, "rms": rms * scale, "max_current": 1e300})
        peak = float(np.max(np.abs(trial.r())))
        if peak <= limit:
            return design_multisine(**{**opts, "rms": rms * scale}), scale
        scale *= limit / peak * (1.0 - 1e-9)
    return design_multisine(**{**opts, "rms": rms * scale}), scale


def optimal_design(model: PlantModel, params, names: Sequence[str], noise: LineNoise | None,
                   criterion: str = "D", targets: Sequence[str] = (),
                   floor: float = DEFAULT_FLOOR, K: np.ndarray | None = None,
                   record: dict | None = None, **options) -> OptimalDesign:
    """The multisine whose line amplitudes minimise ``criterion`` of the predicted covariance.

    Parameters
    ----------
    model : PlantModel
        The edge model.
    params : EdgeParams
        The prior plant (its sensitivities and input sensitivity).
    names : sequence of str
        Free parameters of the fit to plan for.
    noise : LineNoise or None
        Noise level; None: the simulator's default white noises
        (:func:`noise_from_settings` with the defaults of
        :class:`cubli_sysid.edge.simulation.SimSettings`), every output.
    criterion : {"D", "A", "targets"}
        D: ``log det C``; A: ``tr C`` (relative variances); targets: the sum of the
        relative variances of ``targets``.
    targets : sequence of str
        For ``"targets"``.
    floor : float
        Smallest power of a line as a fraction of the flat design's (0 <= floor < 1).
    K : ndarray, optional
        Controller gain (default :func:`nominal_gain`).
    record : dict, optional
        Extra entries for the design's record (file names of the prior and the noise).
    **options
        Keyword arguments of :func:`design_multisine` (not ``amplitude_spectrum``): the
        lines, R, P, N, the phases, ``rms`` and the peak limit ``max_current``.

    Returns
    -------
    OptimalDesign

    Raises
    ------
    CubliError
        A bad option, criterion or target; a singular information.
    """
    floor, names, W = check_optimize(options, floor, names, criterion, targets)
    flat = design_multisine(**options)
    if noise is None:
        noise = default_noise(params, flat.f, flat.fs, model.outputs)
    info = design_information(model, params, names, flat.f, flat.fs, noise, flat.realizations,
                              flat.periods, flat.samples_per_period, K)
    p_flat = 0.5 * flat.amplitudes**2
    opt = optimize_power(info.M, float(p_flat.sum()), W, floor * p_flat)
    design, scale = _fit_peak(options, flat.f, np.sqrt(2.0 * opt.power))
    p = 0.5 * design.amplitudes**2
    p_ref = p_flat * scale**2  # the flat design at the same rms
    if scale != 1.0:
        flat = design_multisine(**{**options, "rms": flat.extra["rms"] * scale})
    std, std_flat = info.std(p), info.std(p_ref)
    extra = {**design.extra, "amplitude_source": "optimized",
             "optimized_criterion": criterion, "optimized_targets": list(targets),
             "optimized_free": list(names), "optimized_noise": noise.source,
             "optimized_outputs": list(noise.outputs), "optimized_floor": floor,
             "optimized_converged": bool(opt.converged), "optimized_rms_scale": scale,
             "predicted_std": std, "predicted_std_flat": std_flat, **(record or {})}
    design = Design(fs=design.fs, samples_per_period=design.samples_per_period,
                    periods=design.periods, transient_periods=design.transient_periods,
                    lines=design.lines, amplitudes=design.amplitudes, phases=design.phases,
                    detection_lines=design.detection_lines, seed=design.seed, extra=extra)
    return OptimalDesign(design, flat, info, criterion, tuple(targets), std, std_flat,
                         criterion_value(info.M, p, W), criterion_value(info.M, p_ref, W),
                         opt, scale)
