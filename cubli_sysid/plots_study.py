"""Figures of a Monte Carlo study (``cubli-sysid montecarlo``), drawn from arrays.

Registered in :data:`cubli_sysid.plots.PLOTTERS` (kinds ``study_errors`` and
``study_ratios``) by that module; built on :class:`matplotlib.figure.Figure` without
pyplot, and self-contained (it imports nothing from :mod:`cubli_sysid.plots`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.stats
from matplotlib.figure import Figure


def study_errors_figure(
    names: Sequence[str],
    z: np.ndarray,
    dof: float | None = None,
    title: str = "Standardised errors",
    figsize: tuple[float, float] = (9.0, 5.8),
) -> Figure:
    """Histograms of the standardised errors ``(estimate - truth) / std`` of each
    parameter against their law: N(0, 1), or Student's t with ``dof`` degrees of freedom
    (the realization-level std of ``R - 1`` degrees of freedom).

    Parameters
    ----------
    names : sequence of str
        Parameters (columns of ``z``).
    z : ndarray, shape (runs, n)
    dof : float, optional
        Degrees of freedom of the law (None or inf: normal).
    """
    z = np.atleast_2d(np.asarray(z, dtype=float))
    n = len(names)
    cols = min(n, 3)
    rows = math.ceil(n / cols) if n else 1
    fig = Figure(figsize=figsize, layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    law = (scipy.stats.norm() if dof is None or not np.isfinite(dof)
           else scipy.stats.t(float(dof)))
    label = "N(0, 1)" if dof is None or not np.isfinite(dof) else f"t ({dof:g} dof)"
    for j, ax in enumerate(axes):
        if j >= n:
            ax.set_visible(False)
            continue
        x = z[:, j][np.isfinite(z[:, j])]
        lim = max(4.0, float(np.max(np.abs(x))) if x.size else 4.0)
        bins = np.linspace(-lim, lim, max(9, min(41, int(2 * np.sqrt(max(x.size, 1))) | 1)))
        ax.hist(x, bins=bins, density=True, color="#8fc7e8", edgecolor="#1f4fb4",
                linewidth=0.5)
        grid = np.linspace(-lim, lim, 400)
        ax.plot(grid, law.pdf(grid), color="#d62728", linewidth=1.2, label=label)
        ax.set_title(f"{names[j]}: mean {np.mean(x):+.2f}, std {np.std(x, ddof=1):.2f}"
                     if x.size > 1 else names[j], fontsize=9)
        ax.set_xlabel("(estimate - truth) / reported std")
        if j % cols == 0:
            ax.set_ylabel("density")
        if j == 0:
            ax.legend(fontsize=8, loc="upper right")
    return fig


def study_ratios_figure(
    names: Sequence[str],
    std_ratio: Sequence[float],
    std_over_crb: Sequence[float],
    runs: int,
    title: str = "Empirical std over the reported std and over the Cramer-Rao bound",
    figsize: tuple[float, float] = (7.5, 3.6),
) -> Figure:
    """Per parameter: the empirical std over the rms reported std (1 for an honest std)
    and over the Cramer-Rao bound, with the band +-1 standard error of a ratio of stds
    from ``runs`` runs (``1 / sqrt(2 (runs - 1))``)."""
    n = len(names)
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.subplots()
    x = np.arange(n)
    se = 1.0 / math.sqrt(2.0 * max(runs - 1, 1))
    ax.axhspan(1 - se, 1 + se, color="#e0e0e0", label="1 +- 1 standard error")
    ax.axhline(1.0, color="#404040", linewidth=0.8)
    ax.bar(x - 0.18, std_ratio, width=0.36, color="#1f4fb4", label="std / reported std")
    ax.bar(x + 0.18, std_over_crb, width=0.36, color="#2ca02c", label="std / CRB")
    ax.set_xticks(x, list(names))
    ax.set_ylabel("ratio")
    ax.set_title(title, fontsize=10)
    top = np.nanmax(np.r_[np.asarray(std_ratio, float), np.asarray(std_over_crb, float), 1.2])
    ax.set_ylim(0, max(1.5, float(top) * 1.15))
    ax.legend(fontsize=8, loc="upper right")
    return fig


#: The study's plot kinds.
STUDY_PLOTTERS = {"study_errors": study_errors_figure, "study_ratios": study_ratios_figure}
