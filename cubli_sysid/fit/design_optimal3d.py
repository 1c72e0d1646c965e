"""Optimal corner excitation: the power per line and per wheel of an orthogonal multisine.

The corner counterpart of :mod:`cubli_sysid.fit.design_optimal` (same criteria, same
solver machinery) for ``design --optimize --inputs 3``.

**The information.** In experiment e of an orthogonal design the references at line k are
column e of ``diag(A_k) W`` (``W`` the 3-point DFT matrix, the phases aside) and, in
closed loop with the nominal corner LQR, the aligned input spectra of the MIMO estimator
are ``U_k = S_k diag(A_k) W`` (:func:`cubli_sysid.corner.loop.input_sensitivity3d`), so
``U_k U_k^H = nu S_k diag(A_k^2) S_k^H = 2 nu S_k diag(p_k) S_k^H`` with the per-wheel line
powers ``p_ik = A_ik^2 / 2``. The equation error of each aligned experiment,
``e = Y_R[:, e] - G U_R[:, e]``, has the covariance ``C_e,k = level_k / (R P N)`` with
``level_k`` independent of the excitation and of the loop (the noise of the measured
outputs, :mod:`cubli_sysid.corner.loop`). Since ``vec E = (U^T kron I) vec(G_hat - G)``
(vec column-major, element (i, j) at ``i + ny j``), the Fisher information the SML cost
(:mod:`cubli_sysid.fit.sml`) attains is

    I = 2 sum_k Re J_k^H [(U_k U_k^H)^T kron C_e,k^-1] J_k
      = sum_k sum_i p_ik M_ik,   M_ik = 4 nu R P N Re (dG_k s_ik)^H level_k^-1 (dG_k s_ik)

with ``J_k = d vec(G_k) / d eta`` and ``s_ik`` column i of ``S_k``: linear in the powers,
``dG_k s_ik`` being the sensitivity of the response to wheel i's current direction.

**The noise level.** From a previous corner FRF (:func:`noise_from_frf3d`):
``level_k = mean_e M_k C_z,ke M_k^H R P N`` with ``M_k = [-G_k, I]`` and ``C_z`` the FRF's
``spectra_cov_noise``; or from the simulator's noise settings in closed form
(:func:`noise_from_settings3d`, :func:`cubli_sysid.corner.loop.output_noise_level`).

**The constraint.** Each wheel keeps the flat design's rms: ``sum_k p_ik = rms_i^2`` for
every wheel i (a product of simplices; each line keeps at least 10 % of its flat power,
:data:`DEFAULT_FLOOR3D`). The
solver is :func:`~cubli_sysid.fit.design_optimal.optimize_power_blocks`, the edge's with a
budget per block: multiplicative steps renormalised within each wheel, Frank-Wolfe steps
towards the best vertex of the wheel with the largest gap, Newton steps with one multiplier
per wheel; the stopping rule is the summed Frank-Wolfe gap. Then each wheel whose peak
exceeds ``max_current`` is scaled down (its flat comparison too).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.corner.control import CornerLQR
from cubli_sysid.corner.loop import input_sensitivity3d, output_noise_level
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.corner.plant import CornerModel
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import DEFAULT_MAX_CURRENT
from cubli_sysid.excitation.orthogonal import OrthogonalDesign, design_orthogonal
from cubli_sysid.fit.design_optimal import (
    LineNoise,
    PowerDesign,
    check_optimize,
    criterion_value,
    optimize_power_blocks,
    relative_scales,
)
from cubli_sysid.frf.data import FRFData

#: Inputs (wheels) of a corner design.
NU = 3

#: Default smallest power of a line, as a fraction of the flat design's (amplitude 32 % of
#: flat). Ten times the edge's: with 1 % a target design that puts three quarters of a
#: wheel's power on one line leaves the other lines so weak that the FRF there (and the
#: local polynomial method's transport) is poorer than first order, and the Monte Carlo std
#: of the parameters it does not target exceeds the prediction by 26 to 39 % (Theta_w,
#: C_w); with 10 % by 4 to 21 %, for the same gain on the targets (docs/design.md).
DEFAULT_FLOOR3D = 0.1


def noise_from_frf3d(frf: FRFData, outputs: Sequence[str] | None = None) -> LineNoise:
    """The equation-error level of a previous corner FRF (module docstring).

    Parameters
    ----------
    frf : FRFData
        A multi-input FRF with ``spectra_cov_noise`` (``estimate`` of a corner log). The
        spectra must be aligned on the references (orthogonal and unitary across the
        experiments), as ``estimate`` does for corner logs: the level divides the
        per-experiment covariance by the number of experiments on that assumption.
    outputs : sequence of str, optional
        Outputs to keep (default every output of the FRF).

    Returns
    -------
    LineNoise
        ``level`` (F, ny, ny): ``C_e R P N`` [output unit^2].

    Raises
    ------
    CubliError
        One input, no spectra covariances, an unknown output, non-finite or non-positive
        noise.
    """
    if frf.nu < 2:
        raise CubliError("--noise-frf: a one-input (edge) FRF; --inputs 3 needs a corner FRF")
    if frf.spectra_cov_noise is None:
        raise CubliError("--noise-frf: the FRF file has no covariances of the input and "
                         "output spectra (a version-1 file); estimate it again")
    outputs = tuple(frf.outputs if outputs is None else outputs)
    for o in outputs:
        if o not in frf.outputs:
            raise CubliError(f"--noise-frf: output {o!r} not in the FRF ({', '.join(frf.outputs)})")
    rows = [frf.outputs.index(o) for o in outputs]
    nu = frf.nu
    sel = list(range(nu)) + [nu + o for o in rows]
    C = np.asarray(frf.spectra_cov_noise)[:, :, sel][:, :, :, sel]  # (F, E, nz, nz)
    G = np.moveaxis(np.asarray(frf.G)[rows], -1, 0)  # (F, ny, nu)
    F, ny = G.shape[0], len(rows)
    M = np.concatenate([-G, np.broadcast_to(np.eye(ny), (F, ny, ny))], axis=2)
    Ce = np.einsum("fia,feab,fjb->fij", M, C, np.conj(M)) / C.shape[1]
    level = 0.5 * (Ce + np.conj(np.swapaxes(Ce, 1, 2))) * (
        frf.realizations * frf.periods * frf.samples_per_period)
    diag = np.real(np.einsum("fii->fi", level))
    if not (np.all(np.isfinite(level)) and np.all(diag > 0)):
        raise CubliError("--noise-frf: the FRF's noise covariance must be finite and positive "
                         "at every line")
    return LineNoise(np.asarray(frf.f, dtype=float), outputs, level,
                     "FRF equation-error covariance")


def noise_from_settings3d(params: CornerParams, f: np.ndarray, fs: float,
                          outputs: Sequence[str], model: CornerModel, settings=None,
                          layout=None, lpm_periods: int | None = None,
                          samples_per_period: int | None = None) -> LineNoise:
    """The equation-error level of the corner simulator's white noises in closed form.

    With ``lpm_periods`` the level is that of the spectra the local polynomial method
    (``estimate``'s default) returns from ``lpm_periods`` periods of ``samples_per_period``
    samples: the white-noise level times ``1 + q0`` (the variance its transient estimate
    adds at the line, :func:`cubli_sysid.frf.lpm.lpm_setup`). The closed form holds the
    sensor and input noise only: at the lowest lines (below about 1 Hz on the default
    design) the LPM's noise estimate of the wheel rates is far larger (the slow wheel-speed
    motion leaks into the neighbour bins), so plan with a measured level there
    (:func:`noise_from_frf3d`).

    Parameters
    ----------
    params : CornerParams
        The plant.
    f : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    outputs : sequence of str
        Outputs kept (of ``model.outputs``).
    model : CornerModel
    settings : CornerSettings, optional
        Default ``CornerSettings()`` (its ``acc_noise``, ``gyro_noise``, ``wheel_noise``,
        ``input_noise``, ``tau_c``).
    layout : ImuLayout, optional
        Default face centres.
    """
    if settings is None:
        from cubli_sysid.corner.simulation import CornerSettings

        settings = CornerSettings()
    level = output_noise_level(params, f, fs, acc_noise=settings.acc_noise,
                               gyro_noise=settings.gyro_noise,
                               wheel_noise=settings.wheel_noise,
                               input_noise=settings.input_noise, tau_c=settings.tau_c,
                               layout=layout, model=model)
    source = "simulator noise settings"
    if lpm_periods is not None:
        from cubli_sysid.frf.lpm import lpm_setup

        N = int(samples_per_period)
        lines = np.rint(np.asarray(f, dtype=float) * N / float(fs)).astype(np.int64)
        level = level * (1.0 + lpm_setup(lines, N, int(lpm_periods)).q0)[:, None, None]
        source += " (local polynomial method)"
    rows = [model.outputs.index(o) for o in outputs]
    return LineNoise(np.asarray(f, dtype=float), tuple(outputs), level[:, rows][:, :, rows],
                     source)


@dataclass(frozen=True)
class DesignInformation3D:
    """The Fisher information of a corner design per unit power of each wheel and line.

    Attributes
    ----------
    names : tuple of str
        Free parameters.
    values : ndarray, shape (n,)
        Their prior values [SI].
    scales : ndarray, shape (n,)
        ``|value|``: the unit of the relative coordinates [SI].
    f : ndarray, shape (F,)
        Lines [Hz].
    M : ndarray, shape (nu, F, n, n)
        Information per unit power ``p_ik = A_ik^2 / 2`` [1/A^2], relative units:
        ``I(p) = sum_ik p_ik M_ik``.
    S : ndarray, shape (F, nu, nu), complex
        Input sensitivity at the lines.
    """

    names: tuple[str, ...]
    values: np.ndarray
    scales: np.ndarray
    f: np.ndarray
    M: np.ndarray
    S: np.ndarray

    def information(self, power: np.ndarray) -> np.ndarray:
        """``sum_ik p_ik M_ik`` for powers (nu, F) [A^2], shape (n, n), relative units."""
        return np.einsum("if,ifab->ab", np.asarray(power, dtype=float), self.M)

    def covariance(self, power: np.ndarray) -> np.ndarray:
        """Predicted covariance of the relative parameter errors, shape (n, n)."""
        return np.linalg.inv(self.information(power))

    def std(self, power: np.ndarray) -> np.ndarray:
        """Predicted std of every free parameter [SI], shape (n,)."""
        return np.sqrt(np.diag(self.covariance(power))) * self.scales

    def current_rms(self, power: np.ndarray) -> np.ndarray:
        """Rms of each wheel current's excited part over the experiments,
        ``sqrt(sum_jk |S_k,ij|^2 p_jk)`` [A], shape (nu,)."""
        return np.sqrt(np.einsum("fij,jf->i", np.abs(self.S) ** 2, np.asarray(power)))


def design_information3d(model: CornerModel, params: CornerParams, names: Sequence[str],
                         f: np.ndarray, fs: float, noise: LineNoise, realizations: int,
                         periods: int, samples_per_period: int,
                         ctrl: CornerLQR | None = None) -> DesignInformation3D:
    """The information per unit power of each wheel and line (module docstring).

    Parameters
    ----------
    model : CornerModel
    params : CornerParams
        The prior plant.
    names : sequence of str
        Free parameters.
    f : ndarray, shape (F,)
        Lines [Hz].
    fs : float
        Sample rate [Hz].
    noise : LineNoise
        ``level`` of the equation error; its ``outputs`` are the fitted outputs.
    realizations, periods, samples_per_period : int
        R, P and N of the design.
    ctrl : CornerLQR, optional
        Default the nominal corner LQR.
    """
    names = tuple(names)
    f = np.asarray(f, dtype=float)
    _, dG = model.frf_sensitivity(params, f, fs, names)  # (n, ny, nu, F)
    rows = [model.outputs.index(o) for o in noise.outputs]
    values = model.to_vector(params, names)
    scales = relative_scales(model, names, values, fs)
    S = input_sensitivity3d(params, f, fs, ctrl, model)  # (F, nu, nu)
    D = dG[:, rows] * scales[:, None, None, None]  # relative units
    V = np.einsum("aojf,fji->ifoa", D, S)  # (nu, F, ny, n): dG s_i
    W = np.linalg.inv(noise.at(f))
    scale = 4.0 * S.shape[1] * realizations * periods * samples_per_period
    M = scale * np.real(np.einsum("ifoa,fop,ifpb->ifab", np.conj(V), W, V))
    return DesignInformation3D(names, values, scales, f, 0.5 * (M + np.swapaxes(M, 2, 3)), S)


# --------------------------------------------------------------------------- the design


@dataclass(frozen=True)
class OptimalDesign3D:
    """Outcome of :func:`optimal_design3d`.

    Attributes
    ----------
    design : OrthogonalDesign
        The optimized orthogonal multisine (``extra`` records the optimization).
    flat : OrthogonalDesign
        The flat design of the same options at the same per-wheel rms.
    info : DesignInformation3D
    criterion : str
    targets : tuple of str
    std, std_flat : ndarray, shape (n,)
        Predicted std of the free parameters [SI].
    value, value_flat : float
        The criterion for both.
    optimum : PowerDesign
        Powers (nu, F) before the peak check.
    rms_scale : ndarray, shape (nu,)
        Factor per wheel the peak limit imposed (1: none).
    """

    design: OrthogonalDesign
    flat: OrthogonalDesign
    info: DesignInformation3D
    criterion: str
    targets: tuple[str, ...]
    std: np.ndarray
    std_flat: np.ndarray
    value: float
    value_flat: float
    optimum: PowerDesign
    rms_scale: np.ndarray


def _per_wheel(value, default: float) -> np.ndarray:  # noqa: ANN001
    v = np.asarray(default if value is None else value, dtype=float)
    return np.broadcast_to(v, (NU,)).astype(float)


def _fit_peak3d(options: dict, f: np.ndarray,
                amplitudes: np.ndarray) -> tuple[OrthogonalDesign, np.ndarray]:
    """The orthogonal design of ``amplitudes`` (nu, F) with the phases of ``options``,
    each wheel scaled down until its peak over every experiment is within its
    ``max_current``; the factors applied (nu,)."""
    limit = _per_wheel(options.get("max_current"), DEFAULT_MAX_CURRENT)
    rms = np.sqrt(0.5 * np.sum(amplitudes**2, axis=1))
    opts = {**options, "amplitude_spectrum": [(f, a) for a in amplitudes]}
    scale = np.ones(NU)
    for _ in range(4):
        trial = design_orthogonal(NU, **{**opts, "rms": list(rms * scale),
                                         "max_current": 1e300})
        peak = np.max(np.abs(trial.r()), axis=(0, 1, 3))  # (nu,)
        if np.all(peak <= limit):
            break
        scale = scale * np.minimum(1.0, limit / peak * (1.0 - 1e-9))
    return design_orthogonal(NU, **{**opts, "rms": list(rms * scale)}), scale


def optimal_design3d(model: CornerModel, params: CornerParams, names: Sequence[str],
                     noise: LineNoise | None, criterion: str = "D",
                     targets: Sequence[str] = (), floor: float = DEFAULT_FLOOR3D,
                     ctrl: CornerLQR | None = None, record: dict | None = None,
                     **options) -> OptimalDesign3D:
    """The orthogonal multisine whose per-wheel line amplitudes minimise ``criterion``.

    Parameters
    ----------
    model : CornerModel
    params : CornerParams
        The prior plant.
    names : sequence of str
        Free parameters of the fit to plan for.
    noise : LineNoise or None
        Equation-error level (:func:`noise_from_frf3d`); None: the simulator's default
        noises in closed form (:func:`noise_from_settings3d`), every output.
    criterion : {"D", "A", "targets"}
    targets : sequence of str
    floor : float
        Smallest power of a line as a fraction of the flat design's (0 <= floor < 1).
    ctrl : CornerLQR, optional
        Default the nominal corner LQR.
    record : dict, optional
        Extra entries for the design's record.
    **options
        Keyword arguments of :func:`design_orthogonal` but ``inputs`` and
        ``amplitude_spectrum`` (``rms`` and ``max_current`` may be per wheel).

    Raises
    ------
    CubliError
        A bad option, criterion or target; a singular information.
    """
    floor, names, W = check_optimize(options, floor, names, criterion, targets)
    flat = design_orthogonal(NU, **options)
    if noise is None:
        noise = noise_from_settings3d(params, flat.f, flat.fs, model.outputs, model)
    info = design_information3d(model, params, names, flat.f, flat.fs, noise,
                                flat.realizations, flat.periods, flat.samples_per_period, ctrl)
    p_flat = 0.5 * flat.amplitudes**2
    opt = optimize_power_blocks(info.M, p_flat.sum(1), W, floor * p_flat)
    design, scale = _fit_peak3d(options, flat.f, np.sqrt(2.0 * opt.power))
    p = 0.5 * design.amplitudes**2
    if np.any(scale != 1.0):
        flat = design_orthogonal(NU, **{**options, "rms": list(np.asarray(
            flat.extra["rms"]) * scale)})
    p_ref = 0.5 * flat.amplitudes**2
    std, std_flat = info.std(p), info.std(p_ref)
    extra = {**design.extra, "amplitude_source": "optimized",
             "optimized_criterion": criterion, "optimized_targets": list(targets),
             "optimized_free": list(names), "optimized_noise": noise.source,
             "optimized_outputs": list(noise.outputs), "optimized_floor": floor,
             "optimized_converged": bool(opt.converged),
             "optimized_rms_scale": [float(s) for s in scale],
             "optimized_budget": "per wheel: each wheel keeps the flat design's rms",
             "predicted_std": std, "predicted_std_flat": std_flat, **(record or {})}
    design = OrthogonalDesign(design.fs, design.samples_per_period, design.periods,
                              design.transient_periods, design.lines, design.amplitudes,
                              design.phases, design.detection_lines, design.seed, extra)
    return OptimalDesign3D(design, flat, info, criterion, tuple(targets), std, std_flat,
                           criterion_value(info.M.reshape(-1, *info.M.shape[2:]),
                                           p.reshape(-1), W),
                           criterion_value(info.M.reshape(-1, *info.M.shape[2:]),
                                           p_ref.reshape(-1), W), opt, scale)
