"""Finding the design's realizations in a log; residual-transient check."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.io.grid import Segment

#: Normalised cross-correlation below which a reference does not match the design.
MATCH_THRESHOLD = 0.95


#: Correlations closer than this are a tie (the earlier segment is used).
TIE = 1e-9


#: Relative gain error of the logged reference that triggers a warning.
GAIN_TOLERANCE = 0.02


#: Residual-transient statistic above which a warning is given (1 when stationary).
TRANSIENT_THRESHOLD = 3.0


# --------------------------------------------------------------------------- segmentation


@dataclass(frozen=True)
class Match:
    """Where a design realization was found."""

    realization: int
    segment: int
    start: int
    match: float
    gain: float
    t_start: float | None
    source: str

    def as_dict(self) -> dict:
        """JSON-friendly form."""
        return {"realization": self.realization, "segment": self.segment,
                "start_sample": self.start, "match": self.match, "gain": self.gain,
                "t_start": self.t_start, "source": self.source}


def fft_length(n: int) -> int:
    """The smallest ``m >= n`` whose prime factors are 2, 3 and 5 (fast FFT lengths)."""
    best = 1 << max(int(n - 1).bit_length(), 0)
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def correlate_valid(x: np.ndarray, tmpl: np.ndarray, memo: dict | None = None
                    ) -> np.ndarray:
    """``c[k] = sum_j x[k + j] tmpl[j]`` for ``k = 0 .. x.size - tmpl.size`` (the "valid"
    cross-correlation, as ``numpy.correlate(x, tmpl, "valid")``), by FFT: one circular
    correlation of a fast length ``>= x.size``, whose first ``x.size - tmpl.size + 1``
    values never wrap around. ``memo`` (a dict kept by the caller for one ``x``) keeps the
    FFT of ``x`` for the next template."""
    n = fft_length(x.size)
    memo = {} if memo is None else memo
    if "X" not in memo:
        memo["X"] = np.fft.rfft(x, n)
    # (an explicit product into a new array: ``X * conj(...)`` could be evaluated in place
    # in the conjugate's buffer, by a loop that rounds differently)
    c = np.fft.irfft(np.multiply(memo["X"], np.conj(np.fft.rfft(tmpl, n))), n)
    return c[:x.size - tmpl.size + 1]


def _ncc(x: np.ndarray, tmpl: np.ndarray, memo: dict | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cross-correlation and least-squares gain of ``tmpl`` at every offset;
    ``memo`` (a dict per ``x``) keeps what depends on ``x`` alone for the next template."""
    L = tmpl.size
    memo = {} if memo is None else memo
    c = correlate_valid(x, tmpl, memo)
    if "cs" not in memo:
        memo["cs"] = np.concatenate([[0.0], np.cumsum(x * x)])
    cs = memo["cs"]
    e_win = cs[L:] - cs[:-L]
    e_t = float(tmpl @ tmpl)
    with np.errstate(divide="ignore", invalid="ignore"):
        ncc = np.where(e_win > 0, c / np.sqrt(np.maximum(e_win, 1e-300) * e_t), 0.0)
    return ncc, c / e_t


def _incomplete(segments: Sequence[Segment], design: Design, reference: str, i: int,
                threshold: float) -> None:
    """Raise a 'too few periods' error if realization ``i`` starts somewhere but is cut."""
    N = design.samples_per_period
    first = design.r_full(i)[:N]
    for seg in segments:
        x = seg.signals[reference]
        if x.size < N:
            continue
        ncc, _ = _ncc(x, first)
        hit = np.flatnonzero(ncc >= threshold)
        if not hit.size:
            continue
        # runs of consecutive matching periods (hits N apart, +-1 sample): a realization
        # is a run; one shorter than the design's periods was cut (log end, or the next
        # realization started early)
        step = np.diff(hit)
        cont = np.abs(step - N) <= 1
        starts = np.concatenate([[0], np.flatnonzero(~cont & (step > 1)) + 1])
        found = None
        for a in starts:
            b = a
            while b + 1 < hit.size and (abs(int(hit[b + 1] - hit[b]) - N) <= 1
                                        or hit[b + 1] - hit[b] <= 1):
                b += 1
            k0, k1 = int(hit[a]), int(hit[b])
            periods = round((k1 - k0) / N) + 1
            have = seg.length - k0 if k1 + 2 * N > seg.length else periods * N
            if have < design.samples_per_realization:
                found = (k0, have)
                break
        if found is not None:
            k, have = found
            where = (f"t = {seg.t0 + k / design.fs:.3f} s" if np.isfinite(seg.t0)
                     else f"sample {k}")
            raise CubliError(
                f"signal {reference}: design realization {i} starts at {where} in "
                f"{seg.source} but only {have} of its {design.samples_per_realization} "
                f"samples ({have / N:.2f} of {design.transient_periods} transient + "
                f"{design.periods} periods) were logged: too few periods")


