"""Random-phase multisine excitations (paper eq. 25, lines at ``k fs / N``).

One period of realization ``r`` is::

    r[t] = sum_k amplitudes_k sin(2 pi lines_k t / N + phases_rk),   t = 0 .. N-1

so line ``k`` sits at ``f_k = k fs / N`` (the paper's ``k fs`` is a typo for ``k f0``,
``f0 = fs / N``). A design holds R realizations, each played for
``transient_periods + periods`` periods.

:func:`design_multisine` builds a :class:`Design` from the options of
``cubli-sysid design``: the line set (full, odd, random-odd with detection lines), the
amplitude spectrum (flat or from a CSV, scaled to an rms), and the phases (random,
Schroeder, or random followed by crest-factor minimisation). :func:`summarize_design`
gives the numbers the command prints.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CubliError, CubliWarning
from .io.files import sha256_file


@dataclass(frozen=True)
class Design:
    """A multisine experiment design (the ``/design`` group, ``docs/design.md``).

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N, samples in one period.
    periods : int
        P, steady-state periods recorded per realization.
    transient_periods : int
        Periods played before the P recorded ones (dropped by the estimator).
    lines : ndarray of int, shape (F,)
        Excited DFT bins k (``f_k = k fs / N``), increasing.
    amplitudes : ndarray, shape (F,)
        Sine amplitude of each line [A].
    phases : ndarray, shape (R, F)
        Phase of each line in each realization [rad].
    detection_lines : ndarray of int
        Bins deliberately left unexcited to detect nonlinear distortions (may be empty).
    seed : int or None
        Seed that generated the phases (for the record).
    extra : dict
        Further attributes written to / read from the file (tool version, options).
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
        lines = np.asarray(self.lines, dtype=np.int64).reshape(-1)
        amps = np.asarray(self.amplitudes, dtype=float).reshape(-1)
        phases = np.asarray(self.phases, dtype=float)
        if phases.ndim == 1:
            phases = phases[None, :]
        det = np.asarray(self.detection_lines, dtype=np.int64).reshape(-1)
        object.__setattr__(self, "lines", lines)
        object.__setattr__(self, "amplitudes", amps)
        object.__setattr__(self, "phases", phases)
        object.__setattr__(self, "detection_lines", det)
        N = int(self.samples_per_period)
        object.__setattr__(self, "samples_per_period", N)
        object.__setattr__(self, "periods", int(self.periods))
        object.__setattr__(self, "transient_periods", int(self.transient_periods))
        object.__setattr__(self, "fs", float(self.fs))
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise CubliError(f"design: fs must be > 0 Hz, got {self.fs}")
        if N < 4:
            raise CubliError(f"design: samples_per_period must be >= 4, got {N}")
        if self.periods < 1 or self.transient_periods < 0:
            raise CubliError("design: periods must be >= 1 and transient_periods >= 0")
        if lines.size == 0:
            raise CubliError("design: no excited lines")
        if amps.shape != lines.shape:
            raise CubliError(
                f"design: amplitudes has {amps.size} entries for {lines.size} lines"
            )
        if phases.shape[1] != lines.size:
            raise CubliError(
                f"design: phases has shape {phases.shape}, expected (R, {lines.size})"
            )
        if np.any(np.diff(lines) <= 0) or lines[0] < 1 or lines[-1] >= N / 2:
            raise CubliError(
                "design: lines must be increasing DFT bins between 1 and N/2 (exclusive)"
            )
        if not np.all(np.isfinite(amps)) or np.any(amps <= 0):
            raise CubliError("design: amplitudes must be finite and > 0")
        if not np.all(np.isfinite(phases)):
            raise CubliError("design: phases must be finite")

    @property
    def realizations(self) -> int:
        """R, the number of realizations."""
        return int(self.phases.shape[0])

    @property
    def f(self) -> np.ndarray:
        """Frequencies of the excited lines [Hz]."""
        return self.lines * (self.fs / self.samples_per_period)

    @property
    def period_duration(self) -> float:
        """Length of one period [s]."""
        return self.samples_per_period / self.fs

    @property
    def samples_per_realization(self) -> int:
        """Samples played per realization, transient periods included."""
        return self.samples_per_period * (self.periods + self.transient_periods)

    @property
    def duration(self) -> float:
        """Total play time of all realizations back to back [s]."""
        return self.realizations * self.samples_per_realization / self.fs

    def r(self) -> np.ndarray:
        """One period of each realization, shape (R, N) [A] (see :func:`multisine`)."""
        return multisine(self.lines, self.amplitudes, self.phases, self.samples_per_period)

    def r_full(self, realization: int) -> np.ndarray:
        """The whole signal of one realization, transient periods included [A]."""
        per = self.r()[realization]
        return np.tile(per, self.periods + self.transient_periods)


