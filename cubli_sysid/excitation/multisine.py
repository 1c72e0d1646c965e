"""The multisine experiment design (:class:`Design`) and signal synthesis (paper eq. 25)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.errors import CubliError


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
