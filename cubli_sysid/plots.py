"""Figures of the workbench, drawn from data.

Every function here takes arrays, dicts or an :class:`~cubli_sysid.frf.FRFData` and returns a
:class:`matplotlib.figure.Figure`; nothing is estimated here beyond trivial transforms (dB,
degrees, ratios). The figures are built on :class:`matplotlib.figure.Figure` directly, never
through pyplot, so the library leaves no global plotting state behind and works headless.

The frequency-response figure follows paper Fig. 8: the measured ``|G_hat|`` (green), the
total standard deviation ``sigma_G`` (red), the noise standard deviation ``sigma_G,n``
(light blue), the fitted model (blue) and the absolute error ``|G_hat - G_model|`` (purple),
all in dB; below it the phase and the total-over-noise variance ratio.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from cubli_sysid.plots_axes import db_amplitude as _db_amplitude
from cubli_sysid.plots_axes import grid_axes
from cubli_sysid.plots_corner import CORNER_PLOTTERS
from cubli_sysid.plots_study import STUDY_PLOTTERS

#: Paper Fig. 8 colours.
COLORS = {
    "G": "#2ca02c",  # green: measured FRF
    "total": "#d62728",  # red: total standard deviation
    "noise": "#8fc7e8",  # light blue: noise standard deviation
    "model": "#1f4fb4",  # blue: fitted model
    "error": "#9467bd",  # purple: absolute error
    "negative": "#d62728",
    "ratio": "#404040",
}

#: Page-sized figure (inches) used for the full-page figures of the report.
PAGE_FIGSIZE = (8.27, 10.5)


def _db_power(v: np.ndarray) -> np.ndarray:
    """``10 log10 v`` for a variance (an amplitude squared); v <= 0 maps to NaN."""
    v = np.asarray(v, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 10.0 * np.log10(v)
    out[~np.isfinite(out)] = np.nan
    return out


def _wrapped_deg(G: np.ndarray) -> np.ndarray:
    return np.degrees(np.angle(G))


def _break_wraps(y: np.ndarray, jump: float = 180.0) -> np.ndarray:
    """Insert NaN where a wrapped phase jumps, so a line is not drawn across the wrap."""
    y = np.array(y, dtype=float)
    if y.size > 1:
        big = np.abs(np.diff(y)) > jump
        y[1:][big] = np.nan
    return y


def g_unit(output_unit: str, input_unit: str = "A") -> str:
    """Unit of an FRF ``output / input``, e.g. ``"(rad/s)/A"``."""
    num = f"({output_unit})" if "/" in output_unit else output_unit
    return f"{num}/{input_unit}" if output_unit else f"1/{input_unit}"


def draw_magnitude(
    ax,
    f: np.ndarray,
    G: np.ndarray,
    var_total: np.ndarray,
    var_noise: np.ndarray,
    G_model: np.ndarray | None = None,
    unit: str = "",
    model_label: str = "fitted model",
) -> None:
    """Draw paper Fig. 8 on ``ax``: |G_hat|, sigma total, sigma noise, model, |error| [dB].

    Parameters
    ----------
    ax : matplotlib Axes
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (F,), complex
        Measured FRF.
    var_total, var_noise : ndarray, shape (F,)
        Total and noise variance of G [unit^2]; drawn as standard deviations.
    G_model : ndarray, shape (F,), complex, optional
        Model FRF at the same lines; with it the absolute error is drawn too.
    unit : str
        Unit of G (the dB reference).
    """
    ax.semilogx(f, _db_amplitude(G), "o-", color=COLORS["G"], ms=3.5, lw=1.0,
                label=r"$|\hat G|$ measured")
    ax.semilogx(f, _db_power(var_total), "s", color=COLORS["total"], ms=3.0,
                label=r"$\hat\sigma_G$ total std")
    ax.semilogx(f, _db_power(var_noise), "^", color=COLORS["noise"], ms=3.0,
                label=r"$\hat\sigma_{G,n}$ noise std")
    if G_model is not None:
        ax.semilogx(f, _db_amplitude(G_model), "-", marker=".", color=COLORS["model"], ms=4,
                    lw=1.2, label=model_label)
        ax.semilogx(f, _db_amplitude(np.asarray(G) - np.asarray(G_model)), "d",
                    color=COLORS["error"], ms=3.0, label=r"$|\hat G - G_{model}|$")
    ax.set_ylabel(f"magnitude [dB re 1 {unit}]" if unit else "magnitude [dB]")
    ax.grid(True, alpha=0.3)
    # above the axes: never hides data, and far cheaper to place than loc="best"
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.01, 1.0, 0.1), ncol=3,
              mode="expand", borderaxespad=0.0, frameon=False)


def draw_phase(ax, f: np.ndarray, G: np.ndarray, G_model: np.ndarray | None = None) -> None:
    """Draw the phase of the measured FRF (and the model) in degrees, wrapped to +-180.

    Same colours as :func:`draw_magnitude` (green measured, blue model); no legend.
    """
    ax.semilogx(f, _wrapped_deg(G), "o", color=COLORS["G"], ms=3.5, label=r"$\hat G$")
    if G_model is not None:
        ax.semilogx(f, _break_wraps(_wrapped_deg(G_model)), "-", color=COLORS["model"], lw=1.2,
                    label="model")
    ax.set_ylim(-185, 185)
    ax.set_yticks(np.arange(-180, 181, 90))
    ax.set_ylabel("phase [deg]")
    ax.grid(True, alpha=0.3)


def draw_variance_ratio(
    ax,
    f: np.ndarray,
    var_total: np.ndarray,
    var_noise: np.ndarray,
    band: tuple[float, float] | None = None,
    band_label: str = "range expected without nonlinear distortion",
) -> None:
    """Draw ``10 log10(var_total / var_noise)`` [dB] per line.

    Lines where ``var_total < var_noise`` (a negative estimate of the nonlinear variance,
    possible by chance) are drawn as open red markers below 0 dB, not hidden or clipped.

    Parameters
    ----------
    band : (lo, hi), optional
        A range of the linear ratio (e.g. 5 % and 95 % quantiles when there is no
        nonlinear distortion), drawn as a grey band.
    """
    vt = np.asarray(var_total, dtype=float)
    vn = np.asarray(var_noise, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = _db_power(vt / vn)
    neg = vt < vn
    if band is not None:
        ax.axhspan(10 * np.log10(band[0]), 10 * np.log10(band[1]), color="0.85",
                   label=band_label, zorder=0)
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.semilogx(f[~neg], ratio[~neg], "o", color=COLORS["ratio"], ms=3.5,
                label=r"$\hat\sigma^2_G / \hat\sigma^2_{G,n}$")
    label = f"total < noise: negative nonlinear variance ({int(neg.sum())} of {neg.size})"
    ax.semilogx(f[neg], ratio[neg], "o", mfc="none", color=COLORS["negative"], ms=4.5,
                label=label)
    ax.set_ylabel("total / noise variance [dB]")
    ax.set_xlabel("frequency [Hz]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3,
              frameon=False)


def frf_figure(
    f: np.ndarray,
    G: np.ndarray,
    var_total: np.ndarray,
    var_noise: np.ndarray,
    G_model: np.ndarray | None = None,
    output: str = "",
    unit: str = "",
    band: tuple[float, float] | None = None,
    title: str | None = None,
    model_label: str = "fitted model",
    band_label: str = "range expected without nonlinear distortion",
    figsize: tuple[float, float] = PAGE_FIGSIZE,
) -> Figure:
    """Paper Fig. 8 for one output, with phase and variance-ratio panels below.

    Parameters
    ----------
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (F,), complex
        Measured FRF of ``output`` [unit].
    var_total, var_noise : ndarray, shape (F,)
        Total and noise variance of G [unit^2].
    G_model : ndarray, shape (F,), complex, optional
        Model FRF at the same frequencies.
    output, unit : str
        Output name and FRF unit, for titles and labels.
    band : (lo, hi), optional
        Linear variance-ratio range to shade (see :func:`draw_variance_ratio`).

    Returns
    -------
    matplotlib.figure.Figure
        Three axes: magnitude, phase, variance ratio (sharing the frequency axis).
    """
    f = np.asarray(f, dtype=float)
    fig = Figure(figsize=figsize)
    # fixed margins: constrained layout would double the drawing time
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.1, top=0.92, hspace=0.08)
    axs = fig.subplots(3, 1, sharex=True, height_ratios=[2.2, 1.2, 1.2])
    draw_magnitude(axs[0], f, G, var_total, var_noise, G_model, unit, model_label)
    draw_phase(axs[1], f, G, G_model)
    draw_variance_ratio(axs[2], f, var_total, var_noise, band, band_label)
    fig.suptitle(title if title is not None else f"FRF u -> {output}")
    return fig


def plot_frf(
    frf,
    output: str,
    G_model: np.ndarray | None = None,
    unit: str = "",
    band: tuple[float, float] | None = None,
    input: str | None = None,
    **kwargs,
) -> Figure:
    """:func:`frf_figure` for one element of an :class:`~cubli_sysid.frf.FRFData`: the
    output ``output`` and the input ``input`` (default: the only input)."""
    i = frf.output_index(output)
    j = frf.input_index(input) if input is not None else frf.inputs.index(frf.input)
    return frf_figure(frf.f, frf.G[i, j], frf.var_total[i, j], frf.var_noise[i, j],
                      G_model=G_model, output=output, unit=unit, band=band, **kwargs)


def time_figure(
    t: np.ndarray,
    signals: Mapping[str, np.ndarray],
    units: Mapping[str, str] | None = None,
    transient_end: float | None = None,
    period: float | None = None,
    title: str = "time domain",
    figsize: tuple[float, float] = PAGE_FIGSIZE,
) -> Figure:
    """Stacked time traces of one realization (one axis per signal, shared time axis).

    Parameters
    ----------
    t : ndarray, shape (n,)
        Time [s].
    signals : mapping name -> ndarray (n,)
        Signals in SI units, drawn in the given order.
    units : mapping name -> str, optional
    transient_end : float, optional
        End of the transient periods [s]; that span is shaded and labelled.
    period : float, optional
        Period length [s]; period boundaries are drawn as thin lines.
    """
    units = dict(units or {})
    names = list(signals)
    fig = Figure(figsize=figsize)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.06, top=0.95, hspace=0.1)
    axs = np.atleast_1d(fig.subplots(max(len(names), 1), 1, sharex=True, squeeze=False)[:, 0])
    t = np.asarray(t, dtype=float)
    for ax, name in zip(axs, names, strict=False):
        ax.plot(t, np.asarray(signals[name], dtype=float), lw=0.6, color="C0")
        u = units.get(name, "")
        ax.set_ylabel(f"{name} [{u}]" if u else name)
        ax.grid(True, alpha=0.3)
        if period is not None and period > 0 and t.size:
            for tb in np.arange(period, t[-1] + 1e-12, period):
                ax.axvline(tb, color="0.6", lw=0.4)
        if transient_end is not None and transient_end > 0:
            ax.axvspan(t[0] if t.size else 0.0, transient_end, color="0.9", zorder=0)
    if transient_end is not None and transient_end > 0 and names:
        axs[0].text(0.5 * transient_end, 1.0, "transient", ha="center", va="bottom",
                    fontsize=7, transform=axs[0].get_xaxis_transform())
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    return fig


def correlation_figure(
    names: Sequence[str], matrix: np.ndarray, title: str = "parameter correlation",
    figsize: tuple[float, float] = (6.5, 5.5),
) -> Figure:
    """Heat map of a correlation matrix with the values written in the cells.

    Parameters
    ----------
    names : sequence of str, length n
    matrix : ndarray, shape (n, n)
        Correlations in [-1, 1] (a diverging colour map centred on 0).
    """
    C = np.asarray(matrix, dtype=float)
    n = len(names)
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(C, cmap="RdBu_r", vmin=-1.0, vmax=1.0)
    ax.set_xticks(range(n), labels=list(names), rotation=45, ha="right")
    ax.set_yticks(range(n), labels=list(names))
    for i in range(n):
        for j in range(n):
            v = C[i, j]
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=8,
                    color="white" if abs(v) > 0.6 else "black")
    fig.colorbar(im, ax=ax, label="correlation")
    ax.set_title(title)
    return fig


def detection_figure(
    signals: Sequence[str],
    f_excited: np.ndarray,
    excited: Mapping[str, np.ndarray],
    f_detection: np.ndarray,
    odd: np.ndarray,
    power: Mapping[str, np.ndarray],
    noise: Mapping[str, np.ndarray],
    units: Mapping[str, str] | None = None,
    title: str = "nonlinear distortion at the detection lines",
    figsize: tuple[float, float] = PAGE_FIGSIZE,
) -> Figure:
    """Random-odd analysis: excited, odd and even detection-line levels and the noise level.

    One panel per signal (shared frequency axis), all levels in dB of the signal's unit:
    the excited-line level ``20 log10 |X_R|`` (black dots), the detection-line levels
    ``10 log10 power`` at odd (red) and even (blue) unexcited bins, and the noise level of
    the period mean ``10 log10 noise`` (grey). Distortion shows as detection points above
    the noise line.

    Parameters
    ----------
    signals : sequence of str
        Panel order.
    f_excited : ndarray, shape (F,)
        Excited frequencies [Hz].
    excited : mapping name -> ndarray (F,), complex
        Mean spectrum at the excited lines (``Y_R`` or ``U_R``).
    f_detection : ndarray, shape (D,)
        Detection-line frequencies [Hz].
    odd : ndarray of bool, shape (D,)
        Which detection lines are odd bins.
    power, noise : mapping name -> ndarray (D,)
        Detection-line power and noise variance of the period mean [unit^2].
    units : mapping name -> str, optional
    """
    units = dict(units or {})
    names = list(signals)
    fd = np.asarray(f_detection, dtype=float)
    odd = np.asarray(odd, dtype=bool)
    order = np.argsort(fd)
    fig = Figure(figsize=figsize)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.06, top=0.93, hspace=0.12)
    axs = np.atleast_1d(fig.subplots(max(len(names), 1), 1, sharex=True, squeeze=False)[:, 0])
    for i, (ax, name) in enumerate(zip(axs, names, strict=False)):
        first = i == 0
        ax.plot(np.asarray(f_excited, dtype=float), _db_amplitude(excited[name]), "o", ms=3,
                color="k", label="excited |X_R|" if first else None)
        pw = _db_power(power[name])
        ax.plot(fd[odd], pw[odd], "^", ms=3.5, color=COLORS["total"],
                label="odd detection lines" if first else None)
        ax.plot(fd[~odd], pw[~odd], "s", ms=3, color=COLORS["model"],
                label="even detection lines" if first else None)
        ax.plot(fd[order], _db_power(noise[name])[order], "-", lw=0.9, color="0.55",
                label="noise level" if first else None)
        u = units.get(name, "")
        ax.set_ylabel(f"{name} [dB {u}]" if u else f"{name} [dB]")
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize=7, ncol=4, loc="lower left", bbox_to_anchor=(0.0, 1.0))
    axs[-1].set_xlabel("frequency [Hz]")
    fig.suptitle(title)
    return fig


#: Plot kinds a report may name, and the function drawing each.
PLOTTERS = {
    "frf": frf_figure,
    "time": time_figure,
    "correlation": correlation_figure,
    "detection": detection_figure,
}


# --------------------------------------------------------------------------- notebook figures


def frf_overview_figure(
    f: np.ndarray,
    G: np.ndarray,
    var_total: np.ndarray,
    var_noise: np.ndarray | None,
    labels: Sequence[str],
    units: Sequence[str] = (),
    G_model: np.ndarray | None = None,
    title: str = "FRF",
    model_label: str = "model",
    std_label: str = "total std",
) -> Figure:
    """Magnitude and phase of several FRF elements, one row each (for notebooks).

    Parameters
    ----------
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (n, F), complex
        Measured FRF of each element.
    var_total : ndarray, shape (n, F)
        Variance of each element (drawn as a standard deviation, labelled ``std_label``).
    var_noise : ndarray, shape (n, F), optional
        Noise variance (drawn as the noise standard deviation).
    labels : sequence of str, length n
        Element names (``output`` or ``output/input``).
    units : sequence of str, optional
        Unit of each element (the dB reference).
    G_model : ndarray, shape (n, F), complex, optional
        Model FRF at the same lines (drawn with the absolute error).

    Returns
    -------
    matplotlib.figure.Figure
        ``n`` rows of (magnitude [dB], phase [deg]) axes sharing the frequency axis.
    """
    f = np.asarray(f, dtype=float)
    G = np.atleast_2d(G)
    n = G.shape[0]
    units = list(units) + [""] * (n - len(units))
    fig = Figure(figsize=(10.0, 2.6 * n + 0.8), layout="constrained")
    axs = fig.subplots(n, 2, sharex=True, squeeze=False)
    for i in range(n):
        ax = axs[i, 0]
        Gm = None if G_model is None else np.atleast_2d(G_model)[i]
        ax.semilogx(f, _db_amplitude(G[i]), "o-", color=COLORS["G"], ms=3, lw=1.0,
                    label=r"$|\hat G|$ measured")
        ax.semilogx(f, _db_power(np.atleast_2d(var_total)[i]), "s", color=COLORS["total"],
                    ms=2.5, label=std_label)
        if var_noise is not None:
            ax.semilogx(f, _db_power(np.atleast_2d(var_noise)[i]), "^", color=COLORS["noise"],
                        ms=2.5, label="noise std")
        if Gm is not None:
            ax.semilogx(f, _db_amplitude(Gm), "-", color=COLORS["model"], lw=1.2,
                        label=model_label)
            ax.semilogx(f, _db_amplitude(G[i] - Gm), "d", color=COLORS["error"], ms=2.5,
                        label=r"$|\hat G - G_{model}|$")
        ax.set_ylabel(f"dB re 1 {units[i]}" if units[i] else "magnitude [dB]")
        ax.grid(True, alpha=0.3)
        ax.set_title(labels[i], fontsize=9, loc="left")
        draw_phase(axs[i, 1], f, G[i], Gm)
    axs[0, 0].legend(fontsize=7, loc="lower left", ncol=2)
    for ax in axs[-1]:
        ax.set_xlabel("frequency [Hz]")
    fig.suptitle(title)
    return fig


def residual_figure(
    f: np.ndarray, residuals: np.ndarray, labels: Sequence[str],
    title: str = "normalized residuals",
) -> Figure:
    """Real and imaginary parts of normalized fit residuals per element, with +-2 lines.

    Parameters
    ----------
    f : ndarray, shape (F,)
        Frequencies [Hz].
    residuals : ndarray, shape (n, F), complex
        ``(G_hat - G_model) / sqrt(var)``. For a correct model each part has a variance
        of about 1/2; the dashed lines mark two of its standard deviations,
        ``+-sqrt(2)``.
    labels : sequence of str, length n
    """
    f = np.asarray(f, dtype=float)
    r = np.atleast_2d(residuals)
    n = r.shape[0]
    fig = Figure(figsize=(8.0, 2.0 * n + 0.8), layout="constrained")
    axs = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for ax, ri, lab in zip(axs, r, labels, strict=False):
        ax.semilogx(f, ri.real, "o", ms=3.5, color=COLORS["model"], label="real part")
        ax.semilogx(f, ri.imag, "s", ms=3.0, color=COLORS["total"], label="imaginary part")
        for y in (-np.sqrt(2.0), 0.0, np.sqrt(2.0)):
            ax.axhline(y, color="0.5", lw=0.8, ls="--" if y else "-")
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize=7, ncol=2, loc="lower left", bbox_to_anchor=(0.0, 1.0))
    axs[-1].set_xlabel("frequency [Hz]")
    fig.suptitle(title)
    return fig


# --------------------------------------------------------------------------- MIMO figures


def frf_grid_figure(
    f: np.ndarray,
    G: np.ndarray,
    var_total: np.ndarray,
    var_noise: np.ndarray,
    outputs: Sequence[str],
    inputs: Sequence[str],
    units: Sequence[str] = (),
    title: str = "FRF",
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """Paper Fig. 8 for every input-output pair of a MIMO FRF, as a grid.

    Rows are outputs, columns inputs. Each cell shows ``|G_hat|`` (green), the total
    (red) and noise (light blue) standard deviations in dB; the total over noise variance
    ratio of the cell is in its top corner (median over the lines).

    Parameters
    ----------
    f : ndarray, shape (F,)
        Frequencies [Hz].
    G : ndarray, shape (ny, nu, F), complex
    var_total, var_noise : ndarray, shape (ny, nu, F)
    outputs, inputs : sequence of str
        Row and column names.
    units : sequence of str, optional
        FRF unit of each row (the dB reference).
    """
    f = np.asarray(f, dtype=float)
    G = np.asarray(G)
    ny, nu = G.shape[:2]
    fig, axs = grid_axes(ny, nu, outputs, inputs, units, figsize)
    for i in range(ny):
        for j in range(nu):
            ax = axs[i, j]
            ax.semilogx(f, _db_amplitude(G[i, j]), "o-", color=COLORS["G"], ms=2.0, lw=0.7)
            ax.semilogx(f, _db_power(var_total[i, j]), "s", color=COLORS["total"], ms=1.6)
            ax.semilogx(f, _db_power(var_noise[i, j]), "^", color=COLORS["noise"], ms=1.6)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.nanmedian(10 * np.log10(var_total[i, j] / var_noise[i, j]))
            ax.text(0.98, 0.95, f"{ratio:+.1f} dB", transform=ax.transAxes, ha="right",
                    va="top", fontsize=6, color=COLORS["ratio"])
    axs[0, 0].legend([r"$|\hat G|$", r"$\hat\sigma_G$ total", r"$\hat\sigma_{G,n}$ noise"],
                     fontsize=6, loc="lower left", bbox_to_anchor=(0.0, 1.15), ncol=3,
                     frameon=False)
    fig.suptitle(title)
    return fig


def condition_figure(f: np.ndarray, cond: np.ndarray, cond_mean: np.ndarray | None = None,
                     warn: float | None = None,
                     title: str = "condition number of the input spectra") -> Figure:
    """The 2-norm condition number of the input-spectra matrix U at every line.

    Parameters
    ----------
    f : ndarray (F,)
        Frequencies [Hz].
    cond : ndarray (F,)
        Largest over the realizations of ``cond U^[r]``.
    cond_mean : ndarray (F,), optional
        Of the realization-mean ``U_R``.
    warn : float, optional
        The level above which the estimate warns (dashed line).
    """
    fig = Figure(figsize=(8.0, 3.0), layout="constrained")
    ax = fig.subplots()
    ax.loglog(f, cond, "o", ms=3.5, color=COLORS["total"], label=r"max$_r$ cond $U^{[r]}$")
    if cond_mean is not None:
        ax.loglog(f, cond_mean, "-", lw=1.0, color=COLORS["model"], label=r"cond $U_R$")
    if warn is not None:
        ax.axhline(warn, color="0.4", ls="--", lw=0.8, label="warning level")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("condition number")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle(title)
    return fig


PLOTTERS.update({"frf_grid": frf_grid_figure, "condition": condition_figure})
PLOTTERS.update(CORNER_PLOTTERS)  # frf_grid_model, balance: cubli_sysid.plots_corner
PLOTTERS.update(STUDY_PLOTTERS)  # study_errors, study_ratios: cubli_sysid.plots_study
