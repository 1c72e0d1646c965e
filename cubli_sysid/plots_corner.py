"""Figures of a corner fit and of the controller comparison, drawn from data.

Registered in :data:`cubli_sysid.plots.PLOTTERS` (kinds ``frf_grid_model`` and
``balance``) by that module; like it, built on :class:`matplotlib.figure.Figure` without
pyplot. Self-contained (it imports nothing from :mod:`cubli_sysid.plots`, which imports it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from cubli_sysid.plots_axes import db_amplitude as _db
from cubli_sysid.plots_axes import grid_axes

#: Paper Fig. 8 colours (those of :data:`cubli_sysid.plots.COLORS`).
_C = {"G": "#2ca02c", "total": "#d62728", "model": "#1f4fb4", "error": "#9467bd"}

#: Line colours of the controllers compared, in order (before, after, ...).
_RUN_COLORS = ("#d62728", "#1f4fb4", "#2ca02c", "#7f7f7f")


def frf_grid_model_figure(
    f: np.ndarray,
    G: np.ndarray,
    G_model: np.ndarray,
    var_total: np.ndarray,
    outputs: Sequence[str],
    inputs: Sequence[str],
    units: Sequence[str] = (),
    title: str = "FRF and fitted model",
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """Paper Fig. 8 for every input-output pair with the fitted model.

    Each cell (rows outputs, columns inputs): measured ``|G_hat|`` (green dots), the fitted
    model (blue line), ``|G_hat - G_model|`` (purple) and the total standard deviation
    (red), in dB re 1 of the row's unit.

    Parameters
    ----------
    f : ndarray (F,)
        Frequencies [Hz].
    G, G_model : ndarray (ny, nu, F), complex
    var_total : ndarray (ny, nu, F)
    outputs, inputs : sequence of str
    units : sequence of str, optional
        FRF unit of each row.
    """
    f = np.asarray(f, dtype=float)
    G, Gm = np.asarray(G), np.asarray(G_model)
    ny, nu = G.shape[:2]
    fig, axs = grid_axes(ny, nu, outputs, inputs, units, figsize)
    for i in range(ny):
        for j in range(nu):
            ax = axs[i, j]
            ax.semilogx(f, _db(G[i, j]), "o", color=_C["G"], ms=2.0)
            ax.semilogx(f, _db(Gm[i, j]), "-", color=_C["model"], lw=1.0)
            ax.semilogx(f, _db(G[i, j] - Gm[i, j]), ".", color=_C["error"], ms=2.0)
            ax.semilogx(f, _db(np.sqrt(np.maximum(var_total[i, j], 0))), "s",
                        color=_C["total"], ms=1.4)
            ax.xaxis.set_minor_formatter(NullFormatter())
    axs[0, 0].legend([r"$|\hat G|$", "fitted model", r"$|\hat G - G_{model}|$",
                      r"$\hat\sigma_G$ total"], fontsize=6, loc="lower left",
                     bbox_to_anchor=(0.0, 1.15), ncol=4, frameon=False)
    fig.suptitle(title)
    return fig


def balance_figure(
    t: np.ndarray,
    runs: Mapping[str, Mapping[str, np.ndarray]],
    window: float = 10.0,
    block: float = 5.0,
    title: str = "balancing: tilt and wheel speed",
    figsize: tuple[float, float] = (8.0, 7.0),
) -> Figure:
    """Tilt from the true balance point and wheel speed, one line per controller.

    Top: the first ``window`` seconds of the tilt and of ``|omega_w|``; bottom: the rms of
    the tilt over consecutive blocks of ``block`` seconds over the whole run (the same
    excitation and noise in every run, so block by block the runs compare directly).

    Parameters
    ----------
    t : ndarray (n,)
        Time [s].
    runs : mapping label -> {"tilt_deg": (n,), "omega_w": (n,)}
        Per controller: the angle between the vertical and the centre-of-mass direction
        [deg] and the wheel-speed magnitude ``|omega_w|`` [rad/s].
    window, block : float
        [s].
    """
    t = np.asarray(t, dtype=float)
    fig = Figure(figsize=figsize, layout="constrained")
    ax1, ax2, ax3 = fig.subplots(3, 1)
    show = t <= t[0] + window
    fs = 1.0 / (t[1] - t[0]) if t.size > 1 else 1.0
    nb = max(1, int(round(block * fs)))
    for k, (label, r) in enumerate(runs.items()):
        col = _RUN_COLORS[k % len(_RUN_COLORS)]
        tilt = np.asarray(r["tilt_deg"], dtype=float)
        ww = np.asarray(r["omega_w"], dtype=float)
        rms_t, rms_w = np.sqrt(np.mean(tilt ** 2)), np.sqrt(np.mean(ww ** 2))
        ax1.plot(t[show], tilt[show], lw=0.8, color=col, label=f"{label} (rms {rms_t:.3g} deg)")
        ax2.plot(t[show], ww[show], lw=0.8, color=col,
                 label=f"{label} (rms {rms_w:.3g} rad/s)")
        m = tilt.size // nb
        if m:
            blocks = np.sqrt(np.mean(tilt[:m * nb].reshape(m, nb) ** 2, axis=1))
            ax3.step(t[0] + block * np.arange(m + 1), np.append(blocks, blocks[-1]),
                     where="post", color=col, lw=1.0, label=label)
    ax1.set_ylabel("tilt from the true\nbalance point [deg]")
    ax2.set_ylabel(r"$|\omega_w|$ [rad/s]")
    ax2.set_xlabel("time [s]")
    ax3.set_ylabel(f"tilt rms per {block:g} s [deg]")
    ax3.set_xlabel("time [s]")
    for ax in (ax1, ax2, ax3):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no blocks in a run shorter than one
            ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    return fig


#: The figures of this module by plot kind.
CORNER_PLOTTERS = {"frf_grid_model": frf_grid_model_figure, "balance": balance_figure}