def _warn_extra_periods(x: np.ndarray, start: int, design: Design, i: int, reference: str,
                        source: str, threshold: float) -> None:
    """Warn when the log plays realization ``i`` for a whole period more than the design
    says, just before or after the matched stretch: the design's periods (or transient
    periods) then differ from the experiment's, and the start found is one of several."""
    N = design.samples_per_period
    per = design.r()[i]
    for lo, where in ((start - N, "before"), (start + design.samples_per_realization, "after")):
        if lo < 0 or lo + N > x.size:
            continue
        w = x[lo:lo + N]
        den = float(np.sqrt(np.dot(w, w) * np.dot(per, per)))
        if den > 0 and float(np.dot(w, per)) / den >= threshold:
            warnings.warn(
                f"signal {reference}: {source} plays design realization {i} for at least "
                f"one more period {where} the {design.transient_periods} + {design.periods} "
                "periods of the design: is it the design of this experiment? (its start is "
                "then ambiguous by whole periods)", CubliWarning, stacklevel=3)
            return


def find_realizations(
    segments: Sequence[Segment],
    design: Design,
    reference: str = "r",
    threshold: float = MATCH_THRESHOLD,
    order: Sequence[int] | str | None = None,
    starts: Sequence[float] | None = None,
) -> list[Match]:
    """Locate every design realization in the segments by matching the logged reference.

    Parameters
    ----------
    order : ``"file"`` or sequence of int, optional
        The realizations were recorded one after the other in this order (``"file"``:
        design order): the log's matching stretches, in time order, are assigned to them.
        For logs where realizations share a reference waveform.
    starts : sequence of float, optional
        Start of each design realization (its first transient sample), in design order:
        seconds on the log's clock (as printed, ``t = ... s``), or the sample index in a
        segment without clock (experiment files).

    Returns
    -------
    list of Match
        One per design realization, in design order.

    Raises
    ------
    CubliError
        A realization that matches nowhere (best correlation below ``threshold``), or two
        realizations found overlapping (the message says how to give the order or starts).
    """
    if starts is not None:
        return _at_starts(segments, design, reference, threshold, starts)
    if order is not None:
        return _in_order(segments, design, reference, threshold, order)
    R = design.realizations
    out: list[Match] = []
    L = design.samples_per_realization
    memos: list[dict] = [{} for _ in segments]  # each log's FFT, for every realization
    for i in range(R):
        tmpl = design.r_full(i)
        best: tuple[float, int, int, float] | None = None
        nccs: dict[int, np.ndarray] = {}
        for si, seg in enumerate(segments):
            x = seg.signals[reference]
            if x.size < tmpl.size:
                continue
            ncc, gain = _ncc(x, tmpl, memos[si])
            nccs[si] = ncc
            k = int(np.argmax(ncc))
            # a later segment must match better beyond rounding (ties: the earlier one)
            if best is None or ncc[k] > best[0] + TIE:
                best = (float(ncc[k]), si, k, float(gain[k]))
        m, si, k, g = best if best is not None else (0.0, 0, 0, 0.0)
        if best is None or m < threshold:
            _incomplete(segments, design, reference, i, threshold)
        if best is None:
            raise CubliError(
                f"signal {reference}: no stretch of log is long enough for design "
                f"realization {i} ({tmpl.size} samples = {design.transient_periods} transient "
                f"+ {design.periods} periods; the longest has "
                f"{max(s.length for s in segments)} samples): too few periods")
        if m < threshold:
            seg = segments[si]
            raise CubliError(
                f"signal {reference}: the logged reference does not match design "
                f"realization {i} (best normalised correlation {m:.3f} at "
                f"t = {seg.t0 + k / design.fs:.3f} s in {seg.source}; need >= {threshold}); "
                "wrong design file, channel or scale?")
        seg = segments[si]
        t_start = round(seg.t0 + k / design.fs, 9) if np.isfinite(seg.t0) else None
        out.append(Match(i, si, k, m, g, t_start, seg.source))
        _warn_extra_periods(seg.signals[reference], k, design, i, reference, seg.source,
                            threshold)
        for sj, ncc in nccs.items():
            c = ncc.copy()
            if sj == si:
                c[max(k - L // 2, 0):k + L // 2] = 0.0
            if c.size and c.max() >= max(threshold, 0.95 * m):  # nearly as good a match
                warnings.warn(
                    f"signal {reference}: design realization {i} also matches in "
                    f"{segments[sj].source} (correlation {c.max():.3f}); using the best "
                    f"match in {seg.source}", CubliWarning, stacklevel=2)
    for a in out:
        for b in out:
            if a.realization < b.realization and a.segment == b.segment \
                    and abs(a.start - b.start) < L:
                found = _stretches(segments, design, reference, threshold)
                listed = ", ".join(_where(segments, design, si, k) for si, k in found[:12])
                raise CubliError(
                    f"signal {reference}: design realizations {a.realization} and "
                    f"{b.realization} were found overlapping in {segments[a.segment].source} "
                    f"(their references look alike); the log has {len(found)} matching "
                    f"stretch(es), starting at {listed or 'none'}: give "
                    "--realization-order file (recorded in design order), "
                    "--realization-order 1,0,... (the design realization of each stretch in "
                    "time order), or --starts with one start per design realization")
    return out


def _where(segments: Sequence[Segment], design: Design, si: int, k: int) -> str:
    seg = segments[si]
    return (f"{seg.t0 + k / design.fs:.3f}" if np.isfinite(seg.t0)
            else f"sample {k} of {seg.source}")


def _stretches(segments: Sequence[Segment], design: Design, reference: str,
               threshold: float) -> list[tuple[int, int]]:
    """(segment, start) of every stretch matching any design realization, in time order
    (peaks of the correlation; peaks of different realizations less than half a
    realization apart are one stretch)."""
    L = design.samples_per_realization
    out = []
    for si, seg in enumerate(segments):
        x = seg.signals[reference]
        if x.size < L:
            continue
        best = np.max([_ncc(x, design.r_full(i))[0] for i in range(design.realizations)],
                      axis=0)
        cand = np.flatnonzero(best >= threshold)
        while cand.size:
            k = int(cand[np.argmax(best[cand])])
            out.append((si, k))
            cand = cand[np.abs(cand - k) >= L // 2]
    return sorted(out)


def _match_at(segments: Sequence[Segment], design: Design, reference: str, i: int,
              si: int, k: int, threshold: float) -> Match:
    seg = segments[si]
    tmpl = design.r_full(i)
    x = seg.signals[reference]
    if k < 0 or k + tmpl.size > x.size:
        raise CubliError(f"signal {reference}: design realization {i} at "
                         f"{_where(segments, design, si, k)} runs past the end of "
                         f"{seg.source}: too few periods")
    w = x[k:k + tmpl.size]
    e_t, e_w = float(tmpl @ tmpl), float(w @ w)
    m = float(w @ tmpl) / np.sqrt(e_w * e_t) if e_w > 0 else 0.0
    if m < threshold:
        raise CubliError(f"signal {reference}: design realization {i} does not match at "
                         f"{_where(segments, design, si, k)} in {seg.source} (normalised "
                         f"correlation {m:.3f}; need >= {threshold})")
    t_start = round(seg.t0 + k / design.fs, 9) if np.isfinite(seg.t0) else None
    return Match(i, si, k, m, float(w @ tmpl) / e_t, t_start, seg.source)


def _in_order(segments: Sequence[Segment], design: Design, reference: str, threshold: float,
              order: Sequence[int] | str) -> list[Match]:
    R = design.realizations
    order = list(range(R)) if order == "file" else [int(i) for i in order]
    if sorted(order) != list(range(R)):
        raise CubliError(f"--realization-order {','.join(map(str, order))}: give each of the "
                         f"design's realizations 0..{R - 1} once")
    found = _stretches(segments, design, reference, threshold)
    if len(found) != R:
        raise CubliError(f"signal {reference}: {len(found)} stretch(es) of the log match the "
                         f"design, the design has {R} realizations; give --starts instead")
    out = [_match_at(segments, design, reference, i, si, k, threshold)
           for i, (si, k) in zip(order, found, strict=True)]
    return sorted(out, key=lambda m: m.realization)


def _at_starts(segments: Sequence[Segment], design: Design, reference: str, threshold: float,
               starts: Sequence[float]) -> list[Match]:
    if len(starts) != design.realizations:
        raise CubliError(f"--starts: {len(starts)} value(s), the design has "
                         f"{design.realizations} realizations (one start each, design order)")
    out = []
    for i, t in enumerate(starts):
        hit = None
        for si, seg in enumerate(segments):
            k = int(round((t - seg.t0) * design.fs)) if np.isfinite(seg.t0) else int(t)
            if 0 <= k < seg.length and (np.isfinite(seg.t0) or float(t).is_integer()):
                hit = (si, k)
                break
        if hit is None:
            raise CubliError(f"--starts: {t} is in no stretch of the log")
        out.append(_match_at(segments, design, reference, i, *hit, threshold))
    return out


# --------------------------------------------------------------------------- transient


def transient_check(design: Design, realization: Mapping[str, np.ndarray],
                    signals: Sequence[str]) -> dict[str, float]:
    """Residual-transient statistic of each signal of one realization (about 1 if none).

    At each excited line ``k``, with ``X_p`` the spectra of the kept periods (transient
    periods dropped), ``m`` the mean of periods 2..P and
    ``s^2 = sum_{p>=2} |X_p - m|^2 / (P-2)`` their scatter,
    ``z_k = |X_1 - m|^2 / ((1 + 1/(P-1)) s^2)`` is F(2, 2(P-2))-distributed when the
    first kept period is like the others (stationary noise, steady periodic response).
    The statistic is the median of ``z_k`` over the lines divided by the median of that
    F distribution, ``(P-2) (2^(1/(P-2)) - 1)``: about 1 without a transient, large with
    one. Normalising line by line makes it insensitive to coloured noise (the slow wheel
    rate). NaN when ``P < 3`` or the periods are identical.
    """
    from cubli_sysid.frf.estimator import period_spectra

    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    if P < 3:
        return {s: float("nan") for s in signals}
    X = period_spectra(np.stack([np.asarray(realization[s], dtype=float) for s in signals]),
                       N, design.lines, skip=Pt, periods=P)  # (ns, P, F)
    return transient_from_spectra(X, signals)


def transient_unchecked(design: Design) -> str | None:
    """Why the residual-transient check cannot be made (None if it can)."""
    if design.periods >= 3:
        return None
    return (f"residual transient not checked: the check compares the first kept period with "
            f"at least two others, and the design keeps P = {design.periods} period(s); "
            "more periods (or a transient period more) make sure")


def transient_from_spectra(X: np.ndarray, signals: Sequence[str]) -> dict[str, float]:
    """:func:`transient_check` from period spectra ``X`` of shape (ns, P, F).

    The statistic only uses magnitudes of differences between periods at each line, so
    spectra multiplied line by line by a unit phase (reference-aligned ones) give the same.
    """
    P = X.shape[1]
    out: dict[str, float] = {}
    if P < 3:
        return {s: float("nan") for s in signals}
    f_median = (P - 2) * (2.0 ** (1.0 / (P - 2)) - 1.0)
    m = X[:, 1:].mean(axis=1)
    s2 = np.sum(np.abs(X[:, 1:] - m[:, None]) ** 2, axis=1) / (P - 2)
    d2 = np.abs(X[:, 0] - m) ** 2
    scale = np.max(np.abs(m), axis=1, keepdims=True) ** 2
    ok = s2 > 1e-24 * np.maximum(scale, 1e-300)
    for i, s in enumerate(signals):
        if not ok[i].any():
            out[s] = float("nan")
            continue
        z = d2[i][ok[i]] / ((1 + 1 / (P - 1)) * s2[i][ok[i]])
        out[s] = float(np.median(z) / f_median)
    return out
