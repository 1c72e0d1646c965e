"""Loading logs (experiment HDF5, MCAP, rosbag2, foreign HDF5) into an experiment."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.experiment import Experiment
from cubli_sysid.io.channels import (
    ChannelMap,
    default_channel_map,
    parse_field_path,
    read_channel_map,
)
from cubli_sysid.io.files import refuse_special_file
from cubli_sysid.io.grid import Segment, place_on_grid
from cubli_sysid.io.hdf5 import CORNER_SCHEMA
from cubli_sysid.io.mcap_common import RawSignal, is_mcap
from cubli_sysid.io.segmentation import (
    GAIN_TOLERANCE,
    MATCH_THRESHOLD,
    TRANSIENT_THRESHOLD,
    Match,
    find_realizations,
    transient_check,
    transient_from_spectra,
    transient_unchecked,
)

# --------------------------------------------------------------------------- file kinds


def log_kind(path: str | Path) -> str:
    """``"experiment"``, ``"hdf5"`` (foreign), ``"mcap"`` or raise CubliError."""
    import h5py

    from cubli_sysid.io.hdf5 import is_experiment_file

    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    refuse_special_file(p, "log")  # a FIFO or device would block or never end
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
        from cubli_sysid.io.h5safe import check_global_heaps

        check_global_heaps(p)  # a heap the HDF5 library would loop on: refused by name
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
                             "not an edge (1-input) log; estimate it alone or with other "
                             "corner logs (docs/corner.md)")
        return "hdf5"
    from cubli_sysid.io.segmented_map import is_npy

    if is_npy(p):
        return "npy"
    raise CubliError(f"{p}: neither MCAP nor HDF5 (accepted: experiment .h5, .mcap, "
                     "rosbag2 directory, HDF5/.mat v7.3 or .npy with a channel map)")


# --------------------------------------------------------------------------- foreign HDF5


def read_foreign_hdf5(path: str | Path, chmap: ChannelMap, fs: float) -> dict[str, RawSignal]:
    """Signals of a non-cubli HDF5 file (MATLAB v7.3 included) through a channel map.

    ``topic`` is a dataset path. A 1-D dataset (or MATLAB's 1xL / Lx1) is the signal; a
    2-D dataset needs ``field = "[i]"``: column ``i`` along the shorter axis. Times come
    from ``[time] dataset`` [s] if given, else samples are consecutive at ``fs``.
    """
    import h5py

    from cubli_sysid.io.h5safe import open_h5, read_array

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


# --------------------------------------------------------------------------- top level


@dataclass
class _Pieces:
    segments: list[Segment] = field(default_factory=list)
    facts: list[dict] = field(default_factory=list)
    experiment_meta: list[dict] = field(default_factory=list)
    readers: list[dict] = field(default_factory=list)
    stamps: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


#: Normalised correlation needed when the realizations are found on the measured input
#: (no reference logged): in closed loop the input also carries the controller's
#: response to the noise.
INPUT_MATCH_THRESHOLD = 0.5

#: Power of another input at the excited lines, relative to the input's, above which
#: single-input estimation is warned about [dB].
OTHER_INPUT_DB = -20.0


def _other_inputs(chmap: ChannelMap | None, input: str, reference: str | None,
                  outputs: Sequence[str]) -> tuple[str, ...]:
    """Signals the channel map names as inputs (``role = "input"``) besides ``input``."""
    if chmap is None:
        return ()
    used = {input, reference, *outputs}
    return tuple(n for n, c in chmap.signals.items()
                 if getattr(c, "role", "") == "input" and n not in used)


def _ingest_notes(matches: list[Match], reals: list[dict], dsg: Design, input: str,
                  reference: str | None, others: tuple[str, ...]) -> list[str]:
    """Warnings about how the experiment was read: no reference, other inputs excited."""
    out = []
    if reference is None and matches:
        worst = min(m.match for m in matches)
        out.append(
            f"no reference logged: realizations located and phase-aligned on the measured "
            f"input {input} (lowest correlation with the design {worst:.3f}); in closed "
            "loop the input also carries the controller's response to the noise, so the "
            "alignment phase is noisy, and the FRF can be biased, at lines of low input "
            "SNR (in open loop this costs nothing)")
    out += _other_inputs_excited(dsg, reals, input, others)
    return out


def _other_inputs_excited(dsg: Design, reals: list[dict], input: str,
                          others: tuple[str, ...]) -> list[str]:
    from cubli_sysid.frf.estimator import period_spectra

    out = []
    N, P, Pt = dsg.samples_per_period, dsg.periods, dsg.transient_periods

    def power(x: np.ndarray) -> float:
        X = period_spectra(np.asarray(x, dtype=float), N, dsg.lines, skip=Pt, periods=P)
        return float(np.mean(np.abs(X) ** 2))

    p_in = sum(power(rz[input]) for rz in reals)
    for s in others:
        p = sum(power(rz[s]) for rz in reals)
        if p_in > 0 and p > 0 and 10 * np.log10(p / p_in) > OTHER_INPUT_DB:
            out.append(
                f"signal {s} (an input in the channel map) has power at the excited lines "
                f"({10 * np.log10(p / p_in):.1f} dB relative to {input}): another input was "
                f"excited; a single-input FRF from {input} counts its effect as noise and "
                "distortion (variances far too large): estimate the other input's FRFs "
                "too (MIMO)")
    return out


def _as_design(design: Design | str | Path | None) -> Design | None:
    if design is None or isinstance(design, Design):
        return design
    from cubli_sysid.io.hdf5 import read_design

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
    reference: str | None = "r",
    max_dropped: int = 0,
    gap: float | None = None,
    warn: bool = True,
    salvage: bool = False,
    order: Sequence[int] | str | None = None,
    starts: Sequence[float] | None = None,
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
        ``reference=None``: no reference was logged; the realizations are found on the
        input (a warning states what this means in closed loop) and aligned on it.
    max_dropped : int
        Dropped/conflicting samples tolerated (and interpolated) per signal.
    gap : float, optional
        Logging pause [s] that splits a log into segments (default 25 sample periods).
    warn : bool
        Issue :class:`CubliWarning` for a residual transient or a reference gain error.
    salvage : bool
        Drop damaged MCAP chunks (reported) instead of refusing the file.
    order, starts
        How to assign the log's stretches to design realizations when the references
        alike make it ambiguous (see :func:`cubli_sysid.io.segmentation.find_realizations`).

    Returns
    -------
    Experiment
        ``realizations[i]`` is design realization ``i``, exactly ``(transient + P) N``
        samples from the first transient sample. ``metadata["quality"]`` holds the facts:
        ``realizations`` (source, start time, start sample, match, gain), ``dropped``,
        ``duplicates``, ``jitter``, ``segments``, ``transient`` and ``warnings``.
    """
    from cubli_sysid.experiment import SIGNAL_UNITS, Experiment

    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise CubliError("no log given")
    outputs = tuple(outputs) if outputs is not None else ("theta_h", "omega_h", "omega_w")
    kinds = [log_kind(p) for p in paths]
    dsg = _resolve_design(design, paths, kinds)
    chmap = _as_chmap(channels)
    others = _other_inputs(chmap, input, reference, outputs)
    names = tuple(dict.fromkeys(((reference,) if reference else ()) + (input, *outputs)
                                + others))
    on = reference or input
    if chmap is not None and chmap.layout is not None:  # already cut into records
        pieces, matches, dsg = _segmented_pieces(paths, chmap, dsg, names, on, order)
    else:
        pieces = _read_pieces(paths, kinds, dsg, chmap, names, max_dropped, gap, salvage)
        matches = find_realizations(pieces.segments, dsg, on,
                                    MATCH_THRESHOLD if reference else INPUT_MATCH_THRESHOLD,
                                    order=order, starts=starts)
    reals, transient, warn_list = _cut_realizations(pieces, matches, dsg, names, input,
                                                    outputs, reference)
    warn_list += pieces.notes + _ingest_notes(matches, reals, dsg, input, reference, others)
    quality: dict = {
        "realizations": [m.as_dict() for m in matches],
        "transient": transient,
        "transient_threshold": TRANSIENT_THRESHOLD,
        "dropped": {}, "duplicates": {}, "jitter": {}, "segments": [], "trimmed": {},
        "max_dropped": int(max_dropped),
        "logs": [p.name for p in paths],
        "readers": pieces.readers, "stamps": pieces.stamps, "reference": reference,
    }
    if chmap is not None and chmap.layout is not None:
        quality["layout"] = list(chmap.layout)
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
    units = {s: (chmap.signals[s].unit if chmap is not None and s in chmap.signals
                 and chmap.signals[s].unit else SIGNAL_UNITS.get(s, "")) for s in names}
    quality["units"] = units
    meta = {"quality": quality, "source_metadata": pieces.experiment_meta}
    return Experiment(dsg, reals, dsg.fs, units, meta)


def _resolve_design(design: Design | str | Path | None, paths: list[Path],
                    kinds: list[str]) -> Design:
    """The design given, else that of the first experiment file among the logs."""
    from cubli_sysid.io.hdf5 import read_design

    dsg = _as_design(design)
    if dsg is None:
        exp_files = [p for p, k in zip(paths, kinds, strict=True) if k == "experiment"]
        if not exp_files:
            raise CubliError("--design is required for MCAP and foreign HDF5 logs "
                             "(a design, experiment or FRF file)")
        dsg = read_design(exp_files[0])
    return dsg


def _segmented_pieces(paths: list[Path], chmap: ChannelMap, dsg: Design,
                      names: tuple[str, ...], on: str, order: Sequence[int] | str | None,
                      ) -> tuple[_Pieces, list[Match], Design]:
    """Records of already-segmented arrays as segments, record ``i`` design realization
    ``order[i]`` (default ``i``); the match says how well ``on`` fits the design. Returns
    the design the records follow too (without transient periods if they hold none)."""
    from cubli_sysid.io.segmented_map import read_segmented

    reals, notes, dsg = read_segmented(paths, chmap.subset(names), dsg, names)
    R = dsg.realizations
    order = list(range(R)) if order is None or order == "file" else [int(i) for i in order]
    if sorted(order) != list(range(R)):
        raise CubliError(f"--realization-order: give each of the design's realizations "
                         f"0..{R - 1} once")
    pieces = _Pieces()
    src = ", ".join(p.name for p in paths)
    matches = []
    for k, rz in enumerate(reals):
        pieces.segments.append(Segment(rz, float("nan"), f"{src}: record {k}"))
        i = order[k]
        x, t = rz[on], dsg.r_full(i)
        den = float(np.sqrt(np.dot(x, x) * np.dot(t, t)))
        m = float(np.dot(x, t)) / den if den > 0 else 0.0
        matches.append(Match(i, k, 0, m, float(np.dot(x, t) / np.dot(t, t)), None,
                             f"{src}: record {k}"))
    pieces.notes = [f"segmented data (layout {', '.join(chmap.layout)}): {n}" for n in notes]
    return pieces, sorted(matches, key=lambda m: m.realization), dsg


def _read_pieces(paths: list[Path], kinds: list[str], dsg: Design, chmap: ChannelMap | None,
                 names: tuple[str, ...], max_dropped: int, gap: float | None,
                 salvage: bool = False) -> _Pieces:
    """Read every log: experiment files as they are, the others placed on the grid."""
    from cubli_sysid.io.hdf5 import read_experiment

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
        elif k == "npy":
            raise CubliError(f"{p}: a .npy array is read through a channel map with [layout] "
                             "axes = [...] naming its axes (docs/channel-map.md)")
        elif k == "hdf5":
            if chmap is None:
                raise CubliError(f"{p}: a foreign HDF5 file needs a channel map (--channels) "
                                 "naming the dataset of each signal")
            raw = read_foreign_hdf5(p, chmap.subset(names), dsg.fs)
            segs, facts = place_on_grid(raw, dsg.fs, max_dropped, gap, source=p.name)
            pieces.segments += segs
            pieces.facts.append(facts)
    if mcaps:
        from cubli_sysid.io.mcap_read import read_signals

        cm = (chmap or default_channel_map()).subset(names)
        reports: list = []
        raw = read_signals(mcaps, cm, salvage=salvage, reports=reports)
        pieces.readers += [r.as_dict() for r in reports]
        for s, r in raw.items():
            if r.auto_log_time:
                pieces.stamps[s] = (f"topic {r.topic} has no header: placed by log time "
                                    "(the receive time)")
        src = ", ".join(p.name for p in mcaps)
        segs, facts = place_on_grid(raw, dsg.fs, max_dropped, gap, source=src)
        # name each segment after the file(s) it came from
        pieces.segments += segs
        pieces.facts.append(facts)
    return pieces


def _cut_realizations(
    pieces: _Pieces, matches: list[Match], dsg: Design, names: tuple[str, ...], input: str,
    outputs: Sequence[str], reference: str | None,
) -> tuple[list[dict[str, np.ndarray]], list[dict], list[str]]:
    """Each matched realization's samples, its transient check and the warnings so far."""
    L = dsg.samples_per_realization
    reals = []
    note = transient_unchecked(dsg)
    warn_list: list[str] = [note] if note else []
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
        if reference is not None and abs(m.gain - 1) > GAIN_TOLERANCE:
            warn_list.append(
                f"realization {m.realization}: logged {reference} is {m.gain:.4f} times the "
                "design's reference (check the channel scale)")
    return reals, transient, warn_list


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
        note = transient_unchecked(design)
        self.warn_list: list[str] = [note] if note else []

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
    from cubli_sysid.io.hdf5 import open_experiment

    names = tuple(dict.fromkeys((reference, input, *outputs)))
    try:
        kinds = [log_kind(p) for p in plist]
    except CubliError:
        return None
    if not plist or any(k != "experiment" for k in kinds):
        return None
    from cubli_sysid.frf.estimator import period_spectra

    try:
        handles = [stack.enter_context(open_experiment(p, names)) for p in plist]
        dsg = _as_design(design) if design is not None else handles[0].design
    except CubliError:
        return None
    if any(h.design is not dsg and not _same_design(h.design, dsg) for h in handles):
        return None
    N, L, R = dsg.samples_per_period, dsg.samples_per_realization, dsg.realizations
    Pt, P = dsg.transient_periods, dsg.periods
    lines = np.asarray(dsg.lines, dtype=np.int64)
    if lines.size and (lines.min() < 1 or 2 * lines.max() >= N):
        return None  # (a design validated by the reader has its lines inside the band)
    # r_full(i) = sum_k A_k sin(2 pi k t / N + phi_ik) over P_t + P periods: its energy and
    # its inner product with x follow from x's DFT at the lines (no (R, N) array):
    # <x, r_full(i)> = Im sum_k A_k exp(j phi_ik) conj(X_k), X_k the DFT of x folded.
    w = dsg.amplitudes[None, :] * np.exp(1j * dsg.phases)  # (R, F)
    e_t = np.full(R, (P + Pt) * (N / 2) * float(np.sum(dsg.amplitudes ** 2)))
    groups, ncc, gain, spectra = [], [], [], []
    try:
        for p, h in zip(plist, handles, strict=True):
            for k, rz in zip(h.keys, h.realizations, strict=True):
                if any(rz.length(s) != L for s in names):
                    return None
                x = rz[reference]
                S = period_spectra(x, N, lines, skip=0, periods=P + Pt)  # (P_t + P, F)
                c = np.imag(np.einsum("rk,k->r", w, np.conj(S.sum(axis=0)))) * (N / 2)
                # (einsum: no BLAS threads, which are slow for these sizes on a loaded
                # machine)
                e_x = float(np.einsum("i,i->", x, x))
                ncc.append(c / np.sqrt(e_x * e_t) if e_x > 0 else np.zeros(R))
                gain.append(c / e_t)
                groups.append((p, k, rz))
                spectra.append(S[Pt:].mean(axis=0))  # the kept periods' mean: R^[r](k)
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
