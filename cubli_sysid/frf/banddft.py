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

The estimator also needs each period's DFT at the lines (the period scatter, the ingest's
transient check, the detection lines). With ``Q`` dividing ``N``, a period is a block of
``N / Q`` samples of each subsequence, so :func:`period_record_bins` transforms the same
subsequences twice, block by block (the periods' bins) and whole (the record's bins):
one pass over the samples instead of the periods' FFTs and then the record's.
"""

from __future__ import annotations

import functools

import numpy as np

#: Below this record length the record's own FFT is used.
MIN_LENGTH = 4096

#: Samples of the subsequences :func:`period_record_bins` combines at a time (their
#: spectra at the wanted bins, a few MB at most).
BLOCK_SAMPLES = 1 << 18

#: Samples of the subsequences :func:`period_record_bins` transforms at a time: their
#: temporaries (transposed samples and whole FFTs, about 1 MB each) stay well below
#: the signal's own size, so the allocator reuses the memory they free instead of
#: returning it to the system and faulting it in again for the next block (with 2 MB
#: temporaries, about 0.3 s of system time of the 1.7 s of ``estimate --transient skip``
#: on the 647 MiB log of ``benchmarks/bench_estimate_hdf5.py``). The sums over the
#: subsequences stay grouped by :data:`BLOCK_SAMPLES`, so the results do not depend on it.
FFT_BLOCK_SAMPLES = 1 << 17


def _smooth(n: int, primes: tuple[int, ...] = (2, 3, 5, 7)) -> bool:
    """True if ``n`` has no prime factor but ``primes`` (a fast FFT length)."""
    for p in primes:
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


@functools.lru_cache(maxsize=32)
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


# ------------------------------------------------------- period spectra and record bins


@functools.lru_cache(maxsize=64)
def period_split(N: int, periods: int, record_periods: int, top_period: int,
                 top_record: int) -> int | None:
    """The decimation ``Q`` of :func:`period_record_bins`: a divisor of ``N`` such that a
    period's subsequences (length ``B = N / Q``) hold the period bins
    (``B // 2 >= top_period``) and the record's (length ``record_periods B``) hold the
    record bins, both fast FFT lengths; the smallest such ``B`` of at least
    ``4 top_period`` (fewer subsequences to combine), else the smallest; None if there is
    none up to ``N / 4``."""
    if N * periods < MIN_LENGTH:
        return None
    ok = [B for B in range(max(2 * int(top_period), 2), N // 4 + 1)
          if N % B == 0 and (record_periods * B) // 2 >= top_record and _smooth(B)
          and _smooth(record_periods * B, (2, 3, 5, 7, 11))]
    if not ok:
        return None
    wide = [B for B in ok if B >= 4 * top_period]
    return N // (wide[0] if wide else ok[0])


def period_record_bins(x: np.ndarray, N: int, period_bins: np.ndarray,
                       record_bins: np.ndarray, record_from: int = 0, period_from: int = 0,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The DFT of the periods ``period_from, ...`` of ``x`` at ``period_bins`` and of the
    record of periods ``record_from, ...`` at ``record_bins``, from one pass over the
    samples.

    With ``N = B Q`` and ``t = d Q + q``, the ``Q`` subsequences ``x[q::Q]`` are made once
    (one transposition of the samples). A period's DFT at bin ``k <= B / 2`` is
    ``sum_q exp(-2 pi j k q / N) Y_pq[k]``, ``Y_pq`` the real FFT of period ``p``'s part of
    subsequence ``q`` (length ``B``); the record's (``L = P_r N`` samples) at bin
    ``m <= P_r B / 2`` is ``sum_q exp(-2 pi j m q / L) Y_q[m]``, ``Y_q`` the real FFT of
    subsequence ``q`` over the record (length ``P_r B``, the module docstring's
    decomposition). Both need short FFTs only: the period bins lie in a low band, and the
    record bins (the local polynomial method's excited bins and their neighbours) in the
    band of the same lines times ``P_r``.

    Parameters
    ----------
    x : ndarray, shape (..., P N), real
        Whole periods.
    N : int
        Samples per period.
    period_bins : ndarray of int, shape (K,)
        Bins ``0 <= k <= N // 2`` of one period.
    record_bins : ndarray of int, any shape
        Bins ``0 <= m <= L // 2`` of the record of periods ``record_from`` to ``P - 1``.
    record_from : int
        First period of the record.
    period_from : int
        First period whose spectrum is returned (the earlier ones are not transformed).

    Returns
    -------
    Xp : ndarray, shape (..., P - period_from, K), complex
        ``numpy.fft.rfft(x.reshape(..., P, N), axis=-1)[..., period_from:, period_bins]``.
    Xr : ndarray, shape ``x.shape[:-1] + record_bins.shape``, complex
        ``numpy.fft.rfft(x[..., record_from * N:], axis=-1)[..., record_bins]``.
    Both equal those FFTs to rounding (``tests/test_perf_paths.py``).
    """
    x = np.asarray(x, dtype=float)
    kb = np.asarray(period_bins, dtype=np.int64).reshape(-1)
    mb = np.asarray(record_bins, dtype=np.int64)
    lead, L = x.shape[:-1], x.shape[-1]
    P = L // N
    if P * N != L or not 0 <= record_from < P or not 0 <= period_from < P:
        raise ValueError(f"{L} samples are not whole periods of {N} from period "
                         f"{max(record_from, period_from)}")
    Pr, Pp = P - record_from, P - period_from
    Q = period_split(N, P, Pr, int(kb.max(initial=0)), int(mb.max(initial=0)))
    if Q is None or not kb.size or not mb.size:
        # (all the periods in one FFT call: the values do not depend on period_from)
        Xp = np.fft.rfft(x.reshape(lead + (P, N)), axis=-1)[..., period_from:, kb]
        return Xp, dft_bins(x[..., record_from * N:], mb)
    B = N // Q
    klo, khi, lo, hi = int(kb.min()), int(kb.max()), int(mb.min()), int(mb.max())
    twp = _twiddles(N, Q, klo, khi)  # (Q, K): a period's twiddles
    twr = _twiddles(Pr * N, Q, lo, hi)  # (Q, M)
    Xp = np.zeros(lead + (Pp, khi - klo + 1), dtype=complex)
    Xr = np.zeros(lead + (hi - lo + 1,), dtype=complex)
    sub = x.reshape(lead + (P * B, Q))
    per_q = max(L * int(np.prod(lead)) // Q, 1)  # samples of one subsequence (all rows)
    step = max(1, min(Q, BLOCK_SAMPLES // per_q))
    fft_step = max(1, min(step, FFT_BLOCK_SAMPLES // per_q))
    Yp = np.empty(lead + (min(step, Q), Pp, khi - klo + 1), dtype=complex)
    Y = np.empty(lead + (min(step, Q), hi - lo + 1), dtype=complex)
    for q0 in range(0, Q, step):  # a block of subsequences at a time (cache, memory)
        q1 = min(Q, q0 + step)
        for a in range(q0, q1, fft_step):  # transformed a few subsequences at a time
            b = min(q1, a + fft_step)
            # G[..., q, d] = x[..., d Q + q] for a <= q < b, contiguous along d
            G = np.ascontiguousarray(np.swapaxes(sub[..., a:b], -1, -2))
            Gp = G[..., period_from * B:]
            Yp[..., a - q0:b - q0, :, :] = np.fft.rfft(
                Gp.reshape(Gp.shape[:-1] + (Pp, B)), axis=-1)[..., klo:khi + 1]
            Y[..., a - q0:b - q0, :] = np.fft.rfft(G[..., record_from * B:],
                                                   axis=-1)[..., lo:hi + 1]
        Xp += np.einsum("...qpk,qk->...pk", Yp[..., :q1 - q0, :, :], twp[q0:q1])
        Xr += np.einsum("...qk,qk->...k", Y[..., :q1 - q0, :], twr[q0:q1])
    return Xp[..., kb - klo], Xr[..., mb - lo]
