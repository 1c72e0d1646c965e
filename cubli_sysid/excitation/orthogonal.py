"""Orthogonal multisines for nu inputs (``cubli-sysid design --inputs 3``).

Realization ``r`` is played in ``nu`` experiments ``e = 0 .. nu-1``. Input ``i`` of
experiment ``e`` is the multisine of eq. (25) with the phases ``phi_ri(k) + 2 pi i e / nu``,
so at every line the ``nu x nu`` matrix of input spectra (inputs x experiments) is
``diag(A_ik exp(j phi_ri(k))) W`` with ``W`` the nu-point DFT matrix, ``W W^H = nu I``:
``G = Y U^-1`` is as well conditioned as the amplitudes allow (condition number
``max_i A_ik / min_i A_ik``, 1 for equal amplitudes).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.design import (
    _SCHROEDER_NOTE,
    AmplitudeSpectrum,
    _check_options,
    _check_peaks,
    _line_amplitudes,
)
from cubli_sysid.excitation.lines import MAX_TOTAL_SAMPLES, _int_option, select_lines
from cubli_sysid.excitation.multisine import Design, crest_factor, multisine
from cubli_sysid.excitation.phases import _lp_objective, schroeder_phases

#: Most inputs of an orthogonal design.
MAX_INPUTS = 16


@dataclass(frozen=True, eq=False)
class OrthogonalDesign:
    """An orthogonal random-phase multisine for ``nu`` inputs (the ``/design3d`` group).

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    periods, transient_periods : int
        Recorded and transient periods of every experiment.
    lines : ndarray of int (F,)
        Excited DFT bins (``f_k = k fs / N``), the same for every input.
    amplitudes : ndarray (nu, F)
        Sine amplitude of each line on each input [A] (an (F,) array is taken for every
        input).
    phases : ndarray (R, nu, F)
        Phase ``phi_ri(k)`` of line k on input i in realization r [rad]; experiment e adds
        ``2 pi i e / nu``.
    detection_lines : ndarray of int (D,)
        Unexcited bins of the band (odd and random-odd line sets).
    seed : int or None
    extra : dict
        The options and crest factors, as in :class:`~cubli_sysid.excitation.Design`.
    """

    fs: float
    samples_per_period: int
    periods: int
    transient_periods: int
    lines: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    detection_lines: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    seed: int | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        ph = np.asarray(self.phases, dtype=float)
        if ph.ndim != 3 or not 1 <= ph.shape[1] <= MAX_INPUTS:
            raise CubliError(f"orthogonal design: phases must have shape (R, nu, F) with "
                             f"1 <= nu <= {MAX_INPUTS}, got {ph.shape}")
        nu = ph.shape[1]
        amps = np.asarray(self.amplitudes, dtype=float)
        if amps.ndim == 1:
            amps = np.broadcast_to(amps, (nu, amps.size)).copy()
        if amps.ndim != 2 or amps.shape[0] != nu:
            raise CubliError(f"orthogonal design: amplitudes must have shape ({nu}, F), "
                             f"got {amps.shape}")
        for i in range(nu):  # the single-input checks (lines, amplitudes, timing) per input
            Design(self.fs, self.samples_per_period, self.periods, self.transient_periods,
                   self.lines, amps[i], ph[:, i, :], self.detection_lines)
        s = object.__setattr__
        s(self, "fs", float(self.fs))
        for k in ("samples_per_period", "periods", "transient_periods"):
            s(self, k, int(getattr(self, k)))
        s(self, "lines", np.asarray(self.lines, dtype=np.int64).reshape(-1))
        s(self, "detection_lines", np.asarray(self.detection_lines, dtype=np.int64).reshape(-1))
        s(self, "amplitudes", amps)
        s(self, "phases", ph)

    @property
    def inputs(self) -> int:
        """nu, the number of inputs (and of experiments per realization)."""
        return int(self.phases.shape[1])

    @property
    def experiments(self) -> int:
        """Experiments per realization (= inputs)."""
        return self.inputs

    @property
    def realizations(self) -> int:
        """R, the number of random-phase realizations."""
        return int(self.phases.shape[0])

    @property
    def f(self) -> np.ndarray:
        """Excited frequencies [Hz]."""
        return self.lines * (self.fs / self.samples_per_period)

    @property
    def samples_per_experiment(self) -> int:
        """Samples of one experiment, transient periods included."""
        return self.samples_per_period * (self.periods + self.transient_periods)

    @property
    def duration(self) -> float:
        """Play time of every experiment of every realization back to back [s]."""
        return self.realizations * self.experiments * self.samples_per_experiment / self.fs

    def shifts(self) -> np.ndarray:
        """The orthogonal phase shifts ``2 pi i e / nu``, shape (experiments, inputs) [rad]."""
        nu = self.inputs
        return 2 * np.pi * np.outer(np.arange(nu), np.arange(nu)) / nu

    def experiment_phases(self) -> np.ndarray:
        """Phases (R, experiments, inputs, F): ``phi_ri + 2 pi i e / nu``."""
        return self.phases[:, None, :, :] + self.shifts()[None, :, :, None]

    def r(self) -> np.ndarray:
        """One period of every realization, experiment and input, (R, nu, nu, N) [A]."""
        amps = self.amplitudes[None, None]  # (1, 1, nu, F)
        ph = self.experiment_phases()
        N = self.samples_per_period
        spec = np.zeros(ph.shape[:-1] + (N // 2 + 1,), dtype=complex)
        spec[..., self.lines] = 0.5 * N * amps * np.exp(1j * (ph - np.pi / 2))
        return np.fft.irfft(spec, n=N, axis=-1)

    def r_full(self, realization: int, experiment: int) -> np.ndarray:
        """Whole signal (nu, samples_per_experiment) of one experiment [A]."""
        per = self.r()[realization, experiment]
        return np.tile(per, (1, self.periods + self.transient_periods))

    def reference_spectra(self) -> np.ndarray:
        """Input spectra at the lines, (R, F, nu inputs, nu experiments), complex [A].

        The scaling of :func:`cubli_sysid.frf.estimator.period_spectra`: a sine of
        amplitude A has ``|X| = A``, so element (i, e) is ``A_ik exp(j (phi - pi/2))``.
        """
        ph = self.experiment_phases()  # (R, E, nu, F)
        X = self.amplitudes[None, None] * np.exp(1j * (ph - np.pi / 2))
        return np.transpose(X, (0, 3, 2, 1))

    def input_design(self, i: int) -> Design:
        """Input ``i`` alone as a single-input :class:`Design` (experiment 0's phases)."""
        return Design(self.fs, self.samples_per_period, self.periods, self.transient_periods,
                      self.lines, self.amplitudes[i], self.phases[:, i, :],
                      self.detection_lines, self.seed)


def orthogonal_from_design(design: Design, inputs: int = 3,
                           seed: int | None = None) -> OrthogonalDesign:
    """Orthogonal design with the lines, amplitudes and timing of a single-input design.

    Input 1 keeps the design's phases; the other inputs get independent uniform random
    phases from ``numpy.random.default_rng(seed)`` (default: the design's seed).
    """
    seed = design.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    R, F = design.phases.shape
    ph = rng.uniform(0.0, 2 * np.pi, size=(R, inputs, F))
    ph[:, 0, :] = design.phases
    return OrthogonalDesign(design.fs, design.samples_per_period, design.periods,
                            design.transient_periods, design.lines, design.amplitudes, ph,
                            design.detection_lines, seed, dict(design.extra))


# --------------------------------------------------------------------------- crest factor


def minimize_crest_factor_shifted(
    lines: np.ndarray, amplitudes: np.ndarray, phases: np.ndarray, shifts: np.ndarray, N: int,
    clip_iterations: int = 30, clip_level: float = 0.9,
    p_schedule: tuple[float, ...] = (8.0, 32.0, 128.0), max_iterations: int = 60,
) -> np.ndarray:
    """Lower the largest crest factor of the multisines ``phases + shifts[s]`` jointly.

    Each row of ``phases`` is played with every constant phase shift of ``shifts`` (the
    experiments of an orthogonal design); only the row's phases are free, so the shifts
    and the amplitude spectrum stay exact. The stages of
    :func:`~cubli_sysid.excitation.minimize_crest_factor`: clipping (the clipped signals'
    phases, less their shift, averaged as unit phasors over the shifts), then Lp
    continuation on ``sum_s log ||x_s||_p`` with the analytic gradient. The phases of the
    lowest ``max_s peak`` met are returned, never worse than the start.

    Parameters
    ----------
    lines : ndarray of int (F,)
    amplitudes : ndarray (F,)
    phases : ndarray (M, F)
        Starting phases [rad].
    shifts : ndarray (S,)
        Constant phase shifts [rad].
    N : int
        Samples per period.

    Returns
    -------
    ndarray (M, F)
        Phases in ``[0, 2 pi)``.
    """
    from scipy.optimize import minimize

    lines = np.asarray(lines, dtype=np.int64)
    amplitudes = np.asarray(amplitudes, dtype=float)
    c = np.asarray(shifts, dtype=float)[None, :, None]  # (1, S, 1)
    phi = np.atleast_2d(np.asarray(phases, dtype=float)).copy()
    M, F = phi.shape
    S = c.shape[1]

    def peaks(ph: np.ndarray) -> np.ndarray:
        x = multisine(lines, amplitudes, ph[:, None, :] + c, N)
        return np.max(np.abs(x), axis=-1).max(axis=1)

    best, best_peak = phi.copy(), peaks(phi)

    def keep(cand: np.ndarray, pk: np.ndarray) -> None:
        better = pk < best_peak
        best[better], best_peak[better] = cand[better], pk[better]

    cur = phi
    for _ in range(int(clip_iterations)):
        x = multisine(lines, amplitudes, cur[:, None, :] + c, N)  # (M, S, N)
        level = clip_level * np.max(np.abs(x), axis=-1, keepdims=True)
        X = np.fft.rfft(np.clip(x, -level, level), axis=-1)[..., lines]
        cur = np.angle(np.sum(np.exp(1j * (np.angle(X) + np.pi / 2 - c)), axis=1))
        keep(cur, peaks(cur))
    for p in p_schedule:

        def fun(v: np.ndarray, p: float = float(p)) -> tuple[float, np.ndarray]:
            rows = (v.reshape(M, 1, F) + c).reshape(M * S, F)
            value, grad, pk, _ = _lp_objective(rows.reshape(-1), lines, amplitudes, N,
                                               M * S, p)
            keep(v.reshape(M, F), pk.reshape(M, S).max(axis=1))
            return value, grad.reshape(M, S, F).sum(axis=1).reshape(-1)

        res = minimize(fun, best.reshape(-1), jac=True, method="CG",
                       options={"maxiter": int(max_iterations)})
        keep(res.x.reshape(M, F), peaks(res.x.reshape(M, F)))
    return np.mod(best, 2 * np.pi)


# --------------------------------------------------------------------------- the design


def _per_input(name: str, value: object, nu: int) -> list:
    """A scalar option for every input, or a sequence of ``nu`` values."""
    if isinstance(value, (list, tuple, np.ndarray)):
        vals = list(value)
        if len(vals) != nu:
            raise CubliError(f"{name}: {len(vals)} values for {nu} inputs (give one or {nu})")
        return vals
    return [value] * nu


def _orthogonal_phases(kind: str, lines: np.ndarray, amps: np.ndarray, R: int, N: int,
                       rng: np.random.Generator) -> np.ndarray:
    """Phases (R, nu, F) for ``--phases`` (input 0 drawn first, as the edge design)."""
    nu, F = amps.shape
    if kind == "schroeder":
        return np.stack([np.tile(schroeder_phases(amps[i]), (R, 1)) for i in range(nu)], 1)
    phi = np.moveaxis(rng.uniform(0.0, 2.0 * np.pi, size=(nu, R, F)), 0, 1).copy()
    if kind == "minimized":
        for i in range(nu):
            shifts = 2 * np.pi * i * np.arange(nu) / nu
            phi[:, i] = minimize_crest_factor_shifted(lines, amps[i], phi[:, i], shifts, N)
    return phi


def design_orthogonal(
    inputs: int = 3,
    fs: float = 50.0,
    f_min: float = 0.1,
    f_max: float = 5.0,
    df: float = 0.1,
    realizations: int = 4,
    periods: int = 7,
    transient_periods: int = 1,
    rms: float | Sequence[float] = 0.15,
    seed: int = 0,
    lines: str = "full",
    group_size: int | None = None,
    phases: str = "random",
    amplitude_spectrum: AmplitudeSpectrum | Sequence | None = None,
    max_current: float | Sequence[float] | None = None,
) -> OrthogonalDesign:
    """Design an orthogonal random-phase multisine for ``inputs`` inputs.

    The options are those of :func:`~cubli_sysid.excitation.design_multisine`, applied to
    every input; ``rms``, ``amplitude_spectrum`` and ``max_current`` may also give one
    value per input. The line set (and its detection lines) is common to all inputs, as
    an orthogonal design needs. ``phases="minimized"`` lowers, for each input and
    realization, the largest crest factor over its ``nu`` experiments
    (:func:`minimize_crest_factor_shifted`); ``max_current`` bounds the peak of every
    input in every experiment. ``amplitude_spectrum`` is one spectrum (an
    :class:`AmplitudeSpectrum` or ``(f, amplitude)`` arrays) for every input, or a list
    of ``inputs`` of them. With the same seed, the lines and input 1's random phases are
    those of the single-input design.

    Returns
    -------
    OrthogonalDesign

    Raises
    ------
    CubliError
        A bad option (the message names the command-line option) or a peak above
        ``max_current``.
    """
    nu = _int_option("--inputs", inputs, 1)
    if nu > MAX_INPUTS:
        raise CubliError(f"--inputs must be at most {MAX_INPUTS}, got {nu}")
    rms_l = _per_input("--rms", rms, nu)
    mc_l = _per_input("--max-current", max_current, nu)
    spec_l = (_per_input("--amplitudes", amplitude_spectrum, nu)
              if isinstance(amplitude_spectrum, list) else [amplitude_spectrum] * nu)
    opts = [_check_options(fs, f_min, f_max, df, realizations, periods, transient_periods,
                           rms_l[i], seed, lines, group_size, phases, mc_l[i])
            for i in range(nu)]
    o = opts[0]
    total = nu * o.R * (o.Pt + o.P) * o.N
    if total > MAX_TOTAL_SAMPLES:
        raise CubliError(f"{nu} experiments x --realizations {o.R} x (--transient-periods "
                         f"{o.Pt} + --periods {o.P}) x {o.N} samples = {total:.3g} samples "
                         f"is more than {MAX_TOTAL_SAMPLES:.0e}; lower --realizations or "
                         "--periods")
    rng_lines, rng_phases = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(o.seed).spawn(2))
    excited, detection = select_lines(o.k_min, o.k_max, lines, o.group_size, rng_lines)
    f_lines = excited * (o.fs / o.N)
    amp_rec = [_line_amplitudes(spec_l[i], f_lines, opts[i].rms) for i in range(nu)]
    amps = np.stack([a for a, _ in amp_rec])
    phi = _orthogonal_phases(phases, excited, amps, o.R, o.N, rng_phases)
    extra: dict = {}
    if phases == "schroeder":
        extra["warnings"] = [_SCHROEDER_NOTE]
        warnings.warn(_SCHROEDER_NOTE, CubliWarning, stacklevel=2)
    d = OrthogonalDesign(o.fs, o.N, o.P, o.Pt, excited, amps, phi, detection, o.seed)
    r = d.r()  # (R, E, nu, N)
    peaks = _check_orthogonal_peaks(r, [(op.rms, op.max_current) for op in opts], phases)
    extra.update(o.record(r[:, :, 0], peaks[:, :, 0]))
    extra.update({"inputs": nu, "rms": [op.rms for op in opts],
                  "max_current": [op.max_current for op in opts],
                  "crest_factors": crest_factor(r).tolist(), "peaks": peaks.tolist(),
                  "amplitude_source": [rec["amplitude_source"] for _, rec in amp_rec]})
    sha = [rec.get("amplitude_sha256", "") for _, rec in amp_rec]
    if any(sha):
        extra["amplitude_sha256"] = sha
    return OrthogonalDesign(o.fs, o.N, o.P, o.Pt, excited, amps, phi, detection, o.seed,
                            extra)


