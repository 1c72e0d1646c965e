"""Axes shared by the FRF figures of :mod:`cubli_sysid.plots` and
:mod:`cubli_sysid.plots_corner`: the dB amplitude and the grid of input-output cells."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure


def db_amplitude(x: np.ndarray) -> np.ndarray:
    """``20 log10 |x|`` with zeros mapped to NaN (not drawn)."""
    a = np.abs(np.asarray(x))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 20.0 * np.log10(a)
    out[~np.isfinite(out)] = np.nan
    return out


def grid_axes(ny: int, nu: int, outputs: Sequence[str], inputs: Sequence[str],
              units: Sequence[str] = (), figsize: tuple[float, float] | None = None):
    """An A4-wide figure and its (ny, nu) grid of FRF axes (rows outputs, columns
    inputs): shared frequency axis and dB axis per row, titles ``from INPUT``, row labels
    ``OUTPUT [dB re 1 UNIT]``, grid and small ticks."""
    units = list(units) + [""] * (ny - len(units))
    fig = Figure(figsize=figsize or (8.27, min(2.0 * ny + 1.2, 11.0)))
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.07, top=0.93, hspace=0.12,
                        wspace=0.08)
    axs = fig.subplots(ny, nu, sharex=True, sharey="row", squeeze=False)
    for i in range(ny):
        for j in range(nu):
            ax = axs[i, j]
            ax.grid(True, alpha=0.3)
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(f"from {inputs[j]}", fontsize=8)
            if j == 0:
                u = units[i]
                ax.set_ylabel(f"{outputs[i]}\n[dB re 1 {u}]" if u else outputs[i], fontsize=7)
    axs[-1, 0].set_xlabel("frequency [Hz]", fontsize=7)
    return fig, axs
