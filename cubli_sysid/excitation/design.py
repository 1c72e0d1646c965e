"""Designing a random-phase multisine experiment, as ``cubli-sysid design`` does."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.lines import (
    _TOL,
    LINE_TYPES,
    MAX_REALIZATIONS,
    MAX_TOTAL_SAMPLES,
    _int_option,
    _real_option,
    band_bins,
    select_lines,
)
from cubli_sysid.excitation.multisine import Design, crest_factor, multisine
from cubli_sysid.excitation.phases import (
    MINIMIZED_CREST,
    PHASE_TYPES,
    minimize_crest_factor,
    schroeder_phases,
)

#: Current limit [A] a design's peak is checked against when ``max_current`` is not given
#: (the nominal ``i_max`` of the edge parameters).
DEFAULT_MAX_CURRENT = 5.0


@dataclass(frozen=True)
class AmplitudeSpectrum:
    """A user amplitude spectrum, interpolated onto a design's lines.

    Attributes
    ----------
    f : ndarray, shape (M,)
        Increasing frequencies [Hz].
    amplitude : ndarray, shape (M,)
        Relative amplitudes (>= 0); the design scales them to its rms.
    source : str, optional
        Where it came from (a file name, used in messages and recorded by its base name in
        the design); None for arrays.
    sha256 : str, optional
        SHA-256 of the source file, recorded in the design.
    """

    f: np.ndarray
    amplitude: np.ndarray
    source: str | None = None
    sha256: str | None = None


#: Odd lines per group of ``--lines random-odd`` when ``--group-size`` is not given.
DEFAULT_GROUP_SIZE = 3


def interpolate_amplitudes(
    f_src: np.ndarray, a_src: np.ndarray, f_lines: np.ndarray, source: str = "--amplitudes"
) -> np.ndarray:
    """Linear interpolation of an amplitude spectrum onto the design's lines.

    Parameters
    ----------
    f_src, a_src : ndarray, shape (M,)
        The given spectrum: increasing frequencies [Hz] and amplitudes (>= 0).
    f_lines : ndarray, shape (F,)
        Line frequencies [Hz]; they must lie within ``[f_src[0], f_src[-1]]`` (no
        extrapolation).
    source : str
        Name used in error messages (the file).

    Returns
    -------
    ndarray, shape (F,)

    Raises
    ------
    CubliError
        If the lines are not covered or an interpolated amplitude is zero.
    """
    f_src = np.asarray(f_src, dtype=float)
    a_src = np.asarray(a_src, dtype=float)
    f_lines = np.asarray(f_lines, dtype=float)
    if f_src.ndim != 1 or f_src.shape != a_src.shape or f_src.size < 2:
        raise CubliError(f"{source}: needs matching 1-D f and amplitude arrays (>= 2 points)")
    if np.any(np.diff(f_src) <= 0) or np.any(a_src < 0) or not np.all(np.isfinite(a_src)):
        raise CubliError(f"{source}: f must increase and amplitudes must be finite and >= 0")
    tol = _TOL * max(1.0, float(np.max(np.abs(f_src))))
    if f_lines.min() < f_src[0] - tol or f_lines.max() > f_src[-1] + tol:
        raise CubliError(
            f"{source}: covers {f_src[0]:g} to {f_src[-1]:g} Hz, but the design's lines span "
            f"{f_lines.min():g} to {f_lines.max():g} Hz (no extrapolation)"
        )
    a = np.interp(f_lines, f_src, a_src)
    zero = np.flatnonzero(a <= 0)
    if zero.size:
        raise CubliError(
            f"{source}: amplitude is zero at {f_lines[zero[0]]:g} Hz (and {zero.size - 1} more "
            "lines); every designed line needs a positive amplitude"
        )
    return a


@dataclass(frozen=True)
class _DesignOptions:
    """The options of :func:`design_multisine` once checked (N: samples a period, R, P, Pt).

    ``f_band`` is ``(f_min, f_max, df)`` [Hz] as given; ``k_min``, ``k_max`` the DFT bins
    of the band.
    """

    fs: float
    N: int
    k_min: int
    k_max: int
    R: int
    P: int
    Pt: int
    seed: int
    rms: float
    lines: str
    group_size: int
    phases: str
    f_band: tuple[float, float, float]
    max_current: float

    def record(self, r: np.ndarray, peaks: np.ndarray) -> dict:
        """The design's record of the options and of its signal ``r`` (crest factors, peaks)."""
        f_min, f_max, df = self.f_band
        extra = {
            "line_type": self.lines,
            "phase_type": self.phases,
            "f_min": f_min,
            "f_max": f_max,
            "df": df,
            "rms": self.rms,
            "max_current": self.max_current,
            "crest_factors": crest_factor(r),
            "peaks": peaks,
        }
        if self.lines == "random-odd":
            extra["group_size"] = self.group_size
        return extra


