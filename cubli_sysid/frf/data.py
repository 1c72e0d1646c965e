"""FRF data containers: :class:`FRFData` and :class:`DetectionData`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.errors import CubliError

#: Default outputs of an edge experiment.
OUTPUTS_DEFAULT = ("theta_h", "omega_h", "omega_w")


@dataclass(frozen=True)
class DetectionData:
    """Levels at the unexcited detection lines (random-odd / odd multisine analysis).

    Attributes
    ----------
    lines : ndarray of int, shape (D,)
        Detection DFT bins (unexcited bins inside the band).
    f : ndarray, shape (D,)
        Their frequencies [Hz].
    signals : tuple of str
        Row names: the input first, then the outputs.
    power : ndarray, shape (nz, D)
        ``mean_r |X^[r](k)|^2`` with ``X^[r] = mean_p X^[r,p]`` (period-mean spectrum,
        amplitude scaling of :func:`period_spectra`) [signal unit^2].
    noise : ndarray, shape (nz, D)
        Noise variance of that period mean, ``mean_r sum_p |X^[r,p] - X^[r]|^2 /
        (P (P-1))`` [signal unit^2]. With noise only, ``E power = E noise``.
    """

    lines: np.ndarray
    f: np.ndarray
    signals: tuple[str, ...]
    power: np.ndarray
    noise: np.ndarray

    @property
    def odd(self) -> np.ndarray:
        """Mask of odd detection bins (odd left-out lines: odd nonlinearities), shape (D,)."""
        return np.asarray(self.lines) % 2 == 1

    @property
    def even(self) -> np.ndarray:
        """Mask of even detection bins (even nonlinearities), shape (D,)."""
        return ~self.odd

    @property
    def ratio_db(self) -> np.ndarray:
        """``10 log10(power / noise)`` [dB], shape (nz, D); about 0 dB without distortion."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return 10 * np.log10(self.power / self.noise)

    def signal_index(self, name: str) -> int:
        """Row of signal ``name`` (raises CubliError listing the signals)."""
        try:
            return self.signals.index(name)
        except ValueError:
            raise CubliError(f"signal {name!r} not in the detection data; it has "
                             f"{', '.join(self.signals)}") from None

    def summary(self) -> dict:
        """Per signal: median ratio [dB] at odd and even detection lines and line counts.

        Returns
        -------
        dict
            ``{name: {"odd_db": float|None, "even_db": float|None, "odd_lines": int,
            "even_lines": int}}`` (None when there is no line of that kind).
        """
        r = self.ratio_db
        odd, even = self.odd, self.even
        res = {}
        for i, name in enumerate(self.signals):
            res[name] = {
                "odd_db": float(np.nanmedian(r[i, odd])) if odd.any() else None,
                "even_db": float(np.nanmedian(r[i, even])) if even.any() else None,
                "odd_lines": int(odd.sum()), "even_lines": int(even.sum()),
            }
        return res


@dataclass(frozen=True)
class FRFData:
    """An estimated FRF ``u -> outputs`` with its uncertainty (``/frf``, docs/frf-file.md).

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
    detection : DetectionData, optional
        Power and noise at the design's unexcited detection lines (only when the design
        has detection lines); see :func:`detection_from_spectra`.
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
    detection: DetectionData | None = None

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
        try:
            return self.outputs.index(name)
        except ValueError:
            raise CubliError(
                f"output {name!r} not in the FRF; it has {', '.join(self.outputs)}"
            ) from None
