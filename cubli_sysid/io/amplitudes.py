"""Reading an amplitude-spectrum CSV for ``design --amplitudes``."""

from __future__ import annotations

import math
import os

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import AmplitudeSpectrum
from cubli_sysid.io.files import sha256_file

# --------------------------------------------------------------------------- amplitude spectra


def read_amplitude_csv(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a user amplitude spectrum: two comma-separated columns ``f`` [Hz], amplitude.

    A first line that is not numeric (a header such as ``f,amplitude``), blank lines and
    lines starting with ``#`` are skipped. Frequencies must increase strictly;
    amplitudes must be finite and >= 0. At least two rows.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    f : ndarray, shape (M,)
        Frequencies [Hz].
    amplitude : ndarray, shape (M,)
        Amplitudes (relative; :func:`design_multisine` scales them to the rms).

    Raises
    ------
    CubliError
        Naming the file and line of the problem.
    """
    from cubli_sysid.io.files import check_input_file

    p = check_input_file(path, "--amplitudes")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise CubliError(f"{p}: not a text (UTF-8) CSV file") from None
    rows: list[tuple[float, float]] = []
    header_seen = False
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if not rows and not header_seen:
                header_seen = True
                continue
            raise CubliError(
                f"{p}:{no}: expected two numbers 'f,amplitude', got {line!r}"
            ) from None
        if len(vals) != 2:
            raise CubliError(f"{p}:{no}: expected 2 columns (f, amplitude), got {len(vals)}")
        f, a = vals
        if not (math.isfinite(f) and math.isfinite(a)):
            raise CubliError(f"{p}:{no}: values must be finite, got {line!r}")
        if a < 0:
            raise CubliError(f"{p}:{no}: amplitude must be >= 0, got {a:g}")
        if rows and f <= rows[-1][0]:
            raise CubliError(f"{p}:{no}: frequencies must increase, {f:g} Hz follows "
                             f"{rows[-1][0]:g} Hz")
        rows.append((f, a))
    if len(rows) < 2:
        raise CubliError(f"{p}: needs at least two rows 'f,amplitude', found {len(rows)}")
    arr = np.asarray(rows, dtype=float)
    return arr[:, 0], arr[:, 1]


def read_amplitude_spectrum(path: str | os.PathLike[str]) -> AmplitudeSpectrum:
    """Read an amplitude-spectrum CSV (see :func:`read_amplitude_csv`) with its SHA-256.

    Returns
    -------
    AmplitudeSpectrum
        ``source`` is ``path`` as given (named in messages), ``sha256`` the file's digest.
    """
    f, a = read_amplitude_csv(path)
    return AmplitudeSpectrum(f=f, amplitude=a, source=str(path), sha256=sha256_file(path))
