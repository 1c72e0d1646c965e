"""Placing logged messages on the sample grid (drops, duplicates, jitter)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.mcap_common import RawSignal, unique_sorted

# --------------------------------------------------------------------------- time base


@dataclass
class Segment:
    """A stretch of log on one sample grid.

    Attributes
    ----------
    signals : dict of str to ndarray
        Equal-length arrays on the grid.
    t0 : float
        Time of sample 0 [s] (the log's clock).
    source : str
        File name(s) it came from.
    """

    signals: dict[str, np.ndarray]
    t0: float
    source: str

    @property
    def length(self) -> int:
        """Samples in the segment."""
        return len(next(iter(self.signals.values())))


#: Samples per piece of the vectorised sums over a whole log (bounded temporaries).
PIECE = 1 << 16


def _circ_phase(times: Iterable[np.ndarray | int], T: float) -> float:
    """Circular mean of ``t mod T`` over the arrays ``times`` (grid phase of stamped
    samples) [s], summed piece by piece (no complex array of the whole log); ``times`` may
    be a generator (one array at a time). An int in ``times`` stands for the same times as
    its earlier array number that int: that array's piece sums are added again, in the
    same order (the same sum as transforming its copy)."""
    z, n = 0j, 0
    sums: list[tuple[list, int]] = []
    for t in times:
        if isinstance(t, (int, np.integer)):
            got = sums[int(t)]
        else:
            got = ([np.exp((2j * np.pi / T) * t[a:a + PIECE]).sum()
                    for a in range(0, t.size, PIECE)], t.size)
        sums.append(got)
        for piece in got[0]:
            z += piece
        n += got[1]
    return float(np.angle(z / max(n, 1)) / (2 * np.pi) * T) % T


def _headerless_phase(times: list[np.ndarray], T: float) -> float:
    """Grid phase for receive times: the one that puts consecutive messages on consecutive
    instants as often as possible.

    For consecutive receive times ``a < b`` of one topic (each at or after its sample
    instant, within one period), ``floor((t - phi)/T)`` steps by exactly one iff the grid
    phase ``phi`` (mod T) lies in the arc ``(a, b]`` when ``b - a < T``, or outside the arc
    ``(a, b - T]`` when ``T <= b - a < 2T``. The phase covered by most "good" arcs is found
    by a sweep over the arc ends (vectorised, ``O(n log n)``); among equivalent phases the
    one making the smallest receive delay zero is returned.
    """
    s_good, l_good, s_bad, l_bad = [], [], [], []
    for t in times:
        t = np.sort(t)
        a, dt = t[:-1], np.diff(t)
        m1 = dt < T
        m2 = (dt >= T) & (dt < 2 * T)
        s_good.append(a[m1] % T)
        l_good.append(dt[m1])
        s_bad.append(a[m2] % T)
        l_bad.append(dt[m2] - T)
    sg, lg = np.concatenate(s_good), np.concatenate(l_good)
    sb, lb = np.concatenate(s_bad), np.concatenate(l_bad)

    def cover(s0: np.ndarray, ln: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Arcs (s, s + l] on the circle [0, T) covering each x."""
        ss, ee = np.sort(s0), np.sort(s0 + ln)
        c = np.zeros(x.shape, dtype=np.int64)
        for y in (x, x + T):
            c += np.searchsorted(ss, y, side="left") - np.searchsorted(ee, y, side="left")
        return c

    ends = np.concatenate([(sg + lg) % T, (sb + lb) % T, sg, sb])
    if ends.size == 0:
        return float(np.concatenate(times).min() % T)
    cand = np.unique(ends)
    bad = (sg.size - cover(sg, lg, cand)) + cover(sb, lb, cand)
    x = float(cand[int(np.argmin(bad))])
    allt = np.concatenate(times)
    e = (allt - x) - np.floor((allt - x) / T + 1e-7) * T
    return float((x + e.min()) % T)


def _times_since_start(phase: float, lo: int, T: float):  # noqa: ANN202
    def t_of(idx: np.ndarray) -> list[float]:
        return [round(float(phase + (lo + i) * T), 6) for i in idx[:10]]

    return t_of


def place_on_grid(
    raw: Mapping[str, RawSignal],
    fs: float,
    max_dropped: int = 0,
    gap: float | None = None,
    source: str = "log",
) -> tuple[list[Segment], dict]:
    """Put logged samples on the ``fs`` grid, split at logging pauses, repair or refuse drops.

    Parameters
    ----------
    raw : mapping of signal to RawSignal
    fs : float
        Sample rate of the design [Hz].
    max_dropped : int
        Bad samples (dropped, or duplicated with different values) tolerated per signal;
        they are linearly interpolated. More raise CubliError.
    gap : float, optional
        A pause without any message longer than this [s] starts a new segment
        (default 25 sample periods).
    source : str
        Name for messages.

    Returns
    -------
    segments : list of Segment
    facts : dict
        ``dropped``/``duplicates`` (count and times per signal), ``jitter`` of headerless
        signals [s], ``segments`` (start time and length).
    """
    T = 1.0 / fs
    gap = 25 * T if gap is None else float(gap)
    names = list(raw)
    _check_signals(raw, fs, source)
    log = _SortedLog.of(raw)
    segments: list[Segment] = []
    facts: dict = {"dropped": {}, "duplicates": {}, "jitter": {}, "segments": [],
                   "trimmed": {}}
    for a, b in _pause_edges(log, gap):
        spans = {s: log.span(s, a, b) for s in names}
        if any(i1 <= i0 for i0, i1 in spans.values()):
            missing = [s for s in names if spans[s][1] <= spans[s][0]][0]
            facts.setdefault("skipped_segments", []).append(
                {"t": float(a + log.t_ref * 1e-9), "missing": missing})
            continue
        phase, lo, hi = _segment_grid(log, spans, T)
        if hi - lo < 1:
            for s in names:  # (the receive delays of a too short stretch count too)
                if log.raw[s].headerless:
                    _grid_index(log.times(s, spans[s]), phase, T, True, facts["jitter"], s)
            continue
        t_of = _times_since_start(phase, lo, T)
        seg_sig: dict[str, np.ndarray] = {}
        for s in names:  # signal by signal: one signal's temporaries at a time
            binned = _Binned.of(_segment_index(log, s, spans[s], phase, T, facts["jitter"]),
                                log.values(s, spans[s]), lo, hi)
            if binned.trimmed:
                facts["trimmed"][s] = facts["trimmed"].get(s, 0) + binned.trimmed
            _record_bad_samples(facts, s, binned, t_of)
            _check_tolerance(facts, s, raw[s].topic, max_dropped, source)
            if binned.count is not None and not binned.count.any():
                raise CubliError(f"{source}: signal {s} (topic {raw[s].topic}) has no sample "
                                 f"in the {hi - lo + 1} instants from t = {t_of([0])[0]:.3f} s "
                                 "after the log start where every signal was logged: "
                                 "nothing to interpolate from")
            seg_sig[s] = binned.repaired()
            del binned
        t0 = float(phase + lo * T + log.t_ref * 1e-9)
        seg_source = _segment_source(raw[names[0]], log.file_index(names[0], spans[names[0]]),
                                     source)
        segments.append(Segment(seg_sig, t0, seg_source))
        facts["segments"].append({"t0": t0, "samples": hi - lo + 1, "source": seg_source})
    for _s, j in facts["jitter"].items():
        j["mean"] = j.pop("sum") / max(j.pop("count"), 1)
    if not segments:
        raise CubliError(f"{source}: no stretch of log where all signals "
                         f"({', '.join(names)}) were recorded together")
    return segments, facts


def _check_signals(raw: Mapping[str, RawSignal], fs: float, source: str) -> None:
    """Refuse empty or non-finite signals and signals logged at a rate other than ``fs``."""
    names = list(raw)
    for s in names:
        r = raw[s]
        if r.values.size == 0:
            raise CubliError(f"{source}: signal {s} (topic {r.topic}) has no samples")
        if not np.isfinite(r.values).all():
            bad = ~np.isfinite(r.values)
            raise CubliError(f"{source}: signal {s} (topic {r.topic}, field {r.field!r}): "
                             f"{int(bad.sum())} NaN/inf sample(s), first at "
                             f"{(r.t_ns[bad][0] - r.t_ns.min()) * 1e-9:.3f} s after its first "
                             "sample")
    for i, s in enumerate(names):  # another rate would otherwise show as drops or duplicates
        t = raw[s].t_ns
        if any(np.array_equal(t, raw[u].t_ns) for u in names[:i]):
            continue  # the same stamps as a signal checked already: the same rate
        if t.size > 1 and bool(np.all(t[1:] >= t[:-1])):  # in order: no sorted copy
            d = np.diff(t)
            dt = d[d != 0] * 1e-9  # (the steps between distinct times, as below)
            del d
        else:
            dt = np.diff(unique_sorted(t)) * 1e-9
        if dt.size >= 8:
            med = float(np.median(dt))
            if abs(med * fs - 1.0) > 0.02:
                raise CubliError(
                    f"{source}: signal {s} (topic {raw[s].topic}) is sampled every "
                    f"{1e3 * med:.3f} ms ({1 / med:.4g} Hz) but the design's fs is {fs:g} Hz; "
                    "wrong design file or logging rate?")


@dataclass(frozen=True)
class _SortedLog:
    """Every signal's samples in time order, times counted from the log's first message.

    ``t_ref`` [ns] is the earliest message. The times [s] since then
    (``(t_ns - t_ref) * 1e-9``) are computed again for each use, one signal at a time
    (:meth:`times`), so no float copy of every signal is held at once; ``order[s]`` is the
    stable sort of signal ``s`` by those times (None when it is in order already, the
    usual case: then nothing is copied).
    """

    raw: Mapping[str, RawSignal]
    t_ref: int
    order: dict[str, np.ndarray | None]

    @classmethod
    def of(cls, raw: Mapping[str, RawSignal]) -> _SortedLog:
        """Sort each signal of ``raw`` by time (stable, so duplicates keep their order)."""
        t_ref = min(int(raw[s].t_ns.min()) for s in raw)
        order: dict[str, np.ndarray | None] = {}
        for s in raw:
            t = raw[s].t_ns  # (stamps in order: their times [s] are, monotone in them)
            if t.size < 2 or bool(np.all(t[1:] >= t[:-1])):
                order[s] = None
                continue
            tt = (t - t_ref) * 1e-9
            in_order = bool(np.all(tt[1:] >= tt[:-1]))
            order[s] = None if in_order else np.argsort(tt, kind="stable")
        return cls(raw, t_ref, order)

    def _sorted(self, a: np.ndarray | None, s: str, span: tuple[int, int] | None
                ) -> np.ndarray | None:
        o = self.order[s]
        if a is None or o is None:
            return a if a is None or span is None else a[span[0]:span[1]]
        return a[o if span is None else o[span[0]:span[1]]]

    def times(self, s: str, span: tuple[int, int] | None = None) -> np.ndarray:
        """Times [s] of signal ``s`` in order (samples ``span[0]:span[1]`` of them; the
        stamps are picked, then converted: the same numbers as converting all first)."""
        return (self._sorted(self.raw[s].t_ns, s, span) - self.t_ref) * 1e-9

    def values(self, s: str, span: tuple[int, int] | None = None) -> np.ndarray:
        """Values of signal ``s`` in time order (a view when in order)."""
        return self._sorted(self.raw[s].values, s, span)

    def file_index(self, s: str, span: tuple[int, int] | None = None) -> np.ndarray | None:
        """File index of each sample of ``s`` in time order (None for a single file)."""
        return self._sorted(self.raw[s].file_index, s, span)

    def time_at(self, s: str, idx: Sequence[int]) -> np.ndarray:
        """Times [s] of the samples ``idx`` (positions in time order) of signal ``s``: the
        elements ``idx`` of :meth:`times`, computed alone."""
        o = self.order[s]
        at = np.asarray(idx, dtype=np.intp)
        return (self.raw[s].t_ns[at if o is None else o[at]] - self.t_ref) * 1e-9

    def same_times(self, s: str, u: str, span_s: tuple[int, int], span_u: tuple[int, int]
                   ) -> bool:
        """Whether samples ``span_s`` of ``s`` and ``span_u`` of ``u`` have the same times
        (equal stamps in time order: :meth:`times` gives them the same numbers)."""
        if span_s[1] - span_s[0] != span_u[1] - span_u[0]:
            return False
        a, b = (self._sorted(self.raw[x].t_ns, x, sp) for x, sp in ((s, span_s), (u, span_u)))
        return bool(np.array_equal(a, b))

    def span(self, s: str, a: float, b: float) -> tuple[int, int]:
        """The samples of ``s`` (in time order) with ``a < t <= b``: ``(i0, i1)``."""
        n = self.raw[s].t_ns.size
        if n:
            first, last = self.time_at(s, (0, n - 1))
            if a < first and last <= b:
                return 0, n  # all of them (one segment: the usual case)
        tt = self.times(s)
        return int(np.searchsorted(tt, a, side="right")), \
            int(np.searchsorted(tt, b, side="right"))


def _pause_edges(log: _SortedLog, gap: float) -> list[tuple[float, float]]:
    """Time intervals ``(a, b]`` [s] between logging pauses longer than ``gap`` [s].

    A pause is a stretch without a message of any signal: the intersection of every
    signal's own silences longer than ``gap`` (a sweep over their ends, signal by signal;
    no pooled array of all times), kept where it is longer than ``gap``."""
    starts, ends = [], []
    first, last = np.inf, -np.inf
    for s in log.raw:
        tt = log.times(s)
        if tt.size == 0:
            continue
        first, last = min(first, float(tt[0])), max(last, float(tt[-1]))
        k = np.flatnonzero(tt[1:] - tt[:-1] > gap)
        starts += [np.array([-np.inf]), tt[k], tt[-1:]]
        ends += [tt[:1], tt[k + 1], np.array([np.inf])]
    nsig = len(starts) // 3
    pauses = np.empty(0)
    if nsig:
        at = np.concatenate(starts + ends)
        step = np.concatenate([np.ones(sum(a.size for a in starts), np.int64),
                               -np.ones(sum(a.size for a in ends), np.int64)])
        o = np.lexsort((step, at))  # at a tie, a silence ends before the next one starts
        at, cover = at[o], np.cumsum(step[o])
        k = np.flatnonzero(cover[:-1] == nsig)  # every signal silent from at[k] to at[k+1]
        lo, hi = at[k], at[k + 1]
        ok = np.isfinite(lo) & np.isfinite(hi)
        lo, hi = lo[ok], hi[ok]
        pauses = lo[hi - lo > gap]
    edges = np.concatenate([[first - 1.0], pauses + gap / 2, [last + 1.0]])
    return list(zip(edges[:-1], edges[1:], strict=True))


def _segment_grid(log: _SortedLog, spans: dict[str, tuple[int, int]], T: float
                  ) -> tuple[float, int, int]:
    """Grid phase [s] of a segment and its first and last grid index (those every signal
    reaches): header stamps give the phase (their circular mean), receive times only
    when no signal has a header stamp (:func:`_headerless_phase`)."""
    names = list(spans)
    stamped = [s for s in names if not log.raw[s].headerless]
    if stamped:  # one signal's times at a time; stamps equal to an earlier's not again
        phase = _circ_phase(_stamped_times(log, stamped, spans), T)
    else:
        phase = _headerless_phase([log.times(s, spans[s]) for s in names], T)
    lo, hi = -(1 << 62), 1 << 62
    for s in names:  # the grid index only grows with the time: its ends are those of t
        t = log.time_at(s, (spans[s][0], spans[s][1] - 1))
        ends = _grid_index(t, phase, T, log.raw[s].headerless)
        lo, hi = max(lo, int(ends[0])), min(hi, int(ends[1]))
    return phase, lo, hi


def _stamped_times(log: _SortedLog, names: list[str], spans: dict[str, tuple[int, int]]
                   ) -> Iterator[np.ndarray | int]:
    """The times of each signal ``names`` over its span (:meth:`_SortedLog.times`), one at
    a time; for a signal with the same stamps as an earlier one, that one's number."""
    for i, s in enumerate(names):
        same = next((j for j, u in enumerate(names[:i])
                     if log.same_times(s, u, spans[s], spans[u])), None)
        yield log.times(s, spans[s]) if same is None else same


def _segment_index(log: _SortedLog, s: str, span: tuple[int, int], phase: float, T: float,
                   jitter: dict) -> np.ndarray:
    """Grid index of each sample ``span`` of signal ``s`` (:func:`_grid_index`); for header
    stamps computed piece by piece (no float array of the signal's times)."""
    if log.raw[s].headerless:  # (the jitter's sums are over the whole stretch)
        return _grid_index(log.times(s, span), phase, T, True, jitter, s)
    i0, i1 = span
    n = np.empty(i1 - i0, np.int64)
    for a in range(i0, i1, PIECE):
        b = min(a + PIECE, i1)
        n[a - i0:b - i0] = _grid_index(log.times(s, (a, b)), phase, T, False)
    return n


def _grid_index(ts: np.ndarray, phase: float, T: float, headerless: bool,
                jitter: dict | None = None, s: str = "") -> np.ndarray:
    """Grid index of each time ``ts`` [s] (in order); adds to the ``jitter`` facts.

    Header stamps are rounded to the nearest instant; receive times (headerless) are
    floored, their delay after the instant recorded as jitter (when ``jitter`` is given).
    """
    x = ts - phase
    x /= T
    if headerless:
        x += 1e-7
        n = np.floor(x, out=x).astype(np.int64)
    else:
        n = np.round(x, out=x).astype(np.int64)
    del x
    if headerless and jitter is not None:
        delay = ts - (phase + n * T)
        j = jitter.setdefault(s, {"min": np.inf, "max": -np.inf, "sum": 0.0, "count": 0})
        j["min"] = min(j["min"], float(delay.min()))
        j["max"] = max(j["max"], float(delay.max()))
        j["sum"] += float(delay.sum())
        j["count"] += int(delay.size)
    return n

@dataclass(frozen=True)
class _Binned:
    """One signal's samples put on a segment's grid ``lo..hi``, before any repair.

    ``x`` holds the last value at each instant (NaN where none arrived), ``count`` the
    messages per instant; ``dup``, ``conflict`` and ``drop`` are instants with several
    messages, with several differing values and with none; ``trimmed`` counts the
    samples outside ``lo..hi``.
    """

    x: np.ndarray
    count: np.ndarray | None
    dup: np.ndarray
    conflict: np.ndarray
    drop: np.ndarray
    trimmed: int

    @classmethod
    def of(cls, n: np.ndarray, values: np.ndarray, lo: int, hi: int) -> _Binned:
        """Bin samples with grid indices ``n`` (non-decreasing, as the times they come
        from; shifted in place) onto ``lo..hi``. ``count`` is None when every instant got
        exactly one message (nothing to repair or report)."""
        L = hi - lo + 1
        i0 = int(np.searchsorted(n, lo, side="left"))  # those kept: one run
        i1 = int(np.searchsorted(n, hi, side="right"))
        trimmed = n.size - (i1 - i0)
        k = n[i0:i1]
        k -= lo
        v = values[i0:i1]
        none = np.empty(0, np.intp)
        if k.size == L and (L == 0 or (k[0] == 0 and k[-1] == L - 1)) \
                and not np.any(k[1:] == k[:-1]):  # L distinct indices of 0..L-1, in order
            del k, n  # (freed before the copy when the caller holds no reference)
            return cls(np.array(v, dtype=np.float64), None, none, none, none, trimmed)
        cnt = np.bincount(k, minlength=L)
        x = np.full(L, np.nan)
        x[k] = v  # the last of duplicates wins
        dup = np.flatnonzero(cnt > 1)
        conflict = none
        if dup.size:
            first = np.full(L, np.nan)
            first[k[::-1]] = v[::-1]  # the first wins
            conflict = dup[first[dup] != x[dup]]
        drop = np.flatnonzero(cnt == 0)
        return cls(x, cnt, dup, conflict, drop, trimmed)

    def repaired(self) -> np.ndarray:
        """``x`` with the dropped instants linearly interpolated (``x`` itself if none)."""
        x = self.x
        if self.drop.size:
            good = np.flatnonzero(self.count > 0)
            x[self.drop] = np.interp(self.drop, good, x[good])
        return x


def _record_bad_samples(facts: dict, s: str, binned: _Binned,
                        t_of: Callable[[np.ndarray], list[float]]) -> None:
    """Add a segment's duplicates and drops of signal ``s`` to the ``facts``."""
    if binned.dup.size:
        d = facts["duplicates"].setdefault(s, {"count": 0, "conflicting": 0, "times": []})
        d["count"] += int((binned.count[binned.dup] - 1).sum())
        d["conflicting"] += int(binned.conflict.size)
        d["times"] += t_of(binned.dup)
    if binned.drop.size:
        d = facts["dropped"].setdefault(s, {"count": 0, "times": []})
        d["count"] += int(binned.drop.size)
        d["times"] += t_of(binned.drop)


def _check_tolerance(facts: dict, s: str, topic: str, max_dropped: int, source: str) -> None:
    """Raise if signal ``s`` has more dropped + conflicting samples so far than tolerated."""
    nbad = (facts["dropped"].get(s, {}).get("count", 0)
            + facts["duplicates"].get(s, {}).get("conflicting", 0))
    if nbad > max_dropped:
        times = (facts["dropped"].get(s, {}).get("times", [])
                 + facts["duplicates"].get(s, {}).get("times", []))
        tl = ", ".join(f"{t:.3f}" for t in sorted(times)[:5])
        raise CubliError(
            f"{source}: signal {s} (topic {topic}): "
            f"{facts['dropped'].get(s, {}).get('count', 0)} dropped and "
            f"{facts['duplicates'].get(s, {}).get('conflicting', 0)} conflicting "
            f"duplicate sample(s) at t = {tl} s after the log start; the tolerance "
            f"is {max_dropped} "
            "(--max-dropped)")


def _segment_source(r: RawSignal, fidx: np.ndarray | None, source: str) -> str:
    """The file name(s) a segment's samples of signal ``r`` (file indices ``fidx``) came
    from."""
    if fidx is not None and r.files:  # (of one file: index 0, no pass over the samples)
        used = [0] if len(r.files) == 1 and fidx.size else np.unique(fidx)
        return ", ".join(r.files[i] for i in used)
    return source
