"""Excited and detection line sets of a multisine design."""

from __future__ import annotations

import math

import numpy as np

from cubli_sysid.errors import CubliError

#: Largest period length :func:`design_multisine` accepts [samples].
MAX_SAMPLES_PER_PERIOD = 2**22


#: Most phase realizations :func:`design_multisine` accepts (the design file keeps one
#: crest factor and one peak per realization as HDF5 attributes, which hold at most 64 KiB).
MAX_REALIZATIONS = 1000


#: Most samples of a whole experiment, ``R (P_transient + P) N``, :func:`design_multisine`
#: accepts (10^8 samples: 23 days at 50 Hz).
MAX_TOTAL_SAMPLES = 10**8


def _real_option(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise CubliError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise CubliError(f"{name} must be finite, got {v}")
    return v


def _int_option(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise CubliError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if v < minimum:
        raise CubliError(f"{name} must be at least {minimum}, got {v}")
    return v




# --------------------------------------------------------------------------- design options

#: Line sets of :func:`design_multisine` (``--lines``).
LINE_TYPES = ("full", "odd", "random-odd")


_TOL = 1e-9


def band_bins(fs: float, f_min: float, f_max: float, df: float) -> tuple[int, int, int]:
    """Validate the frequency grid and return ``(N, k_min, k_max)``.

    Parameters
    ----------
    fs : float
        Sample rate [Hz].
    f_min, f_max : float
        Band edges [Hz]; the band holds every grid line ``k df`` with
        ``f_min <= k df <= f_max``.
    df : float
        Line spacing [Hz]; ``N = fs / df`` must be an integer.

    Returns
    -------
    N : int
        Samples per period.
    k_min, k_max : int
        First and last DFT bin of the band.

    Raises
    ------
    CubliError
        Naming the offending option (``--fs``, ``--df``, ``--f-min``, ``--f-max``).
    """
    fs = _real_option("--fs", fs)
    df = _real_option("--df", df)
    f_min = _real_option("--f-min", f_min)
    f_max = _real_option("--f-max", f_max)
    if fs <= 0:
        raise CubliError(f"--fs must be > 0 Hz, got {fs:g}")
    if df <= 0:
        raise CubliError(f"--df must be > 0 Hz, got {df:g}")
    n_real = fs / df
    N = int(round(n_real))
    if N < 1 or abs(n_real - N) > _TOL * max(1.0, n_real):
        raise CubliError(
            f"--df {df:g} Hz does not divide --fs {fs:g} Hz: fs/df = {n_real:.6g} samples a "
            "period is not an integer"
        )
    if N > MAX_SAMPLES_PER_PERIOD:
        raise CubliError(
            f"--df {df:g} Hz gives N = {N} samples a period, more than {MAX_SAMPLES_PER_PERIOD}"
        )
    if f_min < df * (1 - _TOL):
        raise CubliError(
            f"--f-min must be at least --df = {df:g} Hz (the lowest line of the grid), "
            f"got {f_min:g} Hz"
        )
    if f_max >= fs / 2 * (1 - _TOL):
        raise CubliError(f"--f-max must be below fs/2 = {fs / 2:g} Hz, got {f_max:g} Hz")
    if f_max < f_min:
        raise CubliError(f"--f-max ({f_max:g} Hz) must not be below --f-min ({f_min:g} Hz)")
    k_min = int(math.ceil(f_min / df - _TOL))
    k_max = int(math.floor(f_max / df + _TOL))
    k_max = min(k_max, (N - 1) // 2)
    if k_max < k_min:
        raise CubliError(
            f"no line of the {df:g} Hz grid lies between --f-min {f_min:g} Hz and "
            f"--f-max {f_max:g} Hz"
        )
    return N, k_min, k_max


def select_lines(
    k_min: int,
    k_max: int,
    kind: str = "full",
    group_size: int = 3,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Excited and detection DFT bins of a band.

    Parameters
    ----------
    k_min, k_max : int
        First and last bin of the band (inclusive).
    kind : {"full", "odd", "random-odd"}
        ``full`` excites every bin; ``odd`` every odd bin; ``random-odd`` every odd bin
        except one, drawn at random, in each complete group of ``group_size``
        consecutive odd bins (a trailing incomplete group is fully excited).
    group_size : int
        Odd bins per group (``random-odd`` only), at least 2.
    rng : numpy.random.Generator
        Draws the left-out bins (``random-odd`` only).

    Returns
    -------
    excited : ndarray of int
        Excited bins, increasing.
    detection : ndarray of int
        The unexcited bins of the band (even bins, and for ``random-odd`` the left-out
        odd bins), increasing: at these bins the output shows only noise and
        nonlinear distortion. Empty for ``full``.
    """
    band = np.arange(k_min, k_max + 1, dtype=np.int64)
    if kind == "full":
        return band, np.zeros(0, dtype=np.int64)
    if kind not in ("odd", "random-odd"):
        raise CubliError(f"--lines must be one of {', '.join(LINE_TYPES)}, got {kind!r}")
    odd = band[band % 2 == 1]
    if odd.size == 0:
        raise CubliError(
            f"--lines {kind}: the band (bins {k_min} to {k_max}) holds no odd line"
        )
    keep = np.ones(odd.size, dtype=bool)
    if kind == "random-odd":
        group_size = _int_option("--group-size", group_size, 2)
        n_groups = odd.size // group_size
        if n_groups == 0:
            raise CubliError(
                f"--group-size {group_size} is larger than the {odd.size} odd lines of the band"
            )
        if rng is None:
            rng = np.random.default_rng(0)
        drop = np.arange(n_groups) * group_size + rng.integers(0, group_size, size=n_groups)
        keep[drop] = False
    excited = odd[keep]
    detection = np.setdiff1d(band, excited)
    return excited, detection
