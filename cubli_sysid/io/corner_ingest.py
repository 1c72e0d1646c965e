"""Corner (multi-input) logs to MIMO FRFs: reading, finding the experiments, estimating.

Logs are corner experiment HDF5 files (``simulate --mode corner``), ROS 2 MCAP files or
rosbag2 directories (the simulator's topics, ``data/channel-maps/corner-simulator.toml``,
or any topics through a channel map) and foreign HDF5 files through a channel map. The
MCAP and foreign logs go through the edge ingest's readers and grid placement
(:func:`cubli_sysid.io.mcap_read.read_signals`, :func:`cubli_sysid.io.grid.place_on_grid`),
so dropped and duplicated samples, jitter and logging pauses are handled as there.

Every experiment ``(r, e)`` of the design is found by matching **all** reference channels
together against the design's ``r_full(r, e)``: the normalised cross-correlation summed
over the channels. In an orthogonal design input 1 plays the same waveform in every
experiment of a realization, so one channel alone cannot tell them apart.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.orthogonal import OrthogonalDesign
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.grid import Segment

#: Inputs, references and outputs of a corner experiment (docs/corner.md).
CORNER_INPUTS = ("u1", "u2", "u3")
CORNER_REFERENCES = ("r1", "r2", "r3")
CORNER_OUTPUTS = ("beta", "gamma", "omega_h1", "omega_h2", "omega_h3", "omega_w1",
                  "omega_w2", "omega_w3")


CORNER_SCHEMA = "cubli-sysid/corner-experiment"


def _schema(path: Path) -> str:
    import h5py

    from cubli_sysid.io.h5safe import heaps_ok

    try:  # (not HDF5, e.g. an MCAP log: no scan of its bytes for heaps)
        if not h5py.is_hdf5(str(path)) or not heaps_ok(path):
            return ""
        with h5py.File(path, "r") as fh:
            s = fh.attrs.get("schema", b"")
            return s.decode() if isinstance(s, bytes) else str(s)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, UnicodeDecodeError):
        return ""


def is_corner_file(path: str | Path) -> bool:
    """True for an HDF5 file with the corner experiment schema."""
    p = Path(path)
    return p.is_file() and _schema(p) == CORNER_SCHEMA


def _has_design3d(path: str | Path) -> bool:
    import h5py

    from cubli_sysid.io.h5safe import heaps_ok

    p = Path(path)
    if not p.is_file() or not heaps_ok(p):
        return False
    try:
        with h5py.File(p, "r") as fh:
            return "design3d" in fh
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        return False


def is_corner_request(paths: Sequence[str | Path], design: object = None,
                      channels: object = None) -> bool:
    """Whether ``estimate`` of these logs is a multi-input (corner) estimate.

    True when a log is a corner experiment file or a segmented-data description
    (:mod:`cubli_sysid.io.segmented`), the design is a multi-input design
    (an :class:`OrthogonalDesign` or a file with ``/design3d``), or the channel map
    maps ``r1`` and ``u1``.
    """
    from cubli_sysid.io.segmented import is_segmented_description

    if any(is_corner_file(p) or is_segmented_description(p) for p in paths):
        return True
    if isinstance(design, OrthogonalDesign):
        return True
    if isinstance(design, (str, Path)) and _has_design3d(design):
        return True
    if isinstance(channels, (str, Path)) and Path(channels).is_file():
        from cubli_sysid.io.files import load_toml

        try:
            sig = load_toml(channels, "channel map").get("signals", {})
        except CubliError:
            return False
        return isinstance(sig, dict) and "r1" in sig and "u1" in sig
    return False


# --------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class ExperimentMatch:
    """Where experiment ``(realization, experiment)`` of the design was found."""

    realization: int
    experiment: int
    segment: int
    start: int
    match: float
    gain: float
    t_start: float | None
    source: str

    def as_dict(self) -> dict:
        """JSON-friendly form."""
        return {"realization": self.realization, "experiment": self.experiment,
                "segment": self.segment, "start_sample": self.start, "match": self.match,
                "gain": self.gain, "t_start": self.t_start, "source": self.source}


def joint_ncc(x: np.ndarray, tmpl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cross-correlation of several channels together, and the joint gain.

    ``x`` (nc, n) and ``tmpl`` (nc, L): at offset k, ``sum_c <x_c[k:k+L], t_c> /
    sqrt(sum_c |x_c[k:k+L]|^2 sum_c |t_c|^2)`` and ``sum_c <x_c[k:k+L], t_c> /
    sum_c |t_c|^2``, both of length ``n - L + 1``.
    """
    from scipy.signal import correlate

    L = tmpl.shape[1]
    c = sum(correlate(x[i], tmpl[i], mode="valid", method="fft") for i in range(x.shape[0]))
    cs = np.concatenate([[0.0], np.cumsum(np.sum(x * x, axis=0))])
    e_win = cs[L:] - cs[:-L]
    e_t = float(np.sum(tmpl * tmpl))
    with np.errstate(divide="ignore", invalid="ignore"):
        ncc = np.where(e_win > 0, c / np.sqrt(np.maximum(e_win, 1e-300) * e_t), 0.0)
    return ncc, c / e_t


