"""Nonparametric FRF with noise and total (co)variances (paper eqs. 26-30).

This module holds the :class:`FRFData` container; the estimator fills it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FRFData:
    """An estimated FRF ``u -> outputs`` with its uncertainty (brief section 4, ``/frf``).

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    realizations : int
        R used.
    periods : int
        P used per realization.
    outputs : tuple of str
        Output names, in row order.
    lines : ndarray of int, shape (F,)
        DFT bins.
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (ny, F), complex
        FRF ``Y_R / U_R``.
    var_total, var_noise : ndarray, shape (ny, F)
        Total (noise + stochastic nonlinear distortion) and noise variance of G.
    cov_total, cov_noise : ndarray, shape (F, ny, ny), complex
        Full covariance matrices of the G column at each line.
    U_R : ndarray, shape (F,), complex
        Reference-aligned mean input spectrum.
    Y_R : ndarray, shape (ny, F), complex
        Reference-aligned mean output spectra.
    G_realizations : ndarray, shape (R, ny, F), complex, optional
        The FRF of each realization.
    input : str
        Name of the input signal.
    quality : dict
        Data-quality facts (realization starts, dropped samples, warnings...).
    """

    fs: float
    samples_per_period: int
    realizations: int
    periods: int
    outputs: tuple[str, ...]
    lines: np.ndarray
    f: np.ndarray
    G: np.ndarray
    var_total: np.ndarray
    var_noise: np.ndarray
    cov_total: np.ndarray
    cov_noise: np.ndarray
    U_R: np.ndarray
    Y_R: np.ndarray
    G_realizations: np.ndarray | None = None
    input: str = "u"
    quality: dict = field(default_factory=dict)

    @property
    def var_nonlinear(self) -> np.ndarray:
        """Stochastic nonlinear distortion variance ``var_total - var_noise`` (may be < 0)."""
        return self.var_total - self.var_noise

    @property
    def snr_db(self) -> np.ndarray:
        """Per-line SNR ``10 log10(|G|^2 / var_total)`` [dB], shape (ny, F)."""
        with np.errstate(divide="ignore"):
            return 10 * np.log10(np.abs(self.G) ** 2 / self.var_total)

    def output_index(self, name: str) -> int:
        """Row of output ``name`` (raises CubliError listing the outputs)."""
        from .errors import CubliError

        try:
            return self.outputs.index(name)
        except ValueError:
            raise CubliError(
                f"output {name!r} not in the FRF; it has {', '.join(self.outputs)}"
            ) from None