def _check_orthogonal_peaks(r: np.ndarray, levels: list[tuple[float, float]],
                            phases: str) -> np.ndarray:
    """Peaks (R, experiments, inputs) [A] of ``r`` (R, E, nu, N); raise naming the worst
    input, realization and experiment if one exceeds its ``max_current``."""
    peaks = np.max(np.abs(r), axis=-1)
    for i, (rms, max_current) in enumerate(levels):
        pk = peaks[:, :, i]
        if pk.max() <= max_current:
            continue
        ri, e = np.unravel_index(int(np.argmax(pk)), pk.shape)
        hint = ""
        try:
            _check_peaks(r[:, :, i].reshape(-1, r.shape[-1]), rms, max_current, phases)
        except CubliError as exc:
            hint = "; " + str(exc).split("; ", 1)[-1]
        raise CubliError(f"the design's peak {pk.max():.4g} A (input {i + 1}, realization "
                         f"{ri}, experiment {e}) exceeds --max-current {max_current:g} A"
                         f"{hint}")
    return peaks


@dataclass(frozen=True)
class OrthogonalSummary:
    """What ``cubli-sysid design --inputs N`` prints.

    Attributes
    ----------
    design : OrthogonalDesign
    n_lines, n_detection : int
    f_low, f_high, df : float
        First and last line and spacing [Hz].
    rms, peak, crest : ndarray (R, experiments, inputs)
        Of one period of each input in each experiment [A, A, -].
    condition : float
        Largest condition number of the input-spectra matrix over lines and realizations.
    """

    design: OrthogonalDesign
    n_lines: int
    n_detection: int
    f_low: float
    f_high: float
    df: float
    rms: np.ndarray
    peak: np.ndarray
    crest: np.ndarray
    condition: float


def summarize_orthogonal(design: OrthogonalDesign) -> OrthogonalSummary:
    """Summary of an orthogonal design (per realization, experiment and input)."""
    r = design.r()
    f = design.f
    cond = np.linalg.cond(design.reference_spectra())
    return OrthogonalSummary(
        design=design, n_lines=int(design.lines.size),
        n_detection=int(design.detection_lines.size), f_low=float(f[0]), f_high=float(f[-1]),
        df=design.fs / design.samples_per_period, rms=np.sqrt(np.mean(r**2, axis=-1)),
        peak=np.max(np.abs(r), axis=-1), crest=crest_factor(r),
        condition=float(np.max(cond)) if math.isfinite(float(np.max(cond))) else math.inf)