def _check_options(
    fs: float, f_min: float, f_max: float, df: float, realizations: int, periods: int,
    transient_periods: int, rms: float, seed: int, lines: str, group_size: int | None,
    phases: str, max_current: float | None,
) -> _DesignOptions:
    """Validate the options of :func:`design_multisine`; errors name the command-line option."""
    N, k_min, k_max = band_bins(fs, f_min, f_max, df)
    fs = float(fs)
    R = _int_option("--realizations", realizations, 2)
    P = _int_option("--periods", periods, 2)
    Pt = _int_option("--transient-periods", transient_periods, 0)
    if R > MAX_REALIZATIONS:
        raise CubliError(f"--realizations {R} is more than {MAX_REALIZATIONS}, the most a "
                         "design file holds")
    total = R * (Pt + P) * N
    if total > MAX_TOTAL_SAMPLES:
        raise CubliError(
            f"--realizations {R} x (--transient-periods {Pt} + --periods {P}) x {N} samples a "
            f"period = {total:.3g} samples ({total / fs / 3600:.3g} h at {fs:g} Hz) is more "
            f"than {MAX_TOTAL_SAMPLES:.0e}; lower --realizations or --periods")
    seed = _int_option("--seed", seed, 0)
    rms = _real_option("--rms", rms)
    if rms <= 0:
        raise CubliError(f"--rms must be > 0 A, got {rms:g}")
    if lines not in LINE_TYPES:
        raise CubliError(f"--lines must be one of {', '.join(LINE_TYPES)}, got {lines!r}")
    if phases not in PHASE_TYPES:
        raise CubliError(f"--phases must be one of {', '.join(PHASE_TYPES)}, got {phases!r}")
    if lines == "random-odd":
        group_size = _int_option("--group-size",
                                 DEFAULT_GROUP_SIZE if group_size is None else group_size, 2)
    elif group_size is not None:
        raise CubliError(f"--group-size only applies to --lines random-odd (got --lines "
                         f"{lines})")
    else:
        group_size = DEFAULT_GROUP_SIZE  # unused by the other line sets
    if max_current is None:
        max_current = DEFAULT_MAX_CURRENT
    max_current = _real_option("--max-current", max_current)
    if max_current <= 0:
        raise CubliError(f"--max-current must be > 0 A, got {max_current:g}")
    return _DesignOptions(fs, N, k_min, k_max, R, P, Pt, seed, rms, lines, group_size, phases,
                          (float(f_min), float(f_max), float(df)), max_current)


def _line_amplitudes(
    amplitude_spectrum: AmplitudeSpectrum | tuple[np.ndarray, np.ndarray] | None,
    f_lines: np.ndarray, rms: float,
) -> tuple[np.ndarray, dict]:
    """Amplitudes [A] of the lines for a signal of ``rms`` [A], and the record of their source."""
    extra: dict = {}
    if amplitude_spectrum is None:
        shape = np.ones(f_lines.size)
        extra["amplitude_source"] = "flat"
    elif isinstance(amplitude_spectrum, AmplitudeSpectrum):
        spec = amplitude_spectrum
        name = spec.source if spec.source is not None else "amplitude_spectrum"
        shape = interpolate_amplitudes(spec.f, spec.amplitude, f_lines, name)
        extra["amplitude_source"] = Path(spec.source).name if spec.source else "array"
        if spec.sha256 is not None:
            extra["amplitude_sha256"] = spec.sha256
    else:
        try:
            f_src, a_src = (np.asarray(v, dtype=float) for v in amplitude_spectrum)
        except (TypeError, ValueError):
            raise CubliError("amplitude_spectrum must be an AmplitudeSpectrum or (f, amplitude) "
                             "arrays") \
                from None
        shape = interpolate_amplitudes(f_src, a_src, f_lines, "amplitude_spectrum")
        extra["amplitude_source"] = "array"
    return shape * (rms / math.sqrt(0.5 * float(np.sum(shape**2)))), extra


