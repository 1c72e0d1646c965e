"""DFT bins of a long record in a low band, without the record's whole FFT.

The local polynomial method needs the DFT of a whole realization (``L = P_tot N`` samples,
hundreds of thousands) at a few thousand bins, all below the band's top. One FFT of
length ``L`` works far outside the processor's caches and costs 5 to 10 times the FFTs of
the ``P_tot`` periods. With ``L = D Q`` and ``t = d Q + q`` (``d < D``, ``q < Q``),

    X[k] = sum_t x[t] exp(-2 pi j k t / L)
         = sum_q exp(-2 pi j k q / L) sum_d x[d Q + q] exp(-2 pi j k d / D),

so the ``Q`` subsequences ``x[q], x[Q + q], ...`` are transformed by real FFTs of length
``D`` (short, in cache; ``k <= D / 2`` is all they give) and combined with one twiddle per
wanted bin and subsequence. The result equals ``numpy.fft.rfft(x)[bins]`` to rounding
(``tests/test_frf.py``-style checks in ``tests/test_perf_paths.py``).
"""

from __future__ import annotations

import functools

import numpy as np

#: Below this record length the record's own FFT is used.
MIN_LENGTH = 4096


def _smooth(n: int) -> bool:
    """True if ``n`` has no prime factor above 7 (a fast FFT length)."""
    for p in (2, 3, 5, 7):
        while n % p == 0:
            n //= p
    return n == 1


@functools.lru_cache(maxsize=64)
def split_length(L: int, top: int) -> int | None:
    """The FFT length ``D`` of the subsequences: the smallest divisor of ``L`` with
    ``D // 2 >= top`` and no prime factor above 7, at most ``L / 8`` (else None: the whole
    FFT is as good)."""
    if L < MIN_LENGTH:
        return None
    for D in range(max(2 * int(top), 2), L // 8 + 1):
        if L % D == 0 and _smooth(D):
            return D
    return None


@functools.lru_cache(maxsize=16)
def _twiddles(L: int, Q: int, lo: int, hi: int) -> np.ndarray:
    """``exp(-2 pi j (q k mod L) / L)`` for ``q < Q`` and ``lo <= k <= hi``, shape
    (Q, hi - lo + 1)."""
    k = np.arange(lo, hi + 1, dtype=np.int64)
    qk = (np.arange(Q, dtype=np.int64)[:, None] * k[None, :]) % L
    return np.exp(-2j * np.pi * (qk / L))


def dft_bins(x: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """``numpy.fft.rfft(x, axis=-1)[..., bins]``, computed as in the module docstring when
    the bins lie in a low band of a long record (else by that very FFT).

    Parameters
    ----------
    x : ndarray, shape (..., L), real
    bins : ndarray of int, any shape
        Bins ``0 <= k <= L // 2``.

    Returns
    -------
    ndarray, shape ``x.shape[:-1] + bins.shape``, complex
    """
    x = np.asarray(x, dtype=float)
    b = np.asarray(bins, dtype=np.int64)
    L = x.shape[-1]
    D = split_length(L, int(b.max())) if b.size else None
    if D is None:
        return np.fft.rfft(x, axis=-1)[..., b]
    Q, lo, hi = L // D, int(b.min()), int(b.max())
    # subsequence q is x[q::Q]: rows of the (D, Q) reshape's transpose
    sub = np.swapaxes(x.reshape(x.shape[:-1] + (D, Q)), -1, -2)
    Y = np.fft.rfft(sub, axis=-1)[..., lo:hi + 1]  # (..., Q, K): the band's bins
    X = np.einsum("...qk,qk->...k", Y, _twiddles(L, Q, lo, hi))
    return X[..., b - lo]