def find_experiments(segments: Sequence[Segment], design: OrthogonalDesign,
                     references: Sequence[str], threshold: float | None = None
                     ) -> list[list[ExperimentMatch]]:
    """Locate every experiment of the design by matching all references together.

    Returns
    -------
    list of list of ExperimentMatch
        ``[r][e]`` in design order.

    Raises
    ------
    CubliError
        An experiment that matches nowhere (best joint correlation below ``threshold``,
        default :data:`cubli_sysid.io.segmentation.MATCH_THRESHOLD`), or two experiments
        found overlapping.
    """
    from cubli_sysid.io.segmentation import MATCH_THRESHOLD

    thr = MATCH_THRESHOLD if threshold is None else float(threshold)
    L = design.samples_per_experiment
    refs = tuple(references)
    xs = [np.stack([np.asarray(s.signals[n], dtype=float) for n in refs]) for s in segments]
    out: list[list[ExperimentMatch]] = []
    for r in range(design.realizations):
        row = []
        for e in range(design.experiments):
            tmpl = design.r_full(r, e)
            best, others = None, []
            for si, x in enumerate(xs):
                if x.shape[1] < L:
                    continue
                ncc, gain = joint_ncc(x, tmpl)
                k = int(np.argmax(ncc))
                others.append((si, k, ncc))
                if best is None or ncc[k] > best[0]:
                    best = (float(ncc[k]), si, k, float(gain[k]))
            row.append(_accept(best, others, segments, design, r, e, refs, thr))
        out.append(row)
    _refuse_overlaps([m for row in out for m in row], segments, L)
    return out


