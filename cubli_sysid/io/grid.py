"""Placing logged messages on the sample grid (drops, duplicates, jitter)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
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


def _circ_phase(times: list[np.ndarray], T: float) -> float:
    """Circular mean of ``t mod T`` over the arrays ``times`` (grid phase of stamped
    samples) [s], summed piece by piece (no complex array of the whole log)."""
    z, n = 0j, 0
    for t in times:
        for a in range(0, t.size, PIECE):
            z += np.exp((2j * np.pi / T) * t[a:a + PIECE]).sum()
        n += t.size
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
    for a, b in _pause_edges(log.tt, gap):
        sel = {s: (log.tt[s] > a) & (log.tt[s] <= b) for s in names}
        if any(not m.any() for m in sel.values()):
            missing = [s for s in names if not sel[s].any()][0]
            facts.setdefault("skipped_segments", []).append(
                {"t": float(a + log.t_ref * 1e-9), "missing": missing})
            continue
        whole = {s: bool(sel[s].all()) for s in names}  # one segment: no copies
        ts = {s: log.tt[s] if whole[s] else log.tt[s][sel[s]] for s in names}
        vs = {s: log.vals[s] if whole[s] else log.vals[s][sel[s]] for s in names}
        phase, n = _grid_indices(raw, ts, T, facts["jitter"])
        lo = max(int(n[s].min()) for s in names)
        hi = min(int(n[s].max()) for s in names)
        if hi - lo < 1:
            continue
        t_of = _times_since_start(phase, lo, T)
        seg_sig: dict[str, np.ndarray] = {}
        for s in names:
            binned = _Binned.of(n[s], vs[s], lo, hi)
            if binned.trimmed:
                facts["trimmed"][s] = facts["trimmed"].get(s, 0) + binned.trimmed
            _record_bad_samples(facts, s, binned, t_of)
            _check_tolerance(facts, s, raw[s].topic, max_dropped, source)
            seg_sig[s] = binned.repaired()
        t0 = float(phase + lo * T + log.t_ref * 1e-9)
        seg_source = _segment_source(raw[names[0]], log.fidx[names[0]], sel[names[0]], source)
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
        bad = ~np.isfinite(r.values)
        if bad.any():
            raise CubliError(f"{source}: signal {s} (topic {r.topic}, field {r.field!r}): "
                             f"{int(bad.sum())} NaN/inf sample(s), first at "
                             f"{(r.t_ns[bad][0] - r.t_ns.min()) * 1e-9:.3f} s after its first "
                             "sample")
    for s in names:  # a log at another rate would otherwise show as drops or duplicates
        dt = np.diff(unique_sorted(raw[s].t_ns)) * 1e-9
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

    ``t_ref`` [ns] is the earliest message; ``tt[s]`` times [s] since then, ``vals[s]`` the
    values and ``fidx[s]`` the file index of each sample (None for a single file).
    """

    t_ref: int
    tt: dict[str, np.ndarray]
    vals: dict[str, np.ndarray]
    fidx: dict[str, np.ndarray | None]

    @classmethod
    def of(cls, raw: Mapping[str, RawSignal]) -> _SortedLog:
        """Sort each signal of ``raw`` by time (stable, so duplicates keep their order)."""
        names = list(raw)
        t_ref = min(int(raw[s].t_ns.min()) for s in names)
        tt = {s: (raw[s].t_ns - t_ref) * 1e-9 for s in names}
        vals, fidx = {}, {}
        for s in names:
            fi = raw[s].file_index
            if tt[s].size < 2 or bool(np.all(tt[s][1:] >= tt[s][:-1])):  # in order: as is
                vals[s], fidx[s] = raw[s].values, fi
                continue
            o = np.argsort(tt[s], kind="stable")
            tt[s] = tt[s][o]
            vals[s] = raw[s].values[o]
            fidx[s] = fi[o] if fi is not None else None
        return cls(t_ref, tt, vals, fidx)


def _pause_edges(tt: dict[str, np.ndarray], gap: float) -> list[tuple[float, float]]:
    """Time intervals ``(a, b]`` [s] between logging pauses longer than ``gap`` [s]."""
    pooled = np.concatenate(list(tt.values()))
    pooled.sort()  # in place
    n = pooled.size - 1  # differences, taken in pieces (no array of them all)
    breaks = np.concatenate([np.empty(0, np.int64)] + [
        np.flatnonzero(pooled[a + 1:min(a + PIECE, n) + 1] - pooled[a:min(a + PIECE, n)] > gap)
        + a for a in range(0, n, PIECE)])
    edges = np.concatenate([[pooled[0] - 1.0], pooled[breaks] + gap / 2, [pooled[-1] + 1.0]])
    return list(zip(edges[:-1], edges[1:], strict=True))


def _grid_indices(raw: Mapping[str, RawSignal], ts: dict[str, np.ndarray], T: float,
                  jitter: dict) -> tuple[float, dict[str, np.ndarray]]:
    """Grid phase [s] of a segment and each sample's grid index; adds to the ``jitter`` facts.

    Header stamps are rounded to the nearest instant; receive times (headerless) are
    floored, their delay after the instant recorded as jitter.
    """
    names = list(raw)
    stamped = [s for s in names if not raw[s].headerless]
    if stamped:
        phase = _circ_phase([ts[s] for s in stamped], T)
    else:
        phase = _headerless_phase([ts[s] for s in names], T)
    n: dict[str, np.ndarray] = {}
    for s in names:
        if raw[s].headerless:
            n[s] = np.floor((ts[s] - phase) / T + 1e-7).astype(np.int64)
            delay = ts[s] - (phase + n[s] * T)
            j = jitter.setdefault(s, {"min": np.inf, "max": -np.inf, "sum": 0.0, "count": 0})
            j["min"] = min(j["min"], float(delay.min()))
            j["max"] = max(j["max"], float(delay.max()))
            j["sum"] += float(delay.sum())
            j["count"] += int(delay.size)
        else:
            n[s] = np.round((ts[s] - phase) / T).astype(np.int64)
    return phase, n


@dataclass(frozen=True)
class _Binned:
    """One signal's samples put on a segment's grid ``lo..hi``, before any repair.

    ``x`` holds the last value at each instant (NaN where none arrived), ``count`` the
    messages per instant; ``dup``, ``conflict`` and ``drop`` are instants with several
    messages, with several differing values and with none; ``trimmed`` counts the
    samples outside ``lo..hi``.
    """

    x: np.ndarray
    count: np.ndarray
    dup: np.ndarray
    conflict: np.ndarray
    drop: np.ndarray
    trimmed: int

    @classmethod
    def of(cls, n: np.ndarray, values: np.ndarray, lo: int, hi: int) -> _Binned:
        """Bin samples with grid indices ``n`` onto ``lo..hi``."""
        L = hi - lo + 1
        keep = (n >= lo) & (n <= hi)
        trimmed = int((~keep).sum())
        k = n[keep] - lo
        v = values[keep]
        cnt = np.bincount(k, minlength=L)
        x = np.full(L, np.nan)
        x[k] = v  # the last of duplicates wins
        first = np.full(L, np.nan)
        first[k[::-1]] = v[::-1]  # the first wins
        dup = np.flatnonzero(cnt > 1)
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


def _segment_source(r: RawSignal, fidx: np.ndarray | None, sel: np.ndarray,
                    source: str) -> str:
    """The file name(s) a segment's samples ``sel`` of signal ``r`` came from."""
    if fidx is not None and r.files:
        used = np.unique(fidx[sel])
        return ", ".join(r.files[i] for i in used)
    return source
