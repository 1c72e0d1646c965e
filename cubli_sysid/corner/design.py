"""The 3-input orthogonal multisine design of a corner experiment."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design, multisine

# --------------------------------------------------------------------------- design


@dataclass(frozen=True, eq=False)
class CornerDesign:
    """Three-input orthogonal random-phase multisine (see the module docstring).

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    periods, transient_periods : int
        Recorded and transient periods per experiment.
    lines : ndarray of int (F,)
        Excited DFT bins (``f_k = k fs / N``).
    amplitudes : ndarray (F,)
        Sine amplitude of each line on each wheel [A].
    phases : ndarray (R, 3, F)
        Random phase of line k on wheel i in realization r [rad].
    seed : int or None
    """

    fs: float
    samples_per_period: int
    periods: int
    transient_periods: int
    lines: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    seed: int | None = None
    experiments: int = field(default=3, init=False)

    def __post_init__(self) -> None:
        ph = np.asarray(self.phases, dtype=float)
        if ph.ndim != 3 or ph.shape[1] != 3:
            raise CubliError(f"corner design: phases must have shape (R, 3, F), got {ph.shape}")
        # reuse the single-input design's validation of everything else
        Design(self.fs, self.samples_per_period, self.periods, self.transient_periods,
               self.lines, self.amplitudes, ph[:, 0, :])
        object.__setattr__(self, "fs", float(self.fs))
        for k in ("samples_per_period", "periods", "transient_periods"):
            object.__setattr__(self, k, int(getattr(self, k)))
        object.__setattr__(self, "lines", np.asarray(self.lines, dtype=np.int64))
        object.__setattr__(self, "amplitudes", np.asarray(self.amplitudes, dtype=float))
        object.__setattr__(self, "phases", ph)

    @classmethod
    def from_design(cls, design: Design, seed: int | None = None) -> CornerDesign:
        """Corner design with the lines, amplitudes and timing of a single-input design.

        Wheel 1 keeps the design's phases; wheels 2 and 3 get independent uniform random
        phases from ``numpy.random.default_rng(seed)`` (default: the design's seed).
        """
        seed = design.seed if seed is None else seed
        rng = np.random.default_rng(seed)
        R, F = design.phases.shape
        ph = rng.uniform(0.0, 2 * np.pi, size=(R, 3, F))
        ph[:, 0, :] = design.phases
        return cls(design.fs, design.samples_per_period, design.periods,
                   design.transient_periods, design.lines, design.amplitudes, ph, seed)

    @property
    def realizations(self) -> int:
        """R, the number of random-phase realizations (each played in 3 experiments)."""
        return int(self.phases.shape[0])

    @property
    def f(self) -> np.ndarray:
        """Excited frequencies [Hz]."""
        return self.lines * (self.fs / self.samples_per_period)

    @property
    def samples_per_experiment(self) -> int:
        """Samples of one experiment, transient periods included."""
        return self.samples_per_period * (self.periods + self.transient_periods)

    def experiment_phases(self) -> np.ndarray:
        """Phases (R, 3 experiments, 3 wheels, F): ``phi_ri + 2 pi i e / 3``."""
        e = np.arange(3)[:, None]
        i = np.arange(3)[None, :]
        shift = 2 * np.pi * (e * i) / 3  # (e, i)
        return self.phases[:, None, :, :] + shift[None, :, :, None]

    def r(self) -> np.ndarray:
        """One period of every realization, experiment and wheel, (R, 3, 3, N) [A]."""
        return multisine(self.lines, self.amplitudes, self.experiment_phases(),
                         self.samples_per_period)

    def r_full(self, realization: int, experiment: int) -> np.ndarray:
        """Whole signal (3, samples_per_experiment) of one experiment [A]."""
        per = self.r()[realization, experiment]
        return np.tile(per, (1, self.periods + self.transient_periods))