def _accept(best: tuple | None, others: list, segments: Sequence[Segment],
            design: OrthogonalDesign, r: int, e: int, refs: tuple[str, ...],
            thr: float) -> ExperimentMatch:
    """The match of experiment (r, e), or the CubliError saying why there is none."""
    L = design.samples_per_experiment
    what = f"design realization {r}, experiment {e}"
    names = "+".join(refs)
    if best is None:
        longest = max((s.length for s in segments), default=0)
        raise CubliError(f"references {names}: no stretch of log is long enough for {what} "
                         f"({L} samples = {design.transient_periods} transient + "
                         f"{design.periods} periods; the longest has {longest}): too few "
                         "periods")
    m, si, k, g = best
    seg = segments[si]
    if m < thr:
        where = f"t = {seg.t0 + k / design.fs:.3f} s" if np.isfinite(seg.t0) else f"sample {k}"
        raise CubliError(f"references {names}: the logged references do not match {what} "
                         f"(best joint normalised correlation {m:.3f} at {where} in "
                         f"{seg.source}; need >= {thr}); wrong design file, channels or "
                         "scale, or the log is cut short?")
    for sj, _kj, ncc in others:
        c = ncc.copy()
        if sj == si:
            c[max(k - L // 2, 0):k + L // 2] = 0.0
        if c.size and c.max() >= thr:
            warnings.warn(f"references {names}: {what} also matches in {segments[sj].source} "
                          f"(joint correlation {c.max():.3f}); using the best match in "
                          f"{seg.source}", CubliWarning, stacklevel=3)
    t_start = seg.t0 + k / design.fs if np.isfinite(seg.t0) else None
    return ExperimentMatch(r, e, si, k, m, g, t_start, seg.source)


def _refuse_overlaps(matches: list[ExperimentMatch], segments: Sequence[Segment],
                     L: int) -> None:
    for i, a in enumerate(matches):
        for b in matches[i + 1:]:
            if a.segment == b.segment and abs(a.start - b.start) < L:
                raise CubliError(
                    f"design experiments (realization {a.realization}, experiment "
                    f"{a.experiment}) and (realization {b.realization}, experiment "
                    f"{b.experiment}) were found overlapping in {segments[a.segment].source}")


# --------------------------------------------------------------------------- logs


@dataclass
class CornerExperiments:
    """The experiments of a multi-input log, cut and in design order.

    Attributes
    ----------
    design : OrthogonalDesign
    experiments : list of list of dict
        ``[r][e]``: the signals of experiment e of realization r, exactly
        ``samples_per_experiment`` samples from its first transient sample.
    quality : dict
        Facts: ``experiments`` (matches), ``dropped``, ``duplicates``, ``jitter``,
        ``segments``, ``trimmed``, ``logs``, ``warnings``.
    """

    design: OrthogonalDesign
    experiments: list[list[dict[str, np.ndarray]]]
    quality: dict = field(default_factory=dict)


def _resolve_design(design: OrthogonalDesign | str | Path | None,
                    corner_files: list[Path]) -> OrthogonalDesign:
    from cubli_sysid.io.design3d import read_design3d

    if isinstance(design, OrthogonalDesign):
        return design
    if design is not None:
        return read_design3d(design)
    if not corner_files:
        raise CubliError("--design is required for MCAP and foreign HDF5 corner logs (a "
                         "design file of 'design --inputs 3' or a corner experiment file)")
    return read_design3d(corner_files[0])


def _same(a: OrthogonalDesign, b: OrthogonalDesign) -> bool:
    return (a.fs == b.fs and a.samples_per_period == b.samples_per_period
            and a.periods == b.periods and a.transient_periods == b.transient_periods
            and np.array_equal(a.lines, b.lines) and a.phases.shape == b.phases.shape
            and np.allclose(a.r(), b.r(), rtol=0, atol=1e-9 * np.abs(a.r()).max()))


def _read_segments(paths: list[Path], design: OrthogonalDesign, channels,  # noqa: ANN001
                   names: tuple[str, ...], max_dropped: int, gap: float | None
                   ) -> tuple[list[Segment], list[dict]]:
    """Segments of every log on the design's grid, and the grid facts of each log."""
    from cubli_sysid.io.channels import read_channel_map
    from cubli_sysid.io.corner_log import read_corner_hdf5
    from cubli_sysid.io.files import data_path
    from cubli_sysid.io.grid import place_on_grid
    from cubli_sysid.io.mcap_common import is_mcap

    chmap = None if channels is None else (
        channels if not isinstance(channels, (str, Path)) else read_channel_map(channels))
    segments: list[Segment] = []
    facts: list[dict] = []
    mcaps = []
    for p in paths:
        if not p.exists():
            raise CubliError(f"log not found: {p}")
        if is_mcap(p):
            mcaps.append(p)
        elif is_corner_file(p):
            res = read_corner_hdf5(p)
            if res.design is not None and not _same(res.design, design):
                raise CubliError(f"{p}: its /design3d differs from the design given (--design)")
            for j, sig in enumerate(res.realizations):
                missing = [n for n in names if n not in sig]
                if missing:
                    raise CubliError(f"{p}:/realizations/{j}: no signal {missing[0]!r} (has "
                                     f"{', '.join(sig)})")
                t0 = float(sig["t"][0]) if "t" in sig and sig["t"].size else float("nan")
                segments.append(Segment({n: sig[n] for n in names}, t0,
                                        f"{p.name}:/realizations/{j}"))
        else:
            if chmap is None:
                raise CubliError(f"{p}: neither a corner experiment file nor MCAP; a foreign "
                                 "HDF5 log needs a channel map (--channels)")
            from cubli_sysid.io.ingest import read_foreign_hdf5

            raw = read_foreign_hdf5(p, chmap.subset(names), design.fs)
            segs, fct = place_on_grid(raw, design.fs, max_dropped, gap, source=p.name)
            segments += segs
            facts.append(fct)
    if mcaps:
        from cubli_sysid.io.mcap_read import read_signals

        cm = chmap or read_channel_map(data_path("channel-maps", "corner-simulator.toml"))
        raw = read_signals(mcaps, cm.subset(names))
        segs, fct = place_on_grid(raw, design.fs, max_dropped, gap,
                                  source=", ".join(p.name for p in mcaps))
        segments += segs
        facts.append(fct)
    return segments, facts


def load_corner_experiments(
    paths: Sequence[str | Path] | str | Path,
    design: OrthogonalDesign | str | Path | None = None,
    channels=None,  # noqa: ANN001 - ChannelMap or path
    inputs: Sequence[str] = CORNER_INPUTS,
    outputs: Sequence[str] = CORNER_OUTPUTS,
    references: Sequence[str] = CORNER_REFERENCES,
    max_dropped: int = 0,
    gap: float | None = None,
) -> CornerExperiments:
    """Read corner logs and cut out every experiment of the design (module docstring).

    Raises
    ------
    CubliError
        A missing log, signal or design, an experiment not found, overlapping experiments,
        or more dropped samples than ``max_dropped`` per signal.
    """
    plist = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not plist:
        raise CubliError("no log given")
    dsg = _resolve_design(design, [p for p in plist if is_corner_file(p)])
    names = tuple(dict.fromkeys((*references, *inputs, *outputs)))
    if len(tuple(references)) != dsg.inputs:
        raise CubliError(f"{len(tuple(references))} reference channel(s) for a design with "
                         f"{dsg.inputs} inputs")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        segments, facts = _read_segments(plist, dsg, channels, names, max_dropped, gap)
        matches = find_experiments(segments, dsg, references)
    L = dsg.samples_per_experiment
    exps = [[{n: np.ascontiguousarray(segments[m.segment].signals[n][m.start:m.start + L])
              for n in names} for m in row] for row in matches]
    q: dict = {"experiments": [m.as_dict() for row in matches for m in row],
               "dropped": {}, "duplicates": {}, "jitter": {}, "segments": [], "trimmed": {},
               "max_dropped": int(max_dropped), "logs": [p.name for p in plist],
               "warnings": []}
    for f in facts:
        for key in ("dropped", "duplicates", "jitter", "trimmed"):
            q[key].update(f.get(key, {}))
        q["segments"] += f.get("segments", [])
    for s, v in q["dropped"].items():
        q["warnings"].append(f"signal {s}: {v['count']} dropped sample(s) interpolated "
                             f"(within --max-dropped {max_dropped})")
    for s, v in q["duplicates"].items():
        if v.get("conflicting"):
            q["warnings"].append(f"signal {s}: {v['conflicting']} conflicting duplicate "
                                 "sample(s) (the last value of each was kept)")
    from cubli_sysid.io.segmentation import GAIN_TOLERANCE

    for m in (m for row in matches for m in row):
        if abs(m.gain - 1) > GAIN_TOLERANCE:
            q["warnings"].append(f"realization {m.realization}, experiment {m.experiment}: "
                                 f"the logged references are {m.gain:.4f} times the "
                                 "design's (check the channel scales)")
    for w in caught:
        if issubclass(w.category, CubliWarning) and str(w.message) not in q["warnings"]:
            q["warnings"].insert(0, str(w.message))
    return CornerExperiments(dsg, exps, q)


# --------------------------------------------------------------------------- estimate


def experiment_spectra(design: OrthogonalDesign, experiments: list[list[dict]],
                       signals: Sequence[str], references: Sequence[str] | None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Period spectra of every experiment at the excited and detection lines.

    Returns
    -------
    Z : ndarray (R, E, P, ns, F)
        ``signals`` at the excited lines.
    Rk : ndarray (R, E, nu, F)
        Period-mean spectra of the logged references (the design's without them).
    Xd : ndarray (R, E, P, ns, D) or None
        ``signals`` at the detection lines (None without detection lines).
    """
    from cubli_sysid.frf.estimator import period_spectra

    N, P, Pt = design.samples_per_period, design.periods, design.transient_periods
    F, det = design.lines.size, design.detection_lines
    refs = tuple(references or ())
    names = (*refs, *signals)
    all_lines = np.concatenate([design.lines, det])
    need = (Pt + P) * N
    R, E = design.realizations, design.experiments
    Z = np.empty((R, E, P, len(signals), F), dtype=complex)
    Xd = np.empty((R, E, P, len(signals), det.size), dtype=complex) if det.size else None
    Rk = np.transpose(design.reference_spectra(), (0, 3, 2, 1)).copy()  # (R, E, nu, F)
    for r in range(R):
        for e in range(E):
            sig = experiments[r][e]
            x = np.stack([np.asarray(sig[n], dtype=float)[:need] for n in names])
            bad = ~np.isfinite(x)
            if bad.any():
                i, k = np.argwhere(bad)[0]
                raise CubliError(f"realization {r}, experiment {e}: signal {names[i]!r} has "
                                 f"a non-finite value at sample {k}")
            X = np.swapaxes(period_spectra(x, N, all_lines, skip=Pt, periods=P), 0, 1)
            Z[r, e] = X[:, len(refs):, :F]
            if refs:
                Rk[r, e] = X[:, :len(refs), :F].mean(axis=0)
            if Xd is not None:
                Xd[r, e] = X[:, len(refs):, F:]
    return Z, Rk, Xd


def estimate_corner_frf(
    exps: CornerExperiments,
    inputs: Sequence[str] = CORNER_INPUTS,
    outputs: Sequence[str] = CORNER_OUTPUTS,
    references: Sequence[str] | None = CORNER_REFERENCES,
    transient: str = "lpm",
) -> FRFData:
    """The MIMO FRF ``inputs -> outputs`` of cut experiments, with the transient check,
    detection-line levels and the summary in ``quality``.

    The design's transient periods are dropped. ``transient="lpm"`` (default): the
    steady-state periods of every experiment through the local polynomial method with the
    FRF transported to each line (:func:`cubli_sysid.frf.mimo.mimo_lpm`: the residual
    transient and the leakage of the slow wander removed, the noise covariance from the
    neighbour bins); ``"skip"``: the period scatter of eq. (27)
    (:func:`cubli_sysid.frf.mimo.mimo_frf_from_spectra`)."""
    from dataclasses import replace

    from cubli_sysid.frf.estimator import TRANSIENT, detection_from_spectra
    from cubli_sysid.frf.mimo import mimo_summary

    d = exps.design
    inputs, outputs = tuple(inputs), tuple(outputs)
    if len(inputs) != d.inputs:
        raise CubliError(f"{len(inputs)} inputs named for a design with {d.inputs}")
    if transient not in TRANSIENT:
        raise CubliError(f"--transient: unknown method {transient!r}; choose "
                         f"{', '.join(TRANSIENT)}")
    signals = (*inputs, *outputs)
    Z, Rk, Xd = experiment_spectra(d, exps.experiments, signals, references)
    q = dict(exps.quality)
    q["warnings"] = list(q.get("warnings", []))
    if transient == "lpm":
        frf = _corner_lpm(d, exps.experiments, signals, Rk, q)
    else:
        frf = _corner_skip(d, Z, signals, Rk, q)
    if Xd is not None:
        R, E, P, ns, D = Xd.shape
        det = detection_from_spectra(Xd.reshape(R * E, P, ns, D), d.fs, d.samples_per_period,
                                     d.detection_lines, signals)
        frf = replace(frf, detection=det)
    frf.quality["summary"] = mimo_summary(frf)
    return frf


def _corner_lpm(d: OrthogonalDesign, experiments: list[list[dict]], signals: tuple,
                Rk: np.ndarray, q: dict) -> FRFData:
    """The LPM branch of :func:`estimate_corner_frf` (signals already checked finite)."""
    from cubli_sysid.frf.mimo import mimo_lpm

    N, Pt = d.samples_per_period, d.transient_periods
    x = np.array([[np.stack([np.asarray(sig[n], dtype=float)[Pt * N:(Pt + d.periods) * N]
                             for n in signals]) for sig in row]
                  for row in experiments])  # (R, E, nz, P N): the steady-state periods
    return mimo_lpm(x, d.fs, d.samples_per_period, d.lines, signals[:d.inputs],
                    signals[d.inputs:], reference=Rk, quality=q,
                    dropped_periods=d.transient_periods)


def _corner_skip(d: OrthogonalDesign, Z: np.ndarray, signals: tuple, Rk: np.ndarray,
                 q: dict) -> FRFData:
    """The period-scatter branch of :func:`estimate_corner_frf`, with the residual-transient
    check of every experiment."""
    from cubli_sysid.frf.mimo import mimo_frf_from_spectra
    from cubli_sysid.io.segmentation import TRANSIENT_THRESHOLD, transient_from_spectra

    q["transient"], q["transient_threshold"] = [], TRANSIENT_THRESHOLD
    for r in range(d.realizations):
        for e in range(d.experiments):
            tc = transient_from_spectra(np.swapaxes(Z[r, e], 0, 1), signals)
            q["transient"].append({k: (None if np.isnan(v) else v) for k, v in tc.items()})
            worst = max(tc, key=lambda s: -np.inf if np.isnan(tc[s]) else tc[s])
            if tc[worst] > TRANSIENT_THRESHOLD:
                q["warnings"].append(
                    f"realization {r}, experiment {e}: residual transient in {worst} "
                    f"(statistic {tc[worst]:.1f}, ~1 expected); more transient periods are "
                    "advisable")
    return mimo_frf_from_spectra(Z, d.fs, d.samples_per_period, d.lines, signals[:d.inputs],
                                 signals[d.inputs:], reference=Rk, quality=q)


def estimate_corner_logs(
    paths: Sequence[str | Path],
    design: OrthogonalDesign | str | Path | None = None,
    channels=None,  # noqa: ANN001 - ChannelMap or path
    outputs: Sequence[str] | None = None,
    max_dropped: int = 0,
    transient: str = "lpm",
    design_out: list | None = None,
) -> FRFData:
    """``estimate`` of multi-input logs: corner logs, or already-segmented arrays.

    ``transient`` (``"lpm"`` or ``"skip"``) is that of :func:`estimate_corner_frf`. The
    design of corner logs is appended to ``design_out`` if given (segmented data have
    none).

    Corner logs (:func:`load_corner_experiments`) give the FRF from ``u1..u3`` to
    ``outputs`` (default :data:`CORNER_OUTPUTS`; the edge's default output names are taken
    as "not given"). A segmented-data description (a TOML file, see
    :mod:`cubli_sysid.io.segmented`) names its own arrays, inputs and outputs. Every
    quality warning is also issued as a :class:`CubliWarning`.
    """
    from cubli_sysid.frf.data import OUTPUTS_DEFAULT
    from cubli_sysid.io.segmented import estimate_segmented, is_segmented_description

    plist = [Path(p) for p in paths]
    if any(is_segmented_description(p) for p in plist):
        if len(plist) != 1:
            raise CubliError("a segmented-data description is estimated alone (one file)")
        frf = estimate_segmented(plist[0], transient=transient)
    else:
        outs = CORNER_OUTPUTS if outputs is None or tuple(outputs) == OUTPUTS_DEFAULT \
            else tuple(outputs)
        exps = load_corner_experiments(plist, design=design, channels=channels, outputs=outs,
                                       max_dropped=max_dropped)
        frf = estimate_corner_frf(exps, outputs=outs, transient=transient)
        if design_out is not None:
            design_out.append(exps.design)
    for w in frf.quality.get("warnings", []):
        warnings.warn(w, CubliWarning, stacklevel=2)
    return frf