#: Warning (and design-file record) of ``--phases schroeder`` with several realizations.
_SCHROEDER_NOTE = ("--phases schroeder is deterministic: all realizations are the same signal, "
                   "so the total variance cannot reveal nonlinear distortions")


def _design_phases(
    phases: str, excited: np.ndarray, amplitudes: np.ndarray, R: int, N: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Phases [rad] of the R realizations, shape (R, F), for ``--phases``."""
    if phases == "schroeder":
        return np.tile(schroeder_phases(amplitudes), (R, 1))
    phi = rng.uniform(0.0, 2.0 * np.pi, size=(R, excited.size))
    if phases == "minimized":
        phi = minimize_crest_factor(excited, amplitudes, phi, N)
    return phi


def _check_peaks(r: np.ndarray, rms: float, max_current: float, phases: str) -> np.ndarray:
    """Peak ``max |r|`` [A] of each realization; raise if one exceeds ``max_current``."""
    peaks = np.max(np.abs(r), axis=-1)
    worst = int(np.argmax(peaks))
    if peaks[worst] > max_current:
        # minimized phases reach a crest factor of about 1.4 (never below 1): suggest them
        # only where they can help, and say which rms would fit otherwise
        rms_fit = max_current / float(np.max(peaks / rms))  # the crest does not scale
        step = 10.0 ** (math.floor(math.log10(rms_fit)) - 2)
        rms_fit = math.floor(rms_fit / step) * step  # 3 digits, rounded down so it fits
        hint = (f"lower --rms to at most {rms_fit:.3g} A"
                + (" or use --phases minimized" if phases != "minimized"
                   and rms * MINIMIZED_CREST <= max_current else ""))
        raise CubliError(
            f"the design's peak {peaks[worst]:.4g} A (realization {worst}) exceeds "
            f"--max-current {max_current:g} A; {hint}"
        )
    return peaks


def design_multisine(
    fs: float = 50.0,
    f_min: float = 0.1,
    f_max: float = 5.0,
    df: float = 0.1,
    realizations: int = 4,
    periods: int = 7,
    transient_periods: int = 1,
    rms: float = 0.15,
    seed: int = 0,
    lines: str = "full",
    group_size: int | None = None,
    phases: str = "random",
    amplitude_spectrum: AmplitudeSpectrum | tuple[np.ndarray, np.ndarray] | None = None,
    max_current: float | None = None,
) -> Design:
    """Design a random-phase multisine experiment (paper eq. 25), as ``cubli-sysid design``.

    Parameters
    ----------
    fs : float
        Sample rate [Hz].
    f_min, f_max : float
        Band [Hz]: every grid line ``k df`` in ``[f_min, f_max]``; ``df <= f_min`` and
        ``f_max < fs / 2``.
    df : float
        Frequency resolution [Hz]; ``N = fs / df`` samples a period must be an integer.
    realizations : int
        R >= 2 independent phase realizations.
    periods : int
        P >= 2 recorded periods per realization.
    transient_periods : int
        Periods played first and dropped, >= 0.
    rms : float
        Root mean square of the whole signal [A], > 0 (the same for every
        realization: with the lines below Nyquist, ``rms^2 = sum A_k^2 / 2`` exactly).
    seed : int
        Seed of every random choice (detection lines, phases); same seed, same design.
    lines : {"full", "odd", "random-odd"}
        Line set, see :func:`select_lines`.
    group_size : int, optional
        Odd lines per group for ``random-odd`` (default :data:`DEFAULT_GROUP_SIZE`);
        refused with the other line sets, which it does not apply to.
    phases : {"random", "schroeder", "minimized"}
        ``random``: independent uniform phases in ``[0, 2 pi)``; ``schroeder``: the
        closed form of :func:`schroeder_phases` (deterministic, so every realization is
        the same signal; a warning says so when R > 1); ``minimized``: random phases
        followed by :func:`minimize_crest_factor`.
    amplitude_spectrum : AmplitudeSpectrum or (f, amplitude) arrays, optional
        Shape of the amplitude spectrum (a CSV file is read by
        :func:`cubli_sysid.io.amplitudes.read_amplitude_spectrum`), linearly interpolated
        onto the lines; its level is set by ``rms``. Default flat.
    max_current : float, optional
        Largest allowed peak of r [A]; default :data:`DEFAULT_MAX_CURRENT`, the nominal
        current limit ``i_max``.

    Returns
    -------
    Design
        With ``detection_lines`` and ``extra`` recording the options and the crest
        factors.

    Raises
    ------
    CubliError
        For a bad argument (the message names the command-line option) or a design
        whose peak exceeds ``max_current``.
    """
    o = _check_options(fs, f_min, f_max, df, realizations, periods, transient_periods, rms,
                       seed, lines, group_size, phases, max_current)
    rng_lines, rng_phases = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(o.seed).spawn(2))
    excited, detection = select_lines(o.k_min, o.k_max, lines, o.group_size, rng_lines)
    f_lines = excited * (o.fs / o.N)

    amplitudes, extra = _line_amplitudes(amplitude_spectrum, f_lines, o.rms)
    phi = _design_phases(phases, excited, amplitudes, o.R, o.N, rng_phases)
    if phases == "schroeder":
        extra.setdefault("warnings", []).append(_SCHROEDER_NOTE)  # in the design file too
        warnings.warn(_SCHROEDER_NOTE, CubliWarning, stacklevel=2)

    r = multisine(excited, amplitudes, phi, o.N)
    peaks = _check_peaks(r, o.rms, o.max_current, phases)
    extra.update(o.record(r, peaks))
    return Design(
        fs=o.fs, samples_per_period=o.N, periods=o.P, transient_periods=o.Pt, lines=excited,
        amplitudes=amplitudes, phases=phi, detection_lines=detection, seed=o.seed, extra=extra,
    )


# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class DesignSummary:
    """The numbers ``cubli-sysid design`` prints about a design.

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    period_duration : float
        One period [s].
    n_lines : int
        Excited lines F.
    f_low, f_high : float
        Lowest and highest excited line [Hz].
    df : float
        Grid spacing ``fs / N`` [Hz].
    n_detection : int
        Unexcited (detection) lines inside the band.
    line_type, phase_type : str
        As designed (``"?"`` when the design does not record them).
    realizations, periods, transient_periods : int
        R, P and the transient periods.
    rms, peak, crest : ndarray, shape (R,)
        Per realization: rms [A], peak ``max |r|`` [A], crest factor.
    duration : float
        Total play time of all realizations, transients included [s].
    """

    fs: float
    samples_per_period: int
    period_duration: float
    n_lines: int
    f_low: float
    f_high: float
    df: float
    n_detection: int
    line_type: str
    phase_type: str
    realizations: int
    periods: int
    transient_periods: int
    rms: np.ndarray
    peak: np.ndarray
    crest: np.ndarray
    duration: float


def summarize_design(design: Design) -> DesignSummary:
    """Summarise a design: band, N, period, per-realization rms / peak / crest factor.

    Parameters
    ----------
    design : Design

    Returns
    -------
    DesignSummary
    """
    r = design.r()
    f = design.f
    return DesignSummary(
        fs=design.fs,
        samples_per_period=design.samples_per_period,
        period_duration=design.period_duration,
        n_lines=int(design.lines.size),
        f_low=float(f[0]),
        f_high=float(f[-1]),
        df=design.fs / design.samples_per_period,
        n_detection=int(design.detection_lines.size),
        line_type=str(design.extra.get("line_type", "?")),
        phase_type=str(design.extra.get("phase_type", "?")),
        realizations=design.realizations,
        periods=design.periods,
        transient_periods=design.transient_periods,
        rms=np.sqrt(np.mean(r**2, axis=-1)),
        peak=np.max(np.abs(r), axis=-1),
        crest=crest_factor(r),
        duration=design.duration,
    )
