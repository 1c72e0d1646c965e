"""From any log to an :class:`~cubli_sysid.io.hdf5.Experiment` (docs/estimate.md).

Accepted logs: experiment HDF5 files (``docs/simulator.md``), MCAP files (ROS 2 CDR or JSON),
rosbag2 directories, and foreign HDF5 files (MATLAB v7.3 ``.mat`` included) read through a
channel map. Several logs may be given; realizations may be split over them in any way.

The pipeline, all of it vectorised over samples:

1. **Extract** each signal of the channel map with its time stamps
   (:func:`cubli_sysid.io.mcap_read.read_signals`, :func:`read_foreign_hdf5`).
2. **Time base** (:func:`place_on_grid`): samples are put on the ``fs`` grid of the design.
   Stamped samples are rounded to the nearest grid instant; headerless samples (receive
   times, at or after their sample instant and within one sample period) are floored onto
   it, the grid phase being chosen so that no two receive times share an instant. Logging
   pauses longer than ``gap`` split the log into segments; inside a segment a missing
   instant is a dropped sample, two samples on one instant a duplicate. Up to
   ``max_dropped`` bad samples per signal are repaired by linear interpolation; more are
   refused, naming the signal, the count and the times.
3. **Segmentation** (:func:`find_realizations`): each design realization (transient
   periods included) is located by normalised cross-correlation of the logged reference
   with the design's reference; the match quality and gain are reported.
4. **Transient check** (:func:`transient_check`): the first kept period is compared with
   the scatter of the others; a residual transient is warned about.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import CubliError, CubliWarning
from ..excitation import Design
from .channels import ChannelMap, default_channel_map, parse_field_path, read_channel_map
from .hdf5 import CORNER_SCHEMA
from .mcap_read import RawSignal, is_mcap

if TYPE_CHECKING:
    from .hdf5 import Experiment

#: Normalised cross-correlation below which a reference does not match the design.
MATCH_THRESHOLD = 0.95
#: Relative gain error of the logged reference that triggers a warning.
GAIN_TOLERANCE = 0.02
#: Residual-transient statistic above which a warning is given (1 when stationary).
TRANSIENT_THRESHOLD = 3.0


# --------------------------------------------------------------------------- file kinds


def log_kind(path: str | Path) -> str:
    """``"experiment"``, ``"hdf5"`` (foreign), ``"mcap"`` or raise CubliError."""
    import h5py

    from .hdf5 import is_experiment_file

    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    if is_mcap(p):
        return "mcap"
    if p.is_dir():
        raise CubliError(f"{p}: a directory but not a rosbag2 bag (no metadata.yaml/.mcap)")
    if p.stat().st_size == 0:
        raise CubliError(f"log file is empty: {p}")
    try:
        hdf = h5py.is_hdf5(p)
    except OSError:
        hdf = False
    if hdf:
        if is_experiment_file(p):
            return "experiment"
        try:
            with h5py.File(p, "r") as fh:
                schema = fh.attrs.get("schema", b"")
                schema = schema.decode() if isinstance(schema, bytes) else str(schema)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError, UnicodeDecodeError):
            schema = ""  # corrupt: the reader opening it for real says what is wrong
        if schema in ("cubli-sysid/design", "cubli-sysid/frf"):
            raise CubliError(f"{p}: a {schema.split('/')[1]} file, not a log (give it as "
                             "--design; logs are experiment HDF5, MCAP or foreign HDF5)")
        if schema == CORNER_SCHEMA:
            raise CubliError(f"{p}: a corner (3-input) experiment (simulate --mode corner); "
                             "estimate does not support corner experiments yet, only edge "
                             "(1-input) logs")
        return "hdf5"
    raise CubliError(f"{p}: neither MCAP nor HDF5 (accepted: experiment .h5, .mcap, "
                     "rosbag2 directory, HDF5/.mat v7.3 with a channel map)")


# --------------------------------------------------------------------------- foreign HDF5


def read_foreign_hdf5(path: str | Path, chmap: ChannelMap, fs: float) -> dict[str, RawSignal]:
    """Signals of a non-cubli HDF5 file (MATLAB v7.3 included) through a channel map.

    ``topic`` is a dataset path. A 1-D dataset (or MATLAB's 1xL / Lx1) is the signal; a
    2-D dataset needs ``field = "[i]"``: column ``i`` along the shorter axis. Times come
    from ``[time] dataset`` [s] if given, else samples are consecutive at ``fs``.
    """
    import h5py

    from .hdf5 import open_h5, read_array

    p = Path(path)

    def get(fh: h5py.File, dpath: str, what: str) -> np.ndarray:
        parts = [s for s in dpath.strip("/").split("/") if s]
        if not parts:
            raise CubliError(f"{p.name}: {what}: empty dataset path")
        g = fh
        for i, part in enumerate(parts[:-1]):
            obj = g.get(part, getlink=True)
            if obj is None or isinstance(obj, (h5py.SoftLink, h5py.ExternalLink)) \
                    or not isinstance(g[part], h5py.Group):
                raise CubliError(f"{p.name}: {what}: no group "
                                 f"/{'/'.join(parts[:i + 1])} (dataset {dpath})")
            g = g[part]
        if parts[-1] not in g:
            have = ", ".join(sorted(g.keys())[:20])
            raise CubliError(f"{p.name}: {what}: no dataset {dpath} (that group has {have})")
        return read_array(g, parts[-1])

    out: dict[str, RawSignal] = {}
    with open_h5(p, "log") as fh:
        t_ns = None
        if chmap.time_dataset:
            t = get(fh, chmap.time_dataset, "[time] dataset").squeeze()
            if t.ndim != 1:
                raise CubliError(f"{p.name}: time dataset {chmap.time_dataset} is not 1-D")
            if not np.all(np.isfinite(t)):
                raise CubliError(f"{p.name}: time dataset {chmap.time_dataset} has non-finite "
                                 "values")
            t_ns = np.round(t * 1e9).astype(np.int64)
        for name, c in chmap.signals.items():
            what = f"signal {name}"
            x = get(fh, c.topic, what)
            idx = parse_field_path(c.field)
            if x.ndim == 2 and 1 in x.shape:
                x = x.reshape(-1)
            if x.ndim == 2:
                if len(idx) != 1 or not isinstance(idx[0], int):
                    raise CubliError(f"{p.name}: {what}: dataset {c.topic} is 2-D {x.shape}; "
                                     "give field = \"[i]\" to pick a column")
                x = x if x.shape[0] >= x.shape[1] else x.T
                if idx[0] >= x.shape[1]:
                    raise CubliError(f"{p.name}: {what}: field {c.field!r} out of range for "
                                     f"dataset {c.topic} with {x.shape[1]} columns")
                x = x[:, idx[0]]
            elif x.ndim != 1 or (idx and not (x.ndim == 1 and idx == ())):
                if x.ndim != 1:
                    raise CubliError(f"{p.name}: {what}: dataset {c.topic} has shape "
                                     f"{x.shape}; expected 1-D or 2-D")
                raise CubliError(f"{p.name}: {what}: field {c.field!r} given for 1-D dataset "
                                 f"{c.topic} (leave field empty)")
            if t_ns is not None:
                if t_ns.size != x.size:
                    raise CubliError(f"{p.name}: {what}: {x.size} samples but time dataset "
                                     f"has {t_ns.size}")
                ts = t_ns
            else:
                ts = np.round(np.arange(x.size) * (1e9 / fs)).astype(np.int64)
            out[name] = RawSignal(name, c.topic, c.field, ts, x * c.scale, False)
    return out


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


def _circ_phase(t: np.ndarray, T: float) -> float:
    """Circular mean of ``t mod T`` (grid phase of stamped samples) [s]."""
    z = np.mean(np.exp(2j * np.pi * t / T))
    return float(np.angle(z) / (2 * np.pi) * T) % T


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
        dt = np.diff(np.unique(raw[s].t_ns)) * 1e-9
        if dt.size >= 8:
            med = float(np.median(dt))
            if abs(med * fs - 1.0) > 0.02:
                raise CubliError(
                    f"{source}: signal {s} (topic {raw[s].topic}) is sampled every "
                    f"{1e3 * med:.3f} ms ({1 / med:.4g} Hz) but the design's fs is {fs:g} Hz; "
                    "wrong design file or logging rate?")
    t_ref = min(int(raw[s].t_ns.min()) for s in names)
    tt = {s: (raw[s].t_ns - t_ref) * 1e-9 for s in names}
    vals, fidx = {}, {}
    for s in names:
        o = np.argsort(tt[s], kind="stable")
        tt[s] = tt[s][o]
        vals[s] = raw[s].values[o]
        fi = raw[s].file_index
        fidx[s] = fi[o] if fi is not None else None
    pooled = np.sort(np.concatenate(list(tt.values())))
    breaks = np.flatnonzero(np.diff(pooled) > gap)
    edges = np.concatenate([[pooled[0] - 1.0], pooled[breaks] + gap / 2, [pooled[-1] + 1.0]])
    segments: list[Segment] = []
    facts: dict = {"dropped": {}, "duplicates": {}, "jitter": {}, "segments": [],
                   "trimmed": {}}
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = {s: (tt[s] > a) & (tt[s] <= b) for s in names}
        if any(not m.any() for m in sel.values()):
            missing = [s for s in names if not sel[s].any()][0]
            facts.setdefault("skipped_segments", []).append(
                {"t": float(a + t_ref * 1e-9), "missing": missing})
            continue
        ts = {s: tt[s][sel[s]] for s in names}
        vs = {s: vals[s][sel[s]] for s in names}
        stamped = [s for s in names if not raw[s].headerless]
        if stamped:
            phase = _circ_phase(np.concatenate([ts[s] for s in stamped]), T)
        else:
            phase = _headerless_phase([ts[s] for s in names], T)
        n: dict[str, np.ndarray] = {}
        for s in names:
            if raw[s].headerless:
                n[s] = np.floor((ts[s] - phase) / T + 1e-7).astype(np.int64)
                delay = ts[s] - (phase + n[s] * T)
                j = facts["jitter"].setdefault(s, {"min": np.inf, "max": -np.inf,
                                                   "sum": 0.0, "count": 0})
                j["min"] = min(j["min"], float(delay.min()))
                j["max"] = max(j["max"], float(delay.max()))
                j["sum"] += float(delay.sum())
                j["count"] += int(delay.size)
            else:
                n[s] = np.round((ts[s] - phase) / T).astype(np.int64)
        lo = max(int(n[s].min()) for s in names)
        hi = min(int(n[s].max()) for s in names)
        if hi - lo < 1:
            continue
        L = hi - lo + 1
        seg_sig: dict[str, np.ndarray] = {}
        for s in names:
            keep = (n[s] >= lo) & (n[s] <= hi)
            trimmed = int((~keep).sum())
            if trimmed:
                facts["trimmed"][s] = facts["trimmed"].get(s, 0) + trimmed
            k = n[s][keep] - lo
            v = vs[s][keep]
            cnt = np.bincount(k, minlength=L)
            x = np.full(L, np.nan)
            x[k] = v  # the last of duplicates wins
            first = np.full(L, np.nan)
            first[k[::-1]] = v[::-1]  # the first wins
            dup = np.flatnonzero(cnt > 1)
            conflict = dup[first[dup] != x[dup]]
            drop = np.flatnonzero(cnt == 0)
            t_of = _times_since_start(phase, lo, T)
            if dup.size:
                d = facts["duplicates"].setdefault(s, {"count": 0, "conflicting": 0,
                                                       "times": []})
                d["count"] += int((cnt[dup] - 1).sum())
                d["conflicting"] += int(conflict.size)
                d["times"] += t_of(dup)
            if drop.size:
                d = facts["dropped"].setdefault(s, {"count": 0, "times": []})
                d["count"] += int(drop.size)
                d["times"] += t_of(drop)
            nbad = (facts["dropped"].get(s, {}).get("count", 0)
                    + facts["duplicates"].get(s, {}).get("conflicting", 0))
            if nbad > max_dropped:
                times = (facts["dropped"].get(s, {}).get("times", [])
                         + facts["duplicates"].get(s, {}).get("times", []))
                tl = ", ".join(f"{t:.3f}" for t in sorted(times)[:5])
                raise CubliError(
                    f"{source}: signal {s} (topic {raw[s].topic}): "
                    f"{facts['dropped'].get(s, {}).get('count', 0)} dropped and "
                    f"{facts['duplicates'].get(s, {}).get('conflicting', 0)} conflicting "
                    f"duplicate sample(s) at t = {tl} s after the log start; the tolerance "
                    f"is {max_dropped} "
                    "(--max-dropped)")
            if drop.size:
                good = np.flatnonzero(cnt > 0)
                x[drop] = np.interp(drop, good, x[good])
            seg_sig[s] = x
        t0 = float(phase + lo * T + t_ref * 1e-9)
        seg_source = source
        s0 = names[0]
        if fidx[s0] is not None and raw[s0].files:
            used = np.unique(fidx[s0][sel[s0]])
            seg_source = ", ".join(raw[s0].files[i] for i in used)
        segments.append(Segment(seg_sig, t0, seg_source))
        facts["segments"].append({"t0": t0, "samples": L, "source": seg_source})
    for _s, j in facts["jitter"].items():
        j["mean"] = j.pop("sum") / max(j.pop("count"), 1)
    if not segments:
        raise CubliError(f"{source}: no stretch of log where all signals "
                         f"({', '.join(names)}) were recorded together")
    return segments, facts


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


def _ncc(x: np.ndarray, tmpl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cross-correlation and least-squares gain of ``tmpl`` at every offset."""
    from scipy.signal import correlate

    L = tmpl.size
    c = correlate(x, tmpl, mode="valid", method="fft")
    cs = np.concatenate([[0.0], np.cumsum(x * x)])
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
) -> list[Match]:
    """Locate every design realization in the segments by matching the logged reference.

    Returns
    -------
    list of Match
        One per design realization, in design order.

    Raises
    ------
    CubliError
        A realization that matches nowhere (best correlation below ``threshold``), or two
        realizations found overlapping.
    """
    R = design.realizations
    out: list[Match] = []
    L = design.samples_per_realization
    for i in range(R):
        tmpl = design.r_full(i)
        best: tuple[float, int, int, float] | None = None
        nccs: dict[int, np.ndarray] = {}
        for si, seg in enumerate(segments):
            x = seg.signals[reference]
            if x.size < tmpl.size:
                continue
            ncc, gain = _ncc(x, tmpl)
            nccs[si] = ncc
            k = int(np.argmax(ncc))
            if best is None or ncc[k] > best[0]:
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
        t_start = seg.t0 + k / design.fs if np.isfinite(seg.t0) else None
        out.append(Match(i, si, k, m, g, t_start, seg.source))
        _warn_extra_periods(seg.signals[reference], k, design, i, reference, seg.source,
                            threshold)
        for sj, ncc in nccs.items():
            c = ncc.copy()
            if sj == si:
                c[max(k - L // 2, 0):k + L // 2] = 0.0
            if c.size and c.max() >= threshold:
                warnings.warn(
                    f"signal {reference}: design realization {i} also matches in "
                    f"{segments[sj].source} (correlation {c.max():.3f}); using the best "
                    f"match in {seg.source}", CubliWarning, stacklevel=2)
    for a in out:
        for b in out:
            if a.realization < b.realization and a.segment == b.segment \
                    and abs(a.start - b.start) < L:
                raise CubliError(
                    f"signal {reference}: design realizations {a.realization} and "
                    f"{b.realization} were found overlapping in {segments[a.segment].source}")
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
    from ..frf import period_spectra

    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    if P < 3:
        return {s: float("nan") for s in signals}
    X = period_spectra(np.stack([np.asarray(realization[s], dtype=float) for s in signals]),
                       N, design.lines, skip=Pt, periods=P)  # (ns, P, F)
    return transient_from_spectra(X, signals)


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


# --------------------------------------------------------------------------- top level


@dataclass
class _Pieces:
    segments: list[Segment] = field(default_factory=list)
    facts: list[dict] = field(default_factory=list)
    experiment_meta: list[dict] = field(default_factory=list)


def _as_design(design: Design | str | Path | None) -> Design | None:
    if design is None or isinstance(design, Design):
        return design
    from .hdf5 import read_design

    return read_design(design)


def _as_chmap(channels: ChannelMap | str | Path | None) -> ChannelMap | None:
    if channels is None or isinstance(channels, ChannelMap):
        return channels
    return read_channel_map(channels)


def _same_design(a: Design, b: Design) -> bool:
    return (a.fs == b.fs and a.samples_per_period == b.samples_per_period
            and a.periods == b.periods and a.transient_periods == b.transient_periods
            and np.array_equal(a.lines, b.lines) and a.realizations == b.realizations
            and np.allclose(a.r(), b.r(), rtol=0, atol=1e-9 * np.abs(a.r()).max()))


def _recording_warnings(func):  # noqa: ANN001, ANN202
    """Decorator: every CubliWarning issued while ``func`` reads the logs (salvaged MCAP,
    ambiguous matches...) is also recorded in ``metadata["quality"]["warnings"]`` of the
    Experiment it returns, then re-issued to the caller."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            exp = func(*args, **kwargs)
        listed = exp.metadata.setdefault("quality", {}).setdefault("warnings", [])
        for w in caught:
            text = str(w.message)
            if issubclass(w.category, CubliWarning) and text not in listed:
                listed.append(text)
            warnings.warn(w.message, w.category, stacklevel=2)  # at the caller's line
        return exp

    return wrapper


@_recording_warnings
def load_experiment(
    paths: Sequence[str | Path] | str | Path,
    design: Design | str | Path | None = None,
    channels: ChannelMap | str | Path | None = None,
    input: str = "u",
    outputs: Sequence[str] | None = None,
    reference: str = "r",
    max_dropped: int = 0,
    gap: float | None = None,
    warn: bool = True,
) -> Experiment:
    """Read logs of any kind into an Experiment with one entry per design realization.

    Parameters
    ----------
    paths : path or sequence of paths
        Experiment HDF5 files, MCAP files, rosbag2 directories, foreign HDF5 files.
    design : Design or path, optional
        The design (a design/experiment/FRF file). Required unless an experiment file is
        among the logs.
    channels : ChannelMap or path, optional
        Where the signals are (required for foreign HDF5; MCAP defaults to the simulator
        map ``data/channel-maps/simulator.toml``).
    input, outputs, reference : str
        Signal names (generic mode); default ``u``, the three edge outputs and ``r``.
    max_dropped : int
        Dropped/conflicting samples tolerated (and interpolated) per signal.
    gap : float, optional
        Logging pause [s] that splits a log into segments (default 25 sample periods).
    warn : bool
        Issue :class:`CubliWarning` for a residual transient or a reference gain error.

    Returns
    -------
    Experiment
        ``realizations[i]`` is design realization ``i``, exactly ``(transient + P) N``
        samples from the first transient sample. ``metadata["quality"]`` holds the facts:
        ``realizations`` (source, start time, start sample, match, gain), ``dropped``,
        ``duplicates``, ``jitter``, ``segments``, ``transient`` and ``warnings``.
    """
    from .hdf5 import SIGNAL_UNITS, Experiment, read_design, read_experiment

    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise CubliError("no log given")
    outputs = tuple(outputs) if outputs is not None else ("theta_h", "omega_h", "omega_w")
    names = tuple(dict.fromkeys((reference, input, *outputs)))
    kinds = [log_kind(p) for p in paths]
    dsg = _as_design(design)
    if dsg is None:
        exp_files = [p for p, k in zip(paths, kinds, strict=True) if k == "experiment"]
        if not exp_files:
            raise CubliError("--design is required for MCAP and foreign HDF5 logs "
                             "(a design, experiment or FRF file)")
        dsg = read_design(exp_files[0])
    chmap = _as_chmap(channels)
    pieces = _Pieces()
    mcaps = [p for p, k in zip(paths, kinds, strict=True) if k == "mcap"]
    for p, k in zip(paths, kinds, strict=True):
        if k == "experiment":
            exp = read_experiment(p, signals=list(names))
            if not _same_design(exp.design, dsg):
                raise CubliError(f"{p}: its /design differs from the design given "
                                 "(--design)")
            for j, rz in enumerate(exp.realizations):
                pieces.segments.append(Segment(dict(rz), float("nan"),
                                               f"{p.name}:/realizations/{j}"))
            pieces.experiment_meta.append(exp.metadata)
        elif k == "hdf5":
            if chmap is None:
                raise CubliError(f"{p}: a foreign HDF5 file needs a channel map (--channels) "
                                 "naming the dataset of each signal")
            raw = read_foreign_hdf5(p, chmap.subset(names), dsg.fs)
            segs, facts = place_on_grid(raw, dsg.fs, max_dropped, gap, source=p.name)
            pieces.segments += segs
            pieces.facts.append(facts)
    if mcaps:
        from .mcap_read import read_signals

        cm = (chmap or default_channel_map()).subset(names)
        raw = read_signals(mcaps, cm)
        src = ", ".join(p.name for p in mcaps)
        segs, facts = place_on_grid(raw, dsg.fs, max_dropped, gap, source=src)
        # name each segment after the file(s) it came from
        pieces.segments += segs
        pieces.facts.append(facts)
    matches = find_realizations(pieces.segments, dsg, reference)
    L = dsg.samples_per_realization
    reals = []
    warn_list: list[str] = []
    transient: list[dict[str, float]] = []
    for m in matches:
        seg = pieces.segments[m.segment]
        rz = {s: np.ascontiguousarray(seg.signals[s][m.start:m.start + L]) for s in names}
        reals.append(rz)
        tc = transient_check(dsg, rz, [input, *outputs])
        transient.append({k: (None if np.isnan(v) else v) for k, v in tc.items()})
        worst = max(tc, key=lambda s: -np.inf if np.isnan(tc[s]) else tc[s])
        if tc[worst] > TRANSIENT_THRESHOLD:
            warn_list.append(
                f"realization {m.realization}: residual transient in {worst} (first kept "
                f"period differs from the others: statistic {tc[worst]:.1f}, ~1 expected); "
                "more transient periods are advisable")
        if abs(m.gain - 1) > GAIN_TOLERANCE:
            warn_list.append(
                f"realization {m.realization}: logged {reference} is {m.gain:.4f} times the "
                "design's reference (check the channel scale)")
    quality: dict = {
        "realizations": [m.as_dict() for m in matches],
        "transient": transient,
        "transient_threshold": TRANSIENT_THRESHOLD,
        "dropped": {}, "duplicates": {}, "jitter": {}, "segments": [], "trimmed": {},
        "max_dropped": int(max_dropped),
        "logs": [p.name for p in paths],
    }
    for f in pieces.facts:
        for key in ("dropped", "duplicates", "jitter", "trimmed"):
            for s, v in f[key].items():
                quality[key][s] = v
        quality["segments"] += f["segments"]
    for s, v in quality["dropped"].items():
        warn_list.append(f"signal {s}: {v['count']} dropped sample(s) interpolated (within "
                         f"--max-dropped {max_dropped})")
    for s, v in quality["duplicates"].items():
        if v.get("conflicting"):
            warn_list.append(f"signal {s}: {v['conflicting']} conflicting duplicate sample(s) "
                             "(the last value of each was kept)")
    quality["warnings"] = warn_list
    if warn:
        for w in warn_list:
            warnings.warn(w, CubliWarning, stacklevel=2)
    units = {s: SIGNAL_UNITS.get(s, "") for s in names}
    meta = {"quality": quality, "source_metadata": pieces.experiment_meta}
    return Experiment(dsg, reals, dsg.fs, units, meta)


# --------------------------------------------------------------------------- streaming


class ExperimentStream:
    """Experiment files read realization by realization (see :func:`experiment_stream`).

    Attributes
    ----------
    design : Design
    order : list of (LazyRealization, Match)
        The group holding each design realization, in design order.
    """

    def __init__(self, design: Design, order: list, paths: Sequence[Path], input: str,
                 outputs: Sequence[str], reference: str, warn: bool,
                 metadata: list[dict], ref_spectra: list[np.ndarray]) -> None:
        self.design, self.order, self.paths = design, order, list(paths)
        self.ref_spectra = ref_spectra
        self.input, self.outputs, self.reference = input, tuple(outputs), reference
        self.warn = warn
        self.metadata = metadata
        self.transient: list[dict] = []
        self.warn_list: list[str] = []

    def realizations(self):  # noqa: ANN201 - generator of (index, mapping, R^[r](k))
        """``(design index, lazy mapping, period-mean reference spectrum)`` in design
        order (the reference was transformed in the matching pass)."""
        for i, (rz, _m) in enumerate(self.order):
            yield i, rz, self.ref_spectra[i]

    def record_spectra(self, i: int, Z: np.ndarray) -> None:
        """Transient check of realization ``i`` from its aligned spectra (P, nz, F)
        (rows: input then outputs), and the gain warning."""
        m = self.order[i][1]
        sigs = [self.input, *self.outputs]
        tc = transient_from_spectra(np.swapaxes(Z, 0, 1), sigs)
        self.transient.append({k: (None if np.isnan(v) else v) for k, v in tc.items()})
        worst = max(tc, key=lambda s: -np.inf if np.isnan(tc[s]) else tc[s])
        if tc[worst] > TRANSIENT_THRESHOLD:
            self.warn_list.append(
                f"realization {m.realization}: residual transient in {worst} (first kept "
                f"period differs from the others: statistic {tc[worst]:.1f}, ~1 expected); "
                "more transient periods are advisable")
        if abs(m.gain - 1) > GAIN_TOLERANCE:
            self.warn_list.append(
                f"realization {m.realization}: logged {self.reference} is {m.gain:.4f} times "
                "the design's reference (check the channel scale)")

    def quality(self) -> dict:
        """The ``quality`` dict :func:`load_experiment` would give (warnings issued)."""
        q: dict = {
            "realizations": [m.as_dict() for _rz, m in self.order],
            "transient": self.transient,
            "transient_threshold": TRANSIENT_THRESHOLD,
            "dropped": {}, "duplicates": {}, "jitter": {}, "segments": [], "trimmed": {},
            "max_dropped": 0,
            "logs": [p.name for p in self.paths],
            "warnings": list(self.warn_list),
        }
        if self.warn:
            for w in self.warn_list:
                warnings.warn(w, CubliWarning, stacklevel=3)
        return q


@contextlib.contextmanager
def experiment_stream(
    paths: Sequence[str | Path],
    design: Design | str | Path | None = None,
    input: str = "u",
    outputs: Sequence[str] = ("theta_h", "omega_h", "omega_w"),
    reference: str = "r",
    warn: bool = True,
):  # noqa: ANN201 - context manager of ExperimentStream | None
    """Stream experiment HDF5 files realization by realization, never loading a whole log.

    Yields an :class:`ExperimentStream` for the common clean case -- every log an
    experiment file, every group exactly one design realization long, each design
    realization matching exactly one group at its first sample (normalised correlation
    at least :data:`MATCH_THRESHOLD`) -- else ``None`` (use :func:`load_experiment`,
    which also words the errors). Only the reference is read in the matching pass, one
    group at a time; the correlation of a group with every design realization at lag 0
    comes from the group folded onto one period (the design reference is periodic).
    """
    plist = [Path(p) for p in paths]
    with contextlib.ExitStack() as stack:
        yield _build_stream(stack, plist, design, input, outputs, reference, warn)


def _build_stream(stack: contextlib.ExitStack, plist: list[Path], design, input: str,  # noqa: ANN001
                  outputs: Sequence[str], reference: str, warn: bool) -> ExperimentStream | None:
    from .hdf5 import open_experiment

    names = tuple(dict.fromkeys((reference, input, *outputs)))
    try:
        kinds = [log_kind(p) for p in plist]
    except CubliError:
        return None
    if not plist or any(k != "experiment" for k in kinds):
        return None
    from ..frf import period_spectra

    try:
        handles = [stack.enter_context(open_experiment(p, names)) for p in plist]
        dsg = _as_design(design) if design is not None else handles[0].design
    except CubliError:
        return None
    if any(h.design is not dsg and not _same_design(h.design, dsg) for h in handles):
        return None
    N, L, R = dsg.samples_per_period, dsg.samples_per_realization, dsg.realizations
    Pt, P = dsg.transient_periods, dsg.periods
    h0 = handles[0]
    per = h0.design_r if h0.design is dsg and h0.design_r is not None else dsg.r()  # (R, N)
    e_t = (P + Pt) * np.sum(per * per, axis=1)  # (R,)
    groups, ncc, gain, spectra = [], [], [], []
    try:
        for p, h in zip(plist, handles, strict=True):
            for k, rz in zip(h.keys, h.realizations, strict=True):
                if any(rz.length(s) != L for s in names):
                    return None
                x = rz[reference]
                # <x, r_full(i)> for every i, from x folded onto one period (einsum: no
                # BLAS threads, which are slow for these sizes on a loaded machine)
                c = np.einsum("rn,n->r", per, x.reshape(-1, N).sum(axis=0))
                e_x = float(np.einsum("i,i->", x, x))
                ncc.append(c / np.sqrt(e_x * e_t) if e_x > 0 else np.zeros(R))
                gain.append(c / e_t)
                groups.append((p, k, rz))
                spectra.append(period_spectra(x, N, dsg.lines, skip=Pt, periods=P).mean(axis=0))
    except CubliError:
        return None
    ncc_a, gain_a = np.array(ncc), np.array(gain)  # (groups, R)
    order, ref_spectra = [], []
    for i in range(R):
        j = int(np.argmax(ncc_a[:, i]))
        others = np.delete(ncc_a[:, i], j)
        if ncc_a[j, i] < MATCH_THRESHOLD or (others.size and others.max() >= MATCH_THRESHOLD):
            return None
        p, k, rz = groups[j]
        order.append((rz, Match(i, j, 0, float(ncc_a[j, i]), float(gain_a[j, i]), None,
                                f"{p.name}:/realizations/{k}")))
        ref_spectra.append(spectra[j])
    if len({m.segment for _rz, m in order}) != R:
        return None
    return ExperimentStream(dsg, order, plist, input, outputs, reference, warn,
                            [h.metadata for h in handles], ref_spectra)


# --------------------------------------------------------------------------- inspect


def inspect_log(path: str | Path) -> dict:
    """What a log holds: MCAP topics (type, count, rate, time span, field paths) or HDF5
    datasets (path, shape, dtype). The result is JSON-friendly."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    if is_mcap(p):
        kind = "mcap"
    else:
        try:
            ok = p.is_file() and h5py.is_hdf5(p)
        except OSError:
            ok = False
        if not ok:
            raise CubliError(f"{p}: neither MCAP nor HDF5")
        kind = "hdf5"
    if kind == "mcap":
        from .mcap_read import inspect_mcap

        infos = inspect_mcap(p)
        t0 = min((i.first_s for i in infos), default=0.0)
        t1 = max((i.last_s for i in infos), default=0.0)
        return {"kind": "mcap", "path": p.name, "duration_s": t1 - t0,
                "topics": [i.as_dict() for i in infos]}
    from .hdf5 import open_h5

    datasets: list[dict] = []
    with open_h5(p, "log") as fh:
        def visit(name: str, obj) -> None:  # noqa: ANN001
            if isinstance(obj, h5py.Dataset):
                cls = obj.attrs.get("MATLAB_class")
                datasets.append({"path": "/" + name, "shape": list(obj.shape),
                                 "dtype": str(obj.dtype),
                                 "matlab_class": cls.decode() if isinstance(cls, bytes)
                                 else (str(cls) if cls is not None else None)})

        fh.visititems(visit)
        attrs = {k: _json_attr(v) for k, v in fh.attrs.items() if k != "metadata"}
    return {"kind": kind, "path": p.name, "attributes": attrs, "datasets": datasets}


def _json_attr(v: object) -> object:
    """An HDF5 attribute as a JSON value: numbers stay numbers (non-finite ones, which JSON
    lacks, become strings), arrays become lists, bytes are decoded."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        if v.size <= 1000 and v.dtype.kind in "biufSU":
            return _json_attr(v.tolist())
        return f"array {v.shape} {v.dtype}"
    if isinstance(v, (list, tuple)):
        return [_json_attr(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if np.isfinite(f) else str(f)
    return str(v)


def format_inspection(info: dict) -> str:
    """Plain-text form of :func:`inspect_log`."""
    lines = [f"{info['path']}: {info['kind']}"]
    if info["kind"] == "mcap":
        lines[0] += f", {len(info['topics'])} topics, duration {info['duration_s']:.3f} s"
        for t in info["topics"]:
            lines.append(f"{t['topic']}  [{t['type']}, {t['encoding']}]  {t['count']} messages"
                         f", {t['rate_hz']:.3f} Hz, {t['last_s'] - t['first_s']:.3f} s")
            for fp, typ in t["fields"]:
                lines.append(f"    {fp}: {typ}")
    else:
        for k, v in info.get("attributes", {}).items():
            lines.append(f"  @{k} = {v}")
        for d in info["datasets"]:
            mc = f" (MATLAB {d['matlab_class']})" if d.get("matlab_class") else ""
            lines.append(f"{d['path']}  {tuple(d['shape'])} {d['dtype']}{mc}")
    return "\n".join(lines)
