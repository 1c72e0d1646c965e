"""FRF data containers: :class:`FRFData` and :class:`DetectionData`."""

from __future__ import annotations

import dataclasses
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
    """An estimated FRF from ``nu`` inputs to ``ny`` outputs with its uncertainty.

    The file layout is ``/frf`` of docs/frf-file.md (schema version 2). An edge FRF is the
    case ``nu = 1``. Covariances are of ``vec(G)`` at each line, column-major: element
    ``(i, j)`` (output i, input j) is at index ``i + ny j``.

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
        Output names, in row order (ny).
    lines : ndarray of int, shape (F,)
        DFT bins.
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (ny, nu, F), complex
        FRF ``Y_R U_R^-1`` [output unit / input unit].
    var_total, var_noise : ndarray, shape (ny, nu, F)
        Total (noise + stochastic nonlinear distortion) and noise variance of each element.
    cov_total, cov_noise : ndarray, shape (F, ny nu, ny nu), complex
        Covariance of ``vec(G)`` at each line (column-major vec).
    U_R : ndarray, shape (nu, nu, F), complex
        Reference-aligned mean input spectra; column ``e`` is experiment ``e`` (one
        experiment per input in an orthogonal multisine design; the edge has one).
    Y_R : ndarray, shape (ny, nu, F), complex
        Reference-aligned mean output spectra, column ``e`` experiment ``e``.
    G_realizations : ndarray, shape (R, ny, nu, F), complex, optional
        The FRF of each realization.
    inputs : tuple of str
        Input names, in column order (nu).
    quality : dict
        Data-quality facts (realization starts, dropped samples, warnings...).
    detection : DetectionData, optional
        Power and noise at the design's unexcited detection lines (only when the design
        has detection lines); see :func:`detection_from_spectra`.
    spectra_cov_noise, spectra_cov_total : ndarray, shape (F, nu, nu + ny, nu + ny), optional
        Noise and total covariance of the mean spectra ``Z_e = [U_R[:, e]; Y_R[:, e]]`` of
        each experiment ``e`` (inputs first), as eqs. (27)-(29) estimate them; what a
        sample maximum-likelihood cost weights its equation error with. None when the
        file does not hold them (schema version 1).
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
    inputs: tuple[str, ...] = ("u",)
    quality: dict = field(default_factory=dict)
    detection: DetectionData | None = None
    spectra_cov_noise: np.ndarray | None = None
    spectra_cov_total: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "outputs", tuple(self.outputs))
        object.__setattr__(self, "inputs", tuple(self.inputs))
        ny, nu, F = len(self.outputs), len(self.inputs), np.shape(self.f)[0]
        n = ny * nu
        expect = {"G": (ny, nu, F), "var_total": (ny, nu, F), "var_noise": (ny, nu, F),
                  "cov_total": (F, n, n), "cov_noise": (F, n, n), "U_R": (nu, nu, F),
                  "Y_R": (ny, nu, F)}
        if self.G_realizations is not None:
            expect["G_realizations"] = (self.realizations, ny, nu, F)
        for name in ("spectra_cov_noise", "spectra_cov_total"):
            if getattr(self, name) is not None:
                expect[name] = (F, nu, nu + ny, nu + ny)
        for name, shape in expect.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise CubliError(f"FRF {name}: shape {got}, expected {shape} for {ny} "
                                 f"output(s), {nu} input(s) and {F} line(s)")

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return len(self.outputs)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.inputs)

    @property
    def input(self) -> str:
        """The input of a single-input FRF (CubliError for several inputs)."""
        if self.nu != 1:
            raise CubliError(f"the FRF has {self.nu} inputs ({', '.join(self.inputs)}); "
                             "name one")
        return self.inputs[0]

    def select_lines(self, keep: np.ndarray) -> FRFData:
        """The FRF at some of its lines (``keep``: indices or a boolean mask over ``f``);
        every per-line array is cut alike, the detection lines are kept."""
        keep = np.asarray(keep)
        k = np.arange(self.f.size)[keep if keep.dtype == bool else keep.astype(np.intp)]
        if k.size == 0:
            raise CubliError("no FRF line selected")
        axis = {"lines": 0, "f": 0, "G": 2, "var_total": 2, "var_noise": 2, "cov_total": 0,
                "cov_noise": 0, "U_R": 2, "Y_R": 2, "G_realizations": 3,
                "spectra_cov_noise": 0, "spectra_cov_total": 0}
        return dataclasses.replace(self, **{n: np.take(getattr(self, n), k, axis=ax)
                                            for n, ax in axis.items()
                                            if getattr(self, n) is not None})

    @property
    def var_nonlinear(self) -> np.ndarray:
        """Stochastic nonlinear distortion variance ``var_total - var_noise`` (may be < 0),
        shape (ny, nu, F)."""
        return self.var_total - self.var_noise

    @property
    def snr_db(self) -> np.ndarray:
        """Per-line SNR ``10 log10(|G|^2 / var_total)`` [dB], shape (ny, nu, F)."""
        with np.errstate(divide="ignore"):
            return 10 * np.log10(np.abs(self.G) ** 2 / self.var_total)

    def vec_index(self, output: int, input: int = 0) -> int:
        """Index of element ``(output, input)`` in ``vec(G)``: ``output + ny input``."""
        return int(output) + self.ny * int(input)

    def vec(self, name: str) -> np.ndarray:
        """An element-wise array in ``vec(G)`` order, shape (..., ny nu, F).

        Parameters
        ----------
        name : {"G", "var_total", "var_noise", "Y_R", "G_realizations"}
            A field of shape (..., ny, nu, F); element ``(i, j)`` goes to row
            ``i + ny j`` (:meth:`vec_index`), the order of ``cov_total``.
        """
        a = np.asarray(getattr(self, name))
        return np.swapaxes(a, -2, -3).reshape(*a.shape[:-3], self.ny * self.nu, a.shape[-1])

    @property
    def vec_labels(self) -> tuple[str, ...]:
        """Names of the ``vec(G)`` elements: the output (one input) or ``output/input``."""
        if self.nu == 1:
            return self.outputs
        return tuple(f"{o}/{i}" for i in self.inputs for o in self.outputs)

    def output_index(self, name: str) -> int:
        """Row of output ``name`` (raises CubliError listing the outputs)."""
        try:
            return self.outputs.index(name)
        except ValueError:
            raise CubliError(
                f"output {name!r} not in the FRF; it has {', '.join(self.outputs)}"
            ) from None

    def input_index(self, name: str) -> int:
        """Column of input ``name`` (raises CubliError listing the inputs)."""
        try:
            return self.inputs.index(name)
        except ValueError:
            raise CubliError(
                f"input {name!r} not in the FRF; it has {', '.join(self.inputs)}"
            ) from None

    # ---- notebook API: summaries and figures (drawn by cubli_sysid.plots)

    def summary(self):
        """The FRF at a glance: experiment, and per element the median SNR, the median
        total-over-noise variance ratio and the lines with a negative nonlinear variance.

        Returns
        -------
        cubli_sysid.frf.summary.ResultSummary
            Prints as a text table; shows as HTML in Jupyter.
        """
        from cubli_sysid.frf.summary import frf_summary_table

        return frf_summary_table(self)

    def _repr_html_(self) -> str:
        return self.summary()._repr_html_()

    def plot(self, output: str | None = None, input: str | None = None, **kwargs):
        """Figure of the FRF (matplotlib, no pyplot state).

        Parameters
        ----------
        output : str, optional
            One output: paper Fig. 8 for it (magnitude with both standard deviations,
            phase, variance ratio; ``cubli_sysid.plots.plot_frf``). Default: every
            element, magnitude and phase (``cubli_sysid.plots.frf_overview_figure``).
        input : str, optional
            The input of that element (default: the only input).
        **kwargs
            Passed to the plot function (``G_model``, ``title``...).

        Returns
        -------
        matplotlib.figure.Figure
        """
        from cubli_sysid import plots  # lazy: the maths layer does not import matplotlib
        from cubli_sysid.experiment import SIGNAL_UNITS

        def unit(o: str, i: str) -> str:  # u1, omega_h2...: the unit of u, omega_h
            ou, iu = (SIGNAL_UNITS.get(n) or SIGNAL_UNITS.get(n.rstrip("0123456789"), "")
                      for n in (o, i))
            return plots.g_unit(ou, iu) if ou and iu else ""

        if output is not None:
            i = input if input is not None else self.input
            kwargs.setdefault("unit", unit(output, i))
            return plots.plot_frf(self, output, input=i, **kwargs)
        labels = self.vec_labels
        units = [unit(o, i) for i in self.inputs for o in self.outputs]
        kwargs.setdefault("title", f"FRF {', '.join(self.inputs)} -> {', '.join(self.outputs)}")
        return plots.frf_overview_figure(self.f, self.vec("G"), self.vec("var_total"),
                                         self.vec("var_noise"), labels, units, **kwargs)