def multisine(
    lines: np.ndarray, amplitudes: np.ndarray, phases: np.ndarray, N: int
) -> np.ndarray:
    """Evaluate ``r[t] = sum_k A_k sin(2 pi k t / N + phi_k)`` over one period.

    Parameters
    ----------
    lines : ndarray of int, shape (F,)
        DFT bins k.
    amplitudes : ndarray, shape (F,)
        Sine amplitudes.
    phases : ndarray, shape (F,) or (R, F)
        Phases [rad].
    N : int
        Samples per period.

    Returns
    -------
    ndarray, shape (N,) or (R, N)

    Notes
    -----
    Computed exactly with an inverse real FFT: bin k of ``rfft(r)`` is
    ``N/2 A_k exp(j (phi_k - pi/2))``.
    """
    lines = np.asarray(lines, dtype=np.int64)
    phases = np.asarray(phases, dtype=float)
    spec = np.zeros(phases.shape[:-1] + (N // 2 + 1,), dtype=complex)
    spec[..., lines] = 0.5 * N * np.asarray(amplitudes) * np.exp(1j * (phases - np.pi / 2))
    return np.fft.irfft(spec, n=N, axis=-1)


def crest_factor(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Peak over rms, ``max|x| / rms(x)`` along ``axis``."""
    x = np.asarray(x, dtype=float)
    return np.max(np.abs(x), axis=axis) / np.sqrt(np.mean(x**2, axis=axis))


# --------------------------------------------------------------------------- design options

#: Line sets of :func:`design_multisine` (``--lines``).
LINE_TYPES = ("full", "odd", "random-odd")
#: Phase choices of :func:`design_multisine` (``--phases``).
PHASE_TYPES = ("random", "schroeder", "minimized")
#: Largest period length :func:`design_multisine` accepts [samples].
MAX_SAMPLES_PER_PERIOD = 2**22
#: Most phase realizations :func:`design_multisine` accepts (the design file keeps one
#: crest factor and one peak per realization as HDF5 attributes, which hold at most 64 KiB).
MAX_REALIZATIONS = 1000
#: Most samples of a whole experiment, ``R (P_transient + P) N``, :func:`design_multisine`
#: accepts (10^8 samples: 23 days at 50 Hz).
MAX_TOTAL_SAMPLES = 10**8
#: Odd lines per group of ``--lines random-odd`` when ``--group-size`` is not given.
DEFAULT_GROUP_SIZE = 3
_TOL = 1e-9


def _real_option(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise CubliError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise CubliError(f"{name} must be finite, got {v}")
    return v


def _int_option(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise CubliError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if v < minimum:
        raise CubliError(f"{name} must be at least {minimum}, got {v}")
    return v


def band_bins(fs: float, f_min: float, f_max: float, df: float) -> tuple[int, int, int]:
    """Validate the frequency grid and return ``(N, k_min, k_max)``.

    Parameters
    ----------
    fs : float
        Sample rate [Hz].
    f_min, f_max : float
        Band edges [Hz]; the band holds every grid line ``k df`` with
        ``f_min <= k df <= f_max``.
    df : float
        Line spacing [Hz]; ``N = fs / df`` must be an integer.

    Returns
    -------
    N : int
        Samples per period.
    k_min, k_max : int
        First and last DFT bin of the band.

    Raises
    ------
    CubliError
        Naming the offending option (``--fs``, ``--df``, ``--f-min``, ``--f-max``).
    """
    fs = _real_option("--fs", fs)
    df = _real_option("--df", df)
    f_min = _real_option("--f-min", f_min)
    f_max = _real_option("--f-max", f_max)
    if fs <= 0:
        raise CubliError(f"--fs must be > 0 Hz, got {fs:g}")
    if df <= 0:
        raise CubliError(f"--df must be > 0 Hz, got {df:g}")
    n_real = fs / df
    N = int(round(n_real))
    if N < 1 or abs(n_real - N) > _TOL * max(1.0, n_real):
        raise CubliError(
            f"--df {df:g} Hz does not divide --fs {fs:g} Hz: fs/df = {n_real:.6g} samples a "
            "period is not an integer"
        )
    if N > MAX_SAMPLES_PER_PERIOD:
        raise CubliError(
            f"--df {df:g} Hz gives N = {N} samples a period, more than {MAX_SAMPLES_PER_PERIOD}"
        )
    if f_min < df * (1 - _TOL):
        raise CubliError(
            f"--f-min must be at least --df = {df:g} Hz (the lowest line of the grid), "
            f"got {f_min:g} Hz"
        )
    if f_max >= fs / 2 * (1 - _TOL):
        raise CubliError(f"--f-max must be below fs/2 = {fs / 2:g} Hz, got {f_max:g} Hz")
    if f_max < f_min:
        raise CubliError(f"--f-max ({f_max:g} Hz) must not be below --f-min ({f_min:g} Hz)")
    k_min = int(math.ceil(f_min / df - _TOL))
    k_max = int(math.floor(f_max / df + _TOL))
    k_max = min(k_max, (N - 1) // 2)
    if k_max < k_min:
        raise CubliError(
            f"no line of the {df:g} Hz grid lies between --f-min {f_min:g} Hz and "
            f"--f-max {f_max:g} Hz"
        )
    return N, k_min, k_max


def select_lines(
    k_min: int,
    k_max: int,
    kind: str = "full",
    group_size: int = 3,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Excited and detection DFT bins of a band.

    Parameters
    ----------
    k_min, k_max : int
        First and last bin of the band (inclusive).
    kind : {"full", "odd", "random-odd"}
        ``full`` excites every bin; ``odd`` every odd bin; ``random-odd`` every odd bin
        except one, drawn at random, in each complete group of ``group_size``
        consecutive odd bins (a trailing incomplete group is fully excited).
    group_size : int
        Odd bins per group (``random-odd`` only), at least 2.
    rng : numpy.random.Generator
        Draws the left-out bins (``random-odd`` only).

    Returns
    -------
    excited : ndarray of int
        Excited bins, increasing.
    detection : ndarray of int
        The unexcited bins of the band (even bins, and for ``random-odd`` the left-out
        odd bins), increasing: at these bins the output shows only noise and
        nonlinear distortion. Empty for ``full``.
    """
    band = np.arange(k_min, k_max + 1, dtype=np.int64)
    if kind == "full":
        return band, np.zeros(0, dtype=np.int64)
    if kind not in ("odd", "random-odd"):
        raise CubliError(f"--lines must be one of {', '.join(LINE_TYPES)}, got {kind!r}")
    odd = band[band % 2 == 1]
    if odd.size == 0:
        raise CubliError(
            f"--lines {kind}: the band (bins {k_min} to {k_max}) holds no odd line"
        )
    keep = np.ones(odd.size, dtype=bool)
    if kind == "random-odd":
        group_size = _int_option("--group-size", group_size, 2)
        n_groups = odd.size // group_size
        if n_groups == 0:
            raise CubliError(
                f"--group-size {group_size} is larger than the {odd.size} odd lines of the band"
            )
        if rng is None:
            rng = np.random.default_rng(0)
        drop = np.arange(n_groups) * group_size + rng.integers(0, group_size, size=n_groups)
        keep[drop] = False
    excited = odd[keep]
    detection = np.setdiff1d(band, excited)
    return excited, detection


def schroeder_phases(amplitudes: np.ndarray) -> np.ndarray:
    """Schroeder's low-crest-factor phases for a given amplitude spectrum [rad].

    Schroeder (1970) gives, for a sum of cosines ``sum_k A_k cos(w_k t + phi_k)``,
    ``phi_k = -2 pi sum_{l<k} (k - l) p_l`` with ``p_l = A_l^2 / sum A^2`` the power
    fraction of line ``l`` (lines counted 1..F in increasing frequency); for a flat
    spectrum this is the closed form ``phi_k = -pi k (k - 1) / F``. The design uses
    sines (:func:`multisine`), so the returned phases are ``phi_k + pi / 2``, wrapped
    into ``[0, 2 pi)``: the same cosine signal (crest factor about 1.7 for 50 flat
    lines).

    Parameters
    ----------
    amplitudes : ndarray, shape (F,)

    Returns
    -------
    ndarray, shape (F,)
    """
    a = np.asarray(amplitudes, dtype=float).reshape(-1)
    p = a**2 / np.sum(a**2)
    # sum_{l<k} (k - l) p_l = sum_{m<k} C_m with C the cumulative power (C_m = sum_{l<=m} p_l)
    c = np.cumsum(p)
    s = np.concatenate(([0.0], np.cumsum(c[:-1])))
    return np.mod(-2.0 * np.pi * s + np.pi / 2, 2.0 * np.pi)


def _lp_objective(
    phi_flat: np.ndarray, lines: np.ndarray, amplitudes: np.ndarray, N: int, R: int, p: float
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Sum over realizations of ``log ||x_r||_p`` (mean-normalised) and its phase gradient."""
    phi = phi_flat.reshape(R, -1)
    x = multisine(lines, amplitudes, phi, N)
    m = np.max(np.abs(x), axis=-1, keepdims=True)
    a = np.abs(x) / m
    ap = a ** (p - 1.0)
    s = np.sum(ap * a, axis=-1, keepdims=True)
    value = np.sum(np.log(m[:, 0]) + np.log(s[:, 0] / N) / p)
    g = ap * np.sign(x) / (m * s)  # d value / d x_t
    G = np.fft.rfft(g, axis=-1)[:, lines]
    # d x_t / d phi_k = A_k cos(2 pi k t / N + phi_k)  ->  sum_t g_t (...) = A_k Re(e^{j phi} G*)
    grad = amplitudes * np.real(np.exp(1j * phi) * np.conj(G))
    return float(value), grad.reshape(-1), m[:, 0], x


def minimize_crest_factor(
    lines: np.ndarray,
    amplitudes: np.ndarray,
    phases: np.ndarray,
    N: int,
    clip_iterations: int = 30,
    clip_level: float = 0.9,
    p_schedule: tuple[float, ...] = (8.0, 32.0, 128.0),
    max_iterations: int = 60,
) -> np.ndarray:
    """Lower the crest factor of multisines by changing their phases only.

    The amplitude spectrum stays exactly as given (only phases are free). Two stages,
    each started from the best phases found so far:

    1. Clipping (time/frequency swapping): clip the signal at ``clip_level`` times its
       peak, take the phases of the clipped signal's DFT at the excited lines, rebuild
       the multisine with the original amplitudes; repeat.
    2. L-infinity by Lp continuation: minimise ``||x||_p`` over the phases by
       nonlinear conjugate gradients (analytic gradient by FFT) for increasing ``p``;
       ``||x||_p`` tends to the peak as ``p`` grows.

    The phases of the lowest peak met along the way are returned, so the result is
    never worse than the start. Deterministic: no random choices.

    Parameters
    ----------
    lines : ndarray of int, shape (F,)
    amplitudes : ndarray, shape (F,)
    phases : ndarray, shape (R, F) or (F,)
        Starting phases [rad] (e.g. random).
    N : int
        Samples per period.
    clip_iterations : int
        Iterations of stage 1 (0 skips it).
    clip_level : float
        Clipping level relative to the current peak, in (0, 1).
    p_schedule : tuple of float
        The exponents of stage 2 (empty skips it).
    max_iterations : int
        Conjugate-gradient iterations per exponent.

    Returns
    -------
    ndarray, same shape as ``phases``
        Phases in ``[0, 2 pi)`` [rad].
    """
    from scipy.optimize import minimize

    if not 0.0 < clip_level < 1.0:
        raise CubliError(f"clip_level must be between 0 and 1, got {clip_level}")
    lines = np.asarray(lines, dtype=np.int64)
    amplitudes = np.asarray(amplitudes, dtype=float)
    start = np.asarray(phases, dtype=float)
    phi = np.atleast_2d(start).copy()
    R = phi.shape[0]
    best = phi.copy()
    best_peak = np.max(np.abs(multisine(lines, amplitudes, phi, N)), axis=-1)

    def keep(cand: np.ndarray, peak: np.ndarray) -> None:
        better = peak < best_peak
        best[better] = cand[better]
        best_peak[better] = peak[better]

    x = multisine(lines, amplitudes, phi, N)
    for _ in range(int(clip_iterations)):
        peak = np.max(np.abs(x), axis=-1, keepdims=True)
        level = clip_level * peak
        X = np.fft.rfft(np.clip(x, -level, level), axis=-1)
        phi = np.angle(X[:, lines]) + np.pi / 2
        x = multisine(lines, amplitudes, phi, N)
        keep(phi, np.max(np.abs(x), axis=-1))

    for p in p_schedule:

        def fun(v: np.ndarray, p: float = float(p)) -> tuple[float, np.ndarray]:
            value, grad, peak, _ = _lp_objective(v, lines, amplitudes, N, R, p)
            keep(v.reshape(R, -1), peak)
            return value, grad

        res = minimize(fun, best.reshape(-1), jac=True, method="CG",
                       options={"maxiter": int(max_iterations)})
        phi = res.x.reshape(R, -1)
        keep(phi, np.max(np.abs(multisine(lines, amplitudes, phi, N)), axis=-1))
    out = np.mod(best, 2.0 * np.pi)
    return out.reshape(start.shape)


# --------------------------------------------------------------------------- amplitude spectra


def read_amplitude_csv(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a user amplitude spectrum: two comma-separated columns ``f`` [Hz], amplitude.

    A first line that is not numeric (a header such as ``f,amplitude``), blank lines and
    lines starting with ``#`` are skipped. Frequencies must increase strictly;
    amplitudes must be finite and >= 0. At least two rows.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    f : ndarray, shape (M,)
        Frequencies [Hz].
    amplitude : ndarray, shape (M,)
        Amplitudes (relative; :func:`design_multisine` scales them to the rms).

    Raises
    ------
    CubliError
        Naming the file and line of the problem.
    """
    from .io.files import check_input_file

    p = check_input_file(path, "--amplitudes")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise CubliError(f"{p}: not a text (UTF-8) CSV file") from None
    rows: list[tuple[float, float]] = []
    header_seen = False
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if not rows and not header_seen:
                header_seen = True
                continue
            raise CubliError(
                f"{p}:{no}: expected two numbers 'f,amplitude', got {line!r}"
            ) from None
        if len(vals) != 2:
            raise CubliError(f"{p}:{no}: expected 2 columns (f, amplitude), got {len(vals)}")
        f, a = vals
        if not (math.isfinite(f) and math.isfinite(a)):
            raise CubliError(f"{p}:{no}: values must be finite, got {line!r}")
        if a < 0:
            raise CubliError(f"{p}:{no}: amplitude must be >= 0, got {a:g}")
        if rows and f <= rows[-1][0]:
            raise CubliError(f"{p}:{no}: frequencies must increase, {f:g} Hz follows "
                             f"{rows[-1][0]:g} Hz")
        rows.append((f, a))
    if len(rows) < 2:
        raise CubliError(f"{p}: needs at least two rows 'f,amplitude', found {len(rows)}")
    arr = np.asarray(rows, dtype=float)
    return arr[:, 0], arr[:, 1]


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


# --------------------------------------------------------------------------- the design


#: Crest factor that ``--phases minimized`` reliably reaches on flat spectra (measured
#: 1.38-1.43 on the default design): the --max-current check suggests minimized phases
#: only when this crest would fit.
MINIMIZED_CREST = 1.45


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
    amplitude_spectrum: str | os.PathLike[str] | tuple[np.ndarray, np.ndarray] | None = None,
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
    amplitude_spectrum : path-like or (f, amplitude) arrays, optional
        Shape of the amplitude spectrum (a CSV file, see :func:`read_amplitude_csv`),
        linearly interpolated onto the lines; its level is set by ``rms``. Default flat.
    max_current : float, optional
        Largest allowed peak of r [A]; default the nominal current limit ``i_max``.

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
        from .models import NOMINAL

        max_current = NOMINAL.i_max
    max_current = _real_option("--max-current", max_current)
    if max_current <= 0:
        raise CubliError(f"--max-current must be > 0 A, got {max_current:g}")

    rng_lines, rng_phases = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(seed).spawn(2))
    excited, detection = select_lines(k_min, k_max, lines, group_size, rng_lines)
    f_lines = excited * (fs / N)

    extra: dict = {}
    if amplitude_spectrum is None:
        shape = np.ones(excited.size)
        extra["amplitude_source"] = "flat"
    elif isinstance(amplitude_spectrum, (str, os.PathLike)):
        f_src, a_src = read_amplitude_csv(amplitude_spectrum)
        shape = interpolate_amplitudes(f_src, a_src, f_lines, str(amplitude_spectrum))
        extra["amplitude_source"] = Path(amplitude_spectrum).name
        digest = sha256_file(amplitude_spectrum)
        extra["amplitude_sha256"] = digest
    else:
        try:
            f_src, a_src = (np.asarray(v, dtype=float) for v in amplitude_spectrum)
        except (TypeError, ValueError):
            raise CubliError("amplitude_spectrum must be a CSV path or (f, amplitude) arrays") \
                from None
        shape = interpolate_amplitudes(f_src, a_src, f_lines, "amplitude_spectrum")
        extra["amplitude_source"] = "array"
    amplitudes = shape * (rms / math.sqrt(0.5 * float(np.sum(shape**2))))

    F = excited.size
    if phases == "schroeder":
        phi = np.tile(schroeder_phases(amplitudes), (R, 1))
        text = ("--phases schroeder is deterministic: all realizations are the same signal, "
                "so the total variance cannot reveal nonlinear distortions")
        extra.setdefault("warnings", []).append(text)  # recorded in the design file too
        warnings.warn(text, CubliWarning, stacklevel=2)
    else:
        phi = rng_phases.uniform(0.0, 2.0 * np.pi, size=(R, F))
        if phases == "minimized":
            phi = minimize_crest_factor(excited, amplitudes, phi, N)

    r = multisine(excited, amplitudes, phi, N)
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
    extra.update({
        "line_type": lines,
        "phase_type": phases,
        "f_min": float(f_min),
        "f_max": float(f_max),
        "df": float(df),
        "rms": rms,
        "max_current": max_current,
        "crest_factors": crest_factor(r),
        "peaks": peaks,
    })
    if lines == "random-odd":
        extra["group_size"] = group_size
    return Design(
        fs=fs, samples_per_period=N, periods=P, transient_periods=Pt, lines=excited,
        amplitudes=amplitudes, phases=phi, detection_lines=detection, seed=seed, extra=extra,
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
