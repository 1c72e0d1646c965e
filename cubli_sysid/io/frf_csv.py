"""An FRF as a CSV table: one row per line and input/output pair."""

from __future__ import annotations

import io
import os

import numpy as np

from cubli_sysid.frf.data import FRFData

#: Columns of the FRF CSV, in order.
CSV_COLUMNS = ("output", "input", "line", "f_Hz", "re", "im", "mag_dB", "phase_deg",
               "std_total", "std_noise")


def format_frf_csv(frf: FRFData) -> str:
    """The CSV text of an FRF.

    One header row (:data:`CSV_COLUMNS`), then one row per element ``(output, input)`` (in
    ``vec(G)`` order: outputs fastest) and line: the DFT bin, ``f`` [Hz], real and
    imaginary part of G [output unit / input unit], ``20 log10 |G|`` [dB], the phase
    ``angle(G)`` [deg, -180 .. 180], ``sqrt(var_total)`` and ``sqrt(var_noise)`` [unit of G].
    Numbers are written with 17 significant digits (they read back exactly).
    """
    buf = io.StringIO()
    buf.write(",".join(CSV_COLUMNS) + "\n")
    G = np.asarray(frf.G)
    with np.errstate(divide="ignore"):
        mag = 20 * np.log10(np.abs(G))
    phase = np.degrees(np.angle(G))
    st, sn = np.sqrt(frf.var_total), np.sqrt(frf.var_noise)
    for j, inp in enumerate(frf.inputs):
        for i, out in enumerate(frf.outputs):
            for k in range(frf.f.size):
                nums = (frf.f[k], G[i, j, k].real, G[i, j, k].imag, mag[i, j, k],
                        phase[i, j, k], st[i, j, k], sn[i, j, k])
                buf.write(f"{out},{inp},{int(frf.lines[k])},"
                          + ",".join(f"{float(x):.17g}" for x in nums) + "\n")
    return buf.getvalue()


def write_frf_csv(path: str | os.PathLike[str], frf: FRFData) -> None:
    """Write :func:`format_frf_csv` to ``path`` (not atomic: give the temporary path of
    :func:`~cubli_sysid.io.files.atomic_output`)."""
    with open(path, "w", encoding="ascii", newline="") as fo:
        fo.write(format_frf_csv(frf))
