"""HTML and PDF reports of an FRF estimate and (optionally) a parametric fit.

The report is built in three separate steps:

1. :func:`build_report` collects the content as data (:class:`ReportContent`: sections of
   paragraphs, tables and plot specifications) from an :class:`~cubli_sysid.frf.FRFData`, an
   optional fit dict (the fit JSON of ``docs/fit.md``), an optional design and
   experiment. :func:`collect_report` reads those from files first.
2. :func:`render_html` turns the content into one self-contained HTML page (inline CSS,
   figures as base64 PNG, no external reference of any kind: it opens offline).
3. :func:`render_pdf` draws the same content with matplotlib's ``PdfPages``: text pages for
   paragraphs and tables, one page per figure.

:func:`write_report` does all three for the ``report`` command and writes atomically.
Reports are deterministic: the same inputs give the same bytes (no timestamps).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import textwrap
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .errors import CubliError, CubliWarning
from .excitation import Design, crest_factor
from .frf import FRFData
from .io.files import sha256_file
from .models import NOMINAL, OUTPUT_UNITS, OUTPUTS, PARAM_INFO, EdgeParams

FIT_SCHEMA = "cubli-sysid/fit"

#: Coverage of the variance-ratio band drawn when there is no nonlinear distortion.
RATIO_BAND_COVERAGE = 0.90

#: Metadata keys of an experiment that may hold the simulator's true parameters.
TRUTH_KEYS = ("true_params", "true_parameters", "params_true", "plant_params", "params")


# --------------------------------------------------------------------------- content model


@dataclass(frozen=True)
class Table:
    """A table of preformatted strings.

    Attributes
    ----------
    key : str
        Identifier (the HTML ``id``).
    title : str
    header : tuple of str
    rows : tuple of tuple of str
    """

    key: str
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Plot:
    """A figure to draw: ``plots.PLOTTERS[kind](**data)``.

    Attributes
    ----------
    key : str
        Identifier (the HTML ``id``).
    title : str
        Short title (the image's alt text).
    caption : str
    kind : str
        One of :data:`cubli_sysid.plots.PLOTTERS`.
    data : dict
        Keyword arguments of the plot function (arrays and strings).
    """

    key: str
    title: str
    caption: str
    kind: str
    data: dict


@dataclass(frozen=True)
class Section:
    """A report section: paragraphs, then tables, then plots."""

    key: str
    title: str
    paragraphs: tuple[str, ...] = ()
    tables: tuple[Table, ...] = ()
    plots: tuple[Plot, ...] = ()


@dataclass(frozen=True)
class SourceFile:
    """An input file of the report: its role, name (no directory), SHA-256 and writer."""

    role: str
    name: str
    sha256: str
    tool_version: str | None = None


@dataclass(frozen=True)
class ReportContent:
    """Everything a report shows, as data (see :func:`build_report`)."""

    title: str
    sections: tuple[Section, ...]
    warnings: tuple[str, ...] = ()

    @property
    def plots(self) -> tuple[Plot, ...]:
        """All plots, in order."""
        return tuple(p for s in self.sections for p in s.plots)

    @property
    def tables(self) -> tuple[Table, ...]:
        """All tables, in order."""
        return tuple(t for s in self.sections for t in s.tables)

    def section(self, key: str) -> Section:
        """The section with identifier ``key``."""
        for s in self.sections:
            if s.key == key:
                return s
        raise KeyError(key)


@dataclass(frozen=True)
class ReportSummary:
    """What :func:`write_report` wrote."""

    path: Path
    format: str
    figures: int
    tables: int
    pages: int | None
    warnings: tuple[str, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------- formatting


def _num(v, digits: int = 4) -> str:
    """Format a number with ``digits`` significant digits; None/NaN as an en dash."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(x):
        return "–" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return f"{x:.{digits}g}"


def _pct(v) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:+.2f} %"


def _value_text(v, limit: int | None = None) -> str:
    """Readable text of a JSON-like value (lists, dicts, numbers, strings)."""
    if isinstance(v, (Mapping, list, tuple, np.ndarray)) and len(v) == 0:
        s = "none"
    elif isinstance(v, Mapping):
        s = "; ".join(f"{k}={_value_text(x)}" for k, x in v.items())
    elif isinstance(v, (list, tuple, np.ndarray)):
        items = list(np.asarray(v, dtype=object).ravel()) if isinstance(v, np.ndarray) else v
        s = ", ".join(_value_text(x) for x in items)
        s = f"[{s}]"
    elif isinstance(v, (float, int, np.floating, np.integer, bool)) or v is None:
        s = _num(v)
    else:
        s = str(v)
    if limit is not None and len(s) > limit:
        s = s[: limit - 1] + "…"
    return s


# --------------------------------------------------------------------------- computations


def variance_ratio_band(
    realizations: int, periods: int, coverage: float = RATIO_BAND_COVERAGE
) -> tuple[float, float] | None:
    """Central range of ``var_total / var_noise`` for a line without nonlinear distortion.

    With circular complex Gaussian noise, the total variance of ``G_hat`` (scatter of R
    realization means) has ``2 (R - 1)`` real degrees of freedom and the noise variance
    (scatter of the periods) ``2 R (P - 1)``; both estimate the same variance when there is
    no stochastic nonlinear distortion, and they are independent, so their ratio follows an
    F distribution ``F(2 (R - 1), 2 R (P - 1))`` (to first order in the noise).

    Parameters
    ----------
    realizations, periods : int
        R and P of the estimate.
    coverage : float
        Probability inside the range (central).

    Returns
    -------
    (lo, hi) or None
        Linear ratio quantiles; None when R < 2 or P < 2 (no variance estimate).
    """
    from scipy.stats import f as f_dist

    if realizations < 2 or periods < 2:
        return None
    d1, d2 = 2 * (realizations - 1), 2 * realizations * (periods - 1)
    a = 0.5 * (1.0 - coverage)
    lo, hi = f_dist.ppf([a, 1.0 - a], d1, d2)
    return float(lo), float(hi)


def fitted_params(fit: Mapping) -> EdgeParams:
    """The EdgeParams of a fit dict (nominal for any field the fit does not name)."""
    params = fit.get("parameters", {})
    known = {k: float(v["value"]) for k, v in params.items() if k in PARAM_INFO}
    try:
        return NOMINAL.replace(**known)
    except CubliError as exc:
        raise CubliError(f"fit parameters are not a valid edge model: {exc}") from None


def model_frf(fit: Mapping, frf: FRFData) -> dict[str, np.ndarray]:
    """Model FRF of the fitted parameters at the FRF's lines, per FRF output name.

    The sampled-data model (zero-order hold at ``frf.fs``, with the fitted delay ``tau``) is
    used unless the fit's ``model`` string says ``continuous``. Outputs of the FRF that the
    edge model does not have (generic mode) get no model.
    """
    from .models import frf_continuous, frf_sampled

    p = fitted_params(fit)
    if "continuous" in str(fit.get("model", "")).lower():
        Gm = frf_continuous(p, frf.f)
    else:
        Gm = frf_sampled(p, frf.f, frf.fs)
    return {name: Gm[OUTPUTS.index(name)] for name in frf.outputs if name in OUTPUTS}


# --------------------------------------------------------------------------- fit validation


def _finite_or_none(doc: Mapping, key: str, origin: str):
    v = doc.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CubliError(f"{origin}: {key!r} must be a number, got {v!r}")
    return float(v)


def validate_fit(doc, origin: str = "fit") -> dict:
    """Check the parts of a fit dict the report uses; returns it unchanged.

    Raises
    ------
    CubliError
        Wrong schema, or parameters / correlation of the wrong shape or type.
    """
    if not isinstance(doc, dict):
        raise CubliError(f"{origin}: not a JSON object")
    schema = doc.get("schema")
    if schema != FIT_SCHEMA:
        raise CubliError(f"{origin}: not a cubli-sysid fit (schema {schema!r}, "
                         f"expected {FIT_SCHEMA!r})")
    version = doc.get("schema_version", 1)
    if not isinstance(version, int) or version > 1:
        raise CubliError(f"{origin}: schema_version {version!r} is not one this tool reads")
    params = doc.get("parameters")
    if not isinstance(params, dict) or not params:
        raise CubliError(f"{origin}: 'parameters' must be a non-empty object")
    for name, p in params.items():
        where = f"{origin}: parameters.{name}"
        if not isinstance(p, dict):
            raise CubliError(f"{where} must be an object with 'value'")
        for key in ("value", "std", "nominal"):
            v = p.get(key)
            if key == "value" and v is None:
                raise CubliError(f"{where}: missing 'value'")
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise CubliError(f"{where}.{key} must be a number, got {v!r}")
    for key in ("cost", "expected_cost", "cost_std"):
        _finite_or_none(doc, key, origin)
    corr = doc.get("correlation")
    if corr is not None:
        if not isinstance(corr, dict):
            raise CubliError(f"{origin}: 'correlation' must be an object")
        names = corr.get("names", [])
        matrix = corr.get("matrix", [])
        try:
            M = np.asarray(matrix, dtype=float)
        except (TypeError, ValueError):
            raise CubliError(f"{origin}: correlation.matrix is not numeric") from None
        if not isinstance(names, list) or (names and M.shape != (len(names), len(names))):
            raise CubliError(f"{origin}: correlation.matrix has shape {M.shape} for "
                             f"{len(names) if isinstance(names, list) else '?'} names")
    return doc


def read_fit(path: str | Path) -> dict:
    """Read and check a fit JSON file (see :func:`validate_fit`)."""
    from .io.files import check_input_file

    p = check_input_file(path, "fit")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CubliError(f"{p}: not a UTF-8 text file (expected a fit JSON)") from None
    except json.JSONDecodeError as exc:
        raise CubliError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    validate_fit(doc, str(p))
    try:
        fitted_params(doc)
    except CubliError as exc:
        raise CubliError(f"{p}: {exc}") from None
    return doc


# --------------------------------------------------------------------------- building


def _check_design(design: Design, frf: FRFData, origin: str) -> None:
    if design.samples_per_period != frf.samples_per_period or \
            abs(design.fs - frf.fs) > 1e-9 * frf.fs:
        raise CubliError(
            f"{origin}: the design (fs {design.fs} Hz, N {design.samples_per_period}) does "
            f"not belong to the FRF (fs {frf.fs} Hz, N {frf.samples_per_period})")


def _design_rows(frf: FRFData, design: Design | None) -> list[tuple[str, str]]:
    f = np.asarray(frf.f, dtype=float)
    N, fs = frf.samples_per_period, frf.fs
    rows = [
        ("sample rate fs", f"{_num(fs)} Hz"),
        ("samples per period N", str(N)),
        ("frequency resolution fs/N", f"{_num(fs / N)} Hz"),
        ("band (lines in the FRF)", f"{_num(f.min())} – {_num(f.max())} Hz"
         if f.size else "–"),
        ("lines F", str(f.size)),
        ("realizations R (in the FRF)", str(frf.realizations)),
        ("periods P (in the FRF)", str(frf.periods)),
    ]
    if design is None:
        rows.append(("design", "not in the file (rms, crest factor, durations unknown)"))
        return rows
    r = design.r()
    rms = np.sqrt(np.mean(r**2, axis=1))
    cf = crest_factor(r)
    peak = np.max(np.abs(r), axis=1)
    rows += [
        ("design lines", f"{design.lines.size} (bins {design.lines[0]} – {design.lines[-1]}, "
                         f"{_num(design.f[0])} – {_num(design.f[-1])} Hz)"),
        ("detection lines", str(design.detection_lines.size)),
        ("design realizations / periods / transient periods",
         f"{design.realizations} / {design.periods} / {design.transient_periods}"),
        ("rms of r", f"{_num(rms.mean())} A" if np.ptp(rms) < 1e-9 * rms.max()
         else f"{_num(rms.min())} – {_num(rms.max())} A"),
        ("peak of r", f"{_num(peak.min())} – {_num(peak.max())} A"),
        ("crest factor per realization", ", ".join(_num(c, 3) for c in cf)),
        ("seed", _num(design.seed)),
    ]
    return rows


def _duration_rows(frf: FRFData, design: Design | None) -> list[tuple[str, str]]:
    T_p = frf.samples_per_period / frf.fs
    rows = [("period", f"{_num(T_p)} s"),
            ("steady-state data used (R P periods)",
             f"{_num(frf.realizations * frf.periods * T_p)} s")]
    if design is not None:
        rows += [("one realization (with transients)",
                  f"{_num(design.samples_per_realization / design.fs)} s"),
                 ("whole experiment (R realizations back to back)",
                  f"{_num(design.duration)} s")]
    return rows


def _frf_stats_table(frf: FRFData, band) -> Table:
    rows = []
    for i, name in enumerate(frf.outputs):
        vt, vn = frf.var_total[i], frf.var_noise[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_db = 10 * np.log10(vt / vn)
        snr = frf.snr_db[i]
        neg = int(np.sum(vt < vn))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = vt / vn
        inside = ("–" if band is None else
                  str(int(np.sum((ratio >= band[0]) & (ratio <= band[1])))))
        rows.append((name, g_unit_of(name, frf.input),
                     _num(np.nanmedian(snr[np.isfinite(snr)]) if np.any(np.isfinite(snr))
                          else None, 3),
                     _num(np.nanmin(snr[np.isfinite(snr)]) if np.any(np.isfinite(snr))
                          else None, 3),
                     _num(np.median(ratio_db[np.isfinite(ratio_db)])
                          if np.any(np.isfinite(ratio_db)) else None, 3),
                     f"{neg} of {vt.size}", inside))
    head = ("output", "unit of G", "median SNR [dB]", "min SNR [dB]",
            "median total/noise var. [dB]", "lines total < noise",
            f"lines in {int(100 * RATIO_BAND_COVERAGE)} % range")
    return Table("frf-stats", "FRF quality per output", head, tuple(rows))


def g_unit_of(output: str, input_name: str = "u") -> str:
    """Unit of the FRF ``input -> output`` from the signal units (A for u and r)."""
    from .io.hdf5 import SIGNAL_UNITS
    from .plots import g_unit

    return g_unit(SIGNAL_UNITS.get(output, OUTPUT_UNITS.get(output, "")),
                  SIGNAL_UNITS.get(input_name, "") or "input unit")


#: Quality entries shown in tables of their own (or already in the FRF table).
_QUALITY_TABLED = ("realizations", "transient", "summary")


def _quality_rows(quality: Mapping) -> list[tuple[str, str]]:
    rows = []
    for k, v in quality.items():
        if k in _QUALITY_TABLED and isinstance(quality.get("realizations"), list):
            continue
        if isinstance(v, Mapping | list | tuple) and not v:
            v = "none"
        rows.append((str(k), _value_text(v)))
    return rows


def _utc(t) -> str:
    import datetime as _dt

    try:
        return _dt.datetime.fromtimestamp(float(t), _dt.UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    except (TypeError, ValueError, OverflowError, OSError):
        return _value_text(t)


def _realization_table(quality: Mapping) -> Table | None:
    """Where each realization was found in the logs, how well it matched, its transient."""
    reals = quality.get("realizations")
    if not isinstance(reals, list) or not reals or not all(isinstance(r, Mapping) for r in reals):
        return None
    trans = quality.get("transient")
    trans = trans if isinstance(trans, list) and len(trans) == len(reals) else [None] * len(reals)
    rows = []
    for r, t in zip(reals, trans, strict=True):
        worst = (max((float(v) for v in t.values() if isinstance(v, int | float)), default=None)
                 if isinstance(t, Mapping) else None)
        start = r.get("t_start")
        rows.append((
            _value_text(r.get("realization", "")), _value_text(r.get("source", "")),
            _utc(start) + " UTC" if isinstance(start, int | float) and start > 1e8
            else _num(start), _value_text(r.get("start_sample", "")),
            _num(r.get("match")), _num(r.get("gain")), _num(worst, 3),
        ))
    threshold = quality.get("transient_threshold")
    title = "Realizations found in the logs"
    if threshold is not None:
        title += f" (first-period transient ratio warns above {_num(threshold, 3)})"
    return Table("realizations", title,
                 ("realization", "log", "start", "start sample", "match", "reference gain",
                  "first-period ratio"), tuple(rows))


def _quality_warnings(quality: Mapping) -> list[str]:
    """Quality entries whose key says warning and whose value is set."""
    out = []
    for k, v in quality.items():
        if "warn" not in str(k).lower() or not v:
            continue
        if isinstance(v, (list, tuple)):
            out += [f"data quality: {x}" for x in v if x]
        elif isinstance(v, bool):
            out.append(f"data quality: {k}")
        else:
            out.append(f"data quality: {k}: {_value_text(v)}")
    return out


def _truth(experiment) -> dict[str, float]:
    if experiment is None:
        return {}
    meta = experiment.metadata or {}
    for key in TRUTH_KEYS:
        d = meta.get(key)
        if isinstance(d, Mapping):
            vals = {k: float(v) for k, v in d.items()
                    if k in PARAM_INFO and isinstance(v, (int, float)) and not isinstance(v, bool)}
            if vals:
                return vals
    return {}


def _linear_truth(experiment, truth: Mapping[str, float]) -> dict[str, float]:
    """The simulator's linear-model truth (C_w plus the Coulomb friction's Bussgang gain),
    when it differs from the physical truth."""
    if experiment is None or not truth:
        return {}
    d = (experiment.metadata or {}).get("true_params_linear")
    if not isinstance(d, Mapping):
        return {}
    vals = {k: float(v) for k, v in d.items()
            if k in PARAM_INFO and isinstance(v, (int, float)) and not isinstance(v, bool)}
    return vals if any(vals.get(k) != truth.get(k) for k in ("C_w", "C_c")) else {}


def _t95_text(fit: Mapping) -> str:
    unc = fit.get("uncertainty") if isinstance(fit.get("uncertainty"), Mapping) else {}
    t95, dof, method = unc.get("t95"), unc.get("dof"), unc.get("method")
    if not isinstance(t95, int | float) or isinstance(t95, bool):
        return ""
    if dof:
        return (f"The std come from the scatter of the {int(dof) + 1} realizations "
                f"({method}; {int(dof)} degrees of freedom), so a 95 % interval is "
                f"+-{_num(t95, 3)} std (Student t), as in the '95 % +-' column.")
    return "A 95 % interval is +-1.96 std ('95 % +-' column)."


def _param_table(fit: Mapping, truth: Mapping[str, float],
                 linear: Mapping[str, float] | None = None) -> Table:
    params = fit["parameters"]
    order = [n for n in PARAM_INFO if n in params] + [n for n in params if n not in PARAM_INFO]
    nominal_all = NOMINAL.as_dict()
    unc = fit.get("uncertainty") if isinstance(fit.get("uncertainty"), Mapping) else {}
    t95 = unc.get("t95")
    t95 = float(t95) if isinstance(t95, int | float) and not isinstance(t95, bool) else None
    head = ["name", "free", "value", "std"] + (["95 % +-"] if t95 else []) + [
        "rel. std", "nominal", "change", "unit"]
    # with a linear-model truth, the z-scores against it are the ones that mean something
    if truth:
        head += ["truth"] + ([] if linear else ["(value-truth)/std"])
    if linear:
        head += ["linear truth", "(value-linear)/std"]
    rows = []
    for name in order:
        p = params[name]
        v = float(p["value"])
        std = p.get("std")
        free = p.get("free", std is not None)
        nom = p.get("nominal", nominal_all.get(name))
        unit = p.get("unit") or (PARAM_INFO[name].unit if name in PARAM_INFO else "")
        rel = std / abs(v) if std is not None and v != 0 else None
        change = (v - nom) / nom if nom not in (None, 0) else None
        row = [name, "free" if free else "fixed", _num(v), _num(std) if std is not None else
               "fixed" if not free else "–"]
        if t95:
            row.append(_num(t95 * std) if std is not None else "–")
        row += [_pct(rel).lstrip("+") if rel is not None else "–",
                _num(nom), _pct(change), unit]
        if truth:
            t = truth.get(name)
            row.append(_num(t))
            if not linear:
                row.append(_num((v - t) / std, 3)
                           if t is not None and std not in (None, 0) else "–")
        if linear:
            t = linear.get(name)
            row += [_num(t), _num((v - t) / std, 3)
                    if t is not None and std not in (None, 0) else "–"]
        rows.append(tuple(row))
    return Table("parameters", "Fitted parameters", tuple(head), tuple(rows))


def _cost_table(fit: Mapping) -> tuple[Table, str]:
    cost = fit.get("cost")
    exp = fit.get("expected_cost")
    sd = fit.get("cost_std")
    z = (cost - exp) / sd if None not in (cost, exp, sd) and sd > 0 else None
    verdict = fit.get("verdict")
    rows = [("cost V_ML", _num(cost)), ("expected cost (correct model)", _num(exp)),
            ("spread of the cost (std)", _num(sd)),
            ("(cost - expected) / std", _num(z, 3)),
            ("verdict", str(verdict) if verdict is not None else "not stated by the fit"),
            ("weighting", _value_text(fit.get("weight"))),
            ("model", _value_text(fit.get("model"))),
            ("outputs fitted", _value_text(fit.get("outputs"))),
            ("lines", str(len(fit["lines"])) if isinstance(fit.get("lines"), list)
             else _value_text(fit.get("lines"))),
            ("free parameters", str(sum(1 for p in fit["parameters"].values()
                                        if p.get("free", p.get("std") is not None)))),
            ("converged", _value_text(fit.get("converged"))),
            ("optimiser message", _value_text(fit.get("message")))]
    if verdict is None:
        text = "The fit states no verdict."
    else:
        text = f"Cost validation: {verdict}."
    if None not in (cost, exp):
        text += (f" The cost is {_num(cost)}; a correct model gives {_num(exp)}"
                 + (f" ± {_num(sd)} (one std)" if sd is not None else "")
                 + (f", so the cost lies {_num(abs(z), 2)} std "
                    f"{'above' if z > 0 else 'below'} its expectation." if z is not None
                    else "."))
    return Table("cost", "Cost validation", ("quantity", "value"), tuple(rows)), text


def _detection_section(frf: FRFData) -> Section:
    """Nonlinear-distortion detection at the design's unexcited lines (random-odd analysis)."""
    from .io.hdf5 import SIGNAL_UNITS

    det = frf.detection
    summ = det.summary()

    def db(v) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v:.1f}"

    rows = tuple((name, db(v["odd_db"]), str(v["odd_lines"]), db(v["even_db"]),
                  str(v["even_lines"])) for name, v in summ.items())
    table = Table("detection-ratios", "Detection lines: median power over noise",
                  ("signal", "odd lines [dB]", "odd count", "even lines [dB]", "even count"),
                  rows)
    excited = {frf.input: frf.U_R} | {o: frf.Y_R[i] for i, o in enumerate(frf.outputs)}
    names = [s for s in det.signals if s in excited]
    plot = Plot(
        key="detection-levels", title="detection lines",
        caption=("Per signal: level at the excited lines |X_R| (black), the power of the "
                 "period-mean spectrum at the unexcited odd (red) and even (blue) detection "
                 "lines, and the noise variance of that period mean (grey), in dB."),
        kind="detection",
        data=dict(signals=names, f_excited=np.asarray(frf.f), excited=excited,
                  f_detection=np.asarray(det.f), odd=det.odd,
                  power={s: det.power[det.signal_index(s)] for s in names},
                  noise={s: det.noise[det.signal_index(s)] for s in names},
                  units={s: SIGNAL_UNITS.get(s, "") for s in names},
                  title="nonlinear distortion at the detection lines"),
    )
    para = (
        f"The design leaves {int(det.odd.sum())} odd and {int(det.even.sum())} even bins "
        "inside the band unexcited. A linear system puts only noise there: the power of the "
        "period-mean spectrum then equals its noise variance (sample variance over the "
        "periods / P), a ratio of about 0 dB. Power above the noise at odd detection lines "
        "reveals odd nonlinear distortion (e.g. a cubic term, friction), at even lines even "
        "distortion (e.g. a square term, asymmetry). With few lines the medians scatter by "
        "a dB or two.")
    return Section("detection", "Nonlinear distortion at the detection lines", (para,),
                   (table,), (plot,))


def build_report(
    frf: FRFData,
    fit: Mapping | None = None,
    design: Design | None = None,
    experiment=None,
    time_data: Mapping[str, np.ndarray] | None = None,
    sources: Sequence[SourceFile] = (),
    title: str | None = None,
    realization: int = 0,
) -> ReportContent:
    """Collect the content of a report, as data.

    Parameters
    ----------
    frf : FRFData
    fit : dict, optional
        A fit dict (fit JSON, ``docs/fit.md``); without it the report covers the FRF alone.
    design : Design, optional
        The experiment design (from the FRF or experiment file).
    experiment : io.hdf5.Experiment, optional
        Time-domain data; its realization ``realization`` is shown.
    time_data : mapping signal -> ndarray, optional
        One realization's signals, when there is no ``experiment`` (e.g. stored in the FRF
        file); sample 0 is the first transient sample.
    sources : sequence of SourceFile
        The input files (names and hashes, for reproducibility).
    title : str, optional

    Returns
    -------
    ReportContent
    """
    warns: list[str] = []
    band = variance_ratio_band(frf.realizations, frf.periods)
    design = design if design is not None else getattr(experiment, "design", None)
    if design is not None:
        _check_design(design, frf, "design")
        if not set(np.asarray(frf.lines).tolist()) <= set(design.lines.tolist()):
            warns.append("the FRF has lines the design does not excite")
    warns += _quality_warnings(frf.quality)

    # ---- experiment summary
    exp_paras = [
        f"FRF from {frf.input} to {', '.join(frf.outputs)} at {frf.f.size} lines, estimated "
        f"from R = {frf.realizations} realizations of P = {frf.periods} periods "
        "(paper eqs. 26-30).",
    ]
    if band is not None:
        exp_paras.append(
            f"SNR is 10 log10(|G|^2 / var_total). 'Lines in {int(100 * RATIO_BAND_COVERAGE)} % "
            "range' counts lines whose total-over-noise variance ratio lies where it would "
            f"fall {int(100 * RATIO_BAND_COVERAGE)} % of the time without nonlinear "
            "distortion (see the frequency-response section).")
    if fit is None:
        exp_paras.append("No fit was given: the report covers the FRF alone.")
    exp_tables = [
        Table("design", "Excitation design", ("quantity", "value"),
              tuple(_design_rows(frf, design))),
        Table("durations", "Durations", ("quantity", "value"),
              tuple(_duration_rows(frf, design))),
        _frf_stats_table(frf, band),
    ]
    if frf.quality:
        real_table = _realization_table(frf.quality)
        if real_table is not None:
            exp_tables.append(real_table)
        exp_tables.append(Table("quality", "Data quality", ("item", "value"),
                                tuple(_quality_rows(frf.quality))))
    else:
        exp_paras.append("The FRF file records no data-quality facts.")

    # ---- model
    G_model: dict[str, np.ndarray] = {}
    fit_outputs: list[str] = []
    if fit is not None:
        G_model = model_frf(fit, frf)
        fit_outputs = [str(o) for o in fit.get("outputs", []) or []]
        lines = fit.get("lines")
        if isinstance(lines, list) and sorted(int(x) for x in lines) != sorted(
                np.asarray(frf.lines).tolist()):
            warns.append("the fit was made on other lines than this FRF has")
        for o in fit_outputs:
            if o not in frf.outputs:
                warns.append(f"the fit used output {o!r}, which this FRF does not have")

    # ---- Fig. 8 per output
    ratio_txt = ("" if band is None else
                 f" The grey band is the {int(100 * RATIO_BAND_COVERAGE)} % range of the ratio "
                 f"if there were no nonlinear distortion (F distribution with "
                 f"{2 * (frf.realizations - 1)} and {2 * frf.realizations * (frf.periods - 1)} "
                 f"degrees of freedom): with R = {frf.realizations} the total variance is "
                 "itself uncertain, and points below 0 dB (open red markers, a negative "
                 "nonlinear-variance estimate) are expected by chance.")
    frf_plots = []
    for i, name in enumerate(frf.outputs):
        unit = g_unit_of(name, frf.input)
        gm = G_model.get(name)
        note = ""
        if gm is not None and fit_outputs and name not in fit_outputs:
            note = " (model not fitted to this output)"
        frf_plots.append(Plot(
            key=f"fig8-{name}", title=f"Fig. 8: {frf.input} -> {name}",
            caption=(f"{frf.input} -> {name}: measured |G| (green), total std (red), noise "
                     f"std (light blue)" + (", fitted model (blue) and |G - G_model| (purple)"
                                            if gm is not None else "")
                     + f"; phase; total over noise variance.{note}"),
            kind="frf",
            data=dict(f=np.asarray(frf.f), G=frf.G[i], var_total=frf.var_total[i],
                      var_noise=frf.var_noise[i], G_model=gm, output=name, unit=unit,
                      band=band, title=f"{frf.input} -> {name}{note}",
                      model_label="model (not fitted to this output)" if note
                      else "fitted model",
                      band_label=f"{int(100 * RATIO_BAND_COVERAGE)} % range if there were no "
                                 "nonlinear distortion"),
        ))
    frf_section = Section(
        "frf", "Frequency response (paper Fig. 8)",
        paragraphs=("Per output: the magnitude of the measured FRF with its total and noise "
                    "standard deviations (the gap between them is the stochastic nonlinear "
                    "distortion)" + (", the model FRF of the fitted parameters (sampled-data, "
                                     "zero-order hold at fs) and the absolute error"
                                     if G_model else "")
                    + "; the phase; and the ratio of total to noise variance in dB."
                    + ratio_txt,),
        plots=tuple(frf_plots),
    )

    # ---- time domain
    sections = []
    t_signals = None
    if experiment is not None:
        k = min(max(realization, 0), len(experiment.realizations) - 1)
        t_signals, t_units, t_label = (experiment.realizations[k], experiment.units,
                                       f"realization {k}")
    elif time_data is not None:
        from .io.hdf5 import SIGNAL_UNITS

        t_signals, t_units, t_label = time_data, SIGNAL_UNITS, "realization 0"
    if t_signals:
        from .io.hdf5 import SIGNAL_UNITS

        order = [s for s in SIGNAL_UNITS if s in t_signals] + \
                [s for s in t_signals if s not in SIGNAL_UNITS]
        n = len(next(iter(t_signals.values())))
        fs = frf.fs
        trans = (design.transient_periods * design.samples_per_period / fs
                 if design is not None else None)
        time_plot = Plot(
            key="time", title=f"time domain, {t_label}",
            caption=(f"Time signals of {t_label} at fs = {_num(fs)} Hz; the shaded span is "
                     "the transient periods (dropped by the estimator), thin lines mark "
                     "periods."),
            kind="time",
            data=dict(t=np.arange(n) / fs, signals={s: t_signals[s] for s in order},
                      units={s: t_units.get(s, "") for s in order}, transient_end=trans,
                      period=frf.samples_per_period / fs,
                      title=f"time domain, {t_label}"),
        )
        sections_time = Section("time", "Time domain", plots=(time_plot,))
    else:
        sections_time = None
        exp_paras.append("No time-domain data: the FRF file holds none and no experiment "
                         "file was given (--experiment).")

    sections.append(Section("experiment", "Experiment summary", tuple(exp_paras),
                            tuple(exp_tables)))
    sections.append(frf_section)
    if frf.detection is not None:
        sections.append(_detection_section(frf))
    if sections_time is not None:
        sections.append(sections_time)

    # ---- fit
    truth = _truth(experiment)
    if fit is not None:
        cost_table, verdict_text = _cost_table(fit)
        fit_paras = [verdict_text]
        if not fit.get("converged", True):
            warns.append("the fit did not converge: "
                         f"{_value_text(fit.get('message', 'no message'))}")
        within = bool((fit.get("validation") or {}).get("within_nonlinear"))
        if str(fit.get("verdict", "")).lower() == "model error" and not within:
            warns.append("cost validation: model error (the cost is far above its "
                         "expectation for a correct model)")
        for w in fit.get("warnings") or []:
            warns.append(f"fit: {_value_text(w)}")
        if t95_text := _t95_text(fit):
            fit_paras.append(t95_text)
        if truth:
            fit_paras.append("The experiment records the simulator's true parameters; they "
                             "are shown beside the estimates.")
        linear = _linear_truth(experiment, truth)
        if linear:
            fit_paras.append(
                "The simulated wheel has Coulomb friction, which no linear model holds. The "
                "best linear approximation sees it as extra viscous friction, its Bussgang "
                "gain E[T_c omega_w]/E[omega_w^2] over the recorded wheel speeds: the "
                "'linear truth' column has C_w = "
                f"{_num(linear.get('C_w'))} N m s/rad. Bussgang's gain is exact for a static "
                "nonlinearity with a Gaussian input in open loop; inside the balancing loop it "
                "is an approximation of the best linear model (good to a few per cent), so "
                "read that column's z-scores with this in mind.")
        plots_fit = []
        corr = fit.get("correlation") or {}
        names = list(corr.get("names", []) or [])
        if names:
            plots_fit.append(Plot(
                key="correlation", title="parameter correlation",
                caption="Correlation matrix of the free parameters' estimates.",
                kind="correlation",
                data=dict(names=names, matrix=np.asarray(corr["matrix"], dtype=float)),
            ))
        else:
            fit_paras.append("The fit has no correlation matrix (fewer than one free "
                             "parameter or not recorded).")
        sections.append(Section("fit", "Parametric fit", tuple(fit_paras),
                                (_param_table(fit, truth, linear), cost_table), tuple(plots_fit)))

    # ---- reproducibility
    rep_rows: list[tuple[str, str]] = [("report tool version", f"cubli-sysid {__version__}")]
    for s in sources:
        rep_rows.append((f"{s.role} file", s.name))
        rep_rows.append((f"{s.role} SHA-256", s.sha256))
        if s.tool_version:
            rep_rows.append((f"{s.role} written by", f"cubli-sysid {s.tool_version}"))
    if design is not None and design.seed is not None:
        rep_rows.append(("design seed", str(design.seed)))
    if experiment is not None:
        meta = experiment.metadata or {}
        if "seed" in meta:
            rep_rows.append(("simulation seed", _value_text(meta["seed"])))
        if "tool_version" in meta:
            rep_rows.append(("experiment tool version", _value_text(meta["tool_version"])))
    if fit is not None:
        if fit.get("tool_version"):
            rep_rows.append(("fit tool version", _value_text(fit["tool_version"])))
        settings = fit.get("settings")
        if isinstance(settings, Mapping):
            for k, v in settings.items():
                rep_rows.append((f"fit setting {k}", _value_text(v)))
        frf_src = [s for s in sources if s.role == "FRF"]
        recorded = fit.get("frf_sha256")
        if recorded and frf_src and recorded != frf_src[0].sha256:
            warns.append(f"the fit was made from another FRF file (its frf_sha256 "
                         f"{str(recorded)[:12]}… differs from {frf_src[0].name}'s "
                         f"{frf_src[0].sha256[:12]}…)")
        if fit.get("frf_file"):
            rep_rows.append(("fit made from", f"{Path(str(fit['frf_file'])).name}"
                             + (f" (SHA-256 {recorded})" if recorded else "")))
    sections.append(Section("reproducibility", "Reproducibility", (
        "Same inputs, same report: the report has no timestamp and is built "
        "deterministically from the files below.",),
        (Table("reproducibility", "Inputs and versions", ("item", "value"),
               tuple(rep_rows)),)))

    if title is None:
        title = f"cubli-sysid report: {', '.join(frf.outputs)}"
    return ReportContent(title, tuple(sections), tuple(dict.fromkeys(warns)))


# --------------------------------------------------------------------------- file input


def _root_attr(path: Path, name: str) -> str | None:
    from .io.hdf5 import open_h5

    with open_h5(path) as fh:
        v = fh.attrs.get(name)
    if v is None:
        return None
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


def _file_parts(path: Path):
    """Design and first realization's signals stored in an FRF file, if any."""
    import h5py

    from .io.hdf5 import SIGNAL_UNITS, open_h5, read_array, read_design_group, safe_child

    design = None
    time_data = None
    with open_h5(path, "FRF") as fh:
        g = safe_child(fh, "design", h5py.Group, required=False)
        if g is not None:
            design = read_design_group(g)
        rg = safe_child(fh, "realizations", h5py.Group, required=False)
        if rg is not None:
            keys = sorted((k for k in rg.keys() if k.isdigit()), key=int)
            if keys:
                g0 = safe_child(rg, keys[0], h5py.Group)
                sig = {}
                for name in SIGNAL_UNITS:
                    if name in g0:
                        x = read_array(g0, name, ndim=1)
                        sig[name] = x
                if len({v.size for v in sig.values()}) == 1:
                    time_data = sig
    return design, time_data


def collect_report(
    frf_path: str | Path,
    fit_path: str | Path | None = None,
    experiment_path: str | Path | None = None,
    title: str | None = None,
    realization: int = 0,
) -> ReportContent:
    """Read the input files and :func:`build_report` from them.

    Parameters
    ----------
    frf_path : path-like
        FRF HDF5 file (``estimate``); its ``/design`` group is used when present.
    fit_path : path-like, optional
        Fit JSON (``fit``).
    experiment_path : path-like, optional
        Experiment HDF5 file for the time-domain view (and design, seeds, true parameters).
    """
    from .io.hdf5 import read_experiment, read_frf

    frf_path = Path(frf_path)
    frf = read_frf(frf_path)
    design, time_data = _file_parts(frf_path)
    sources = [SourceFile("FRF", frf_path.name, sha256_file(frf_path),
                          _root_attr(frf_path, "tool_version"))]
    fit = None
    if fit_path is not None:
        fit_path = Path(fit_path)
        fit = read_fit(fit_path)
        sources.append(SourceFile("fit", fit_path.name, sha256_file(fit_path),
                                  str(fit.get("tool_version")) if fit.get("tool_version")
                                  else None))
    experiment = None
    if experiment_path is not None:
        experiment_path = Path(experiment_path)
        experiment = read_experiment(experiment_path)
        if abs(experiment.fs - frf.fs) > 1e-9 * frf.fs:
            raise CubliError(f"{experiment_path}: fs {experiment.fs} Hz differs from the "
                             f"FRF's {frf.fs} Hz")
        if not 0 <= realization < len(experiment.realizations):
            raise CubliError(f"--realization {realization}: {experiment_path} has "
                             f"{len(experiment.realizations)} realizations")
        sources.append(SourceFile("experiment", experiment_path.name,
                                  sha256_file(experiment_path),
                                  _root_attr(experiment_path, "tool_version")))
        if design is None:
            design = experiment.design
    elif realization != 0:
        raise CubliError(f"--realization {realization} needs --experiment: the time view of "
                         "an FRF file alone is its first realization")
    if experiment is not None:
        _check_design(experiment.design, frf, str(experiment_path))
    if design is not None:
        _check_design(design, frf, str(frf_path))
    return build_report(frf, fit, design, experiment, time_data, sources, title, realization)


# --------------------------------------------------------------------------- rendering

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;
max-width:60rem;margin:1.5rem auto;padding:0 1rem;color:#1a1a1a;line-height:1.4}
h1{font-size:1.6rem}h2{font-size:1.25rem;border-bottom:1px solid #ccc;margin-top:2rem}
table{border-collapse:collapse;margin:0.8rem 0;font-size:0.88rem}
caption{text-align:left;font-weight:600;padding:0.2rem 0}
th,td{border:1px solid #ccc;padding:0.2rem 0.5rem;text-align:left;vertical-align:top}
th{background:#f2f2f2}td{font-variant-numeric:tabular-nums;word-break:break-word}
figure{margin:1rem 0}figure img{max-width:100%;height:auto}
figcaption{font-size:0.85rem;color:#444}
.warnings{background:#fff4e5;border:1px solid #f0b37e;padding:0.5rem 1rem}
nav ul{columns:2}
""".strip()


def _figure_png(plot: Plot, dpi: int = 100) -> bytes:
    from .plots import PLOTTERS

    fig = PLOTTERS[plot.kind](**plot.data)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _html_table(t: Table) -> str:
    e = html.escape
    head = "".join(f"<th>{e(h)}</th>" for h in t.header)
    body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>"
                   for row in t.rows)
    return (f'<table id="{e(t.key)}"><caption>{e(t.title)}</caption>'
            f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")


def render_html(content: ReportContent, dpi: int = 100) -> str:
    """The report as one self-contained HTML document (figures as base64 PNG).

    The page references nothing outside itself (no scripts, fonts, style sheets or
    images by URL), so it opens offline and can be mailed as one file.
    """
    e = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{e(content.title)}</title>", f"<style>{_CSS}</style>", "</head>",
             "<body>", f"<h1>{e(content.title)}</h1>"]
    if content.warnings:
        parts.append('<div class="warnings"><strong>Warnings</strong><ul>'
                     + "".join(f"<li>{e(w)}</li>" for w in content.warnings) + "</ul></div>")
    parts.append("<nav><ul>" + "".join(f'<li><a href="#{e(s.key)}">{e(s.title)}</a></li>'
                                       for s in content.sections) + "</ul></nav>")
    for s in content.sections:
        parts.append(f'<section id="{e(s.key)}"><h2>{e(s.title)}</h2>')
        parts += [f"<p>{e(p)}</p>" for p in s.paragraphs]
        parts += [_html_table(t) for t in s.tables]
        for p in s.plots:
            b64 = base64.b64encode(_figure_png(p, dpi)).decode("ascii")
            parts.append(f'<figure id="{e(p.key)}"><img alt="{e(p.title)}" '
                         f'src="data:image/png;base64,{b64}">'
                         f"<figcaption>{e(p.caption)}</figcaption></figure>")
        parts.append("</section>")
    parts += [f"<footer><p>cubli-sysid {e(__version__)}</p></footer>", "</body>", "</html>"]
    return "\n".join(parts) + "\n"


# ---- PDF

_PAGE = (8.27, 11.69)  # A4 [in]
_MARGIN = 0.6  # [in]
_LEADING = 1.28  # line height / font size


@dataclass(frozen=True)
class _Line:
    text: str
    size: float
    mono: bool = False
    bold: bool = False
    gap: float = 0.0  # extra space before [in]


def _table_lines(t: Table, width_chars: int = 104, cell_limit: int = 64) -> list[_Line]:
    cells = [list(t.header)] + [list(r) for r in t.rows]
    cells = [[c if len(c) <= cell_limit else c[: cell_limit - 1] + "…" for c in row]
             for row in cells]
    ncol = max(len(r) for r in cells)
    widths = [max(len(r[j]) if j < len(r) else 0 for r in cells) for j in range(ncol)]
    total = sum(widths) + 2 * (ncol - 1)
    size = 7.5 if total <= width_chars else max(4.5, 7.5 * width_chars / total)
    out = [_Line(t.title, 9.5, bold=True, gap=0.12)]
    for k, row in enumerate(cells):
        txt = "  ".join(c.ljust(widths[j]) for j, c in enumerate(row)).rstrip()
        out.append(_Line(txt, size, mono=True, bold=(k == 0)))
    return out


def _section_lines(s: Section) -> list[_Line]:
    if not s.paragraphs and not s.tables:
        return []  # a plot-only section: the plot page carries its own title
    out = [_Line(s.title, 13, bold=True, gap=0.2)]
    for p in s.paragraphs:
        for i, w in enumerate(textwrap.wrap(p, 105)):
            out.append(_Line(w, 9, gap=0.08 if i == 0 else 0.0))
    for t in s.tables:
        out += _table_lines(t)
    return out


def pdf_layout(content: ReportContent) -> list[tuple[str, object]]:
    """Pages of the PDF: ``("text", [lines])`` or ``("plot", Plot)``, in order.

    Text of consecutive sections flows onto shared pages; each plot gets a page of its
    own, after the text of its section.
    """
    pages: list[tuple[str, object]] = []
    usable = _PAGE[1] - 2 * _MARGIN
    cur: list[_Line] = []
    used = 0.0

    def flush() -> None:
        nonlocal cur, used
        if cur:
            pages.append(("text", cur))
        cur, used = [], 0.0

    head: list[_Line] = [_Line(content.title, 16, bold=True)]
    if content.warnings:
        head.append(_Line("Warnings", 11, bold=True, gap=0.15))
        for w in content.warnings:
            head += [_Line(x, 9) for x in textwrap.wrap("- " + w, 105)]
    pending = head
    for s in content.sections:
        pending = pending + _section_lines(s)
        for ln in pending:
            h = ln.gap + ln.size * _LEADING / 72
            if used + h > usable and cur:
                flush()
            cur.append(ln)
            used += h
        pending = []
        if s.plots:
            flush()
            pages += [("plot", p) for p in s.plots]
    flush()
    return pages


def _text_page(lines: Sequence[_Line]):
    from matplotlib.figure import Figure

    fig = Figure(figsize=_PAGE)
    y = _PAGE[1] - _MARGIN
    for ln in lines:
        y -= ln.gap + ln.size * _LEADING / 72
        fig.text(_MARGIN / _PAGE[0], y / _PAGE[1], ln.text, fontsize=ln.size,
                 family="monospace" if ln.mono else "sans-serif",
                 weight="bold" if ln.bold else "normal", va="baseline")
    return fig


def render_pdf(content: ReportContent, path: str | Path) -> int:
    """Write the report as a PDF (matplotlib ``PdfPages``); returns the number of pages."""
    from matplotlib.backends.backend_pdf import PdfPages

    from .plots import PLOTTERS

    layout = pdf_layout(content)
    meta = {"Title": content.title, "Creator": f"cubli-sysid {__version__}",
            "CreationDate": None, "ModDate": None}
    with PdfPages(path, metadata=meta) as pdf:
        for kind, item in layout:
            if kind == "text":
                fig = _text_page(item)
            else:
                fig = PLOTTERS[item.kind](**item.data)
                fig.set_size_inches(_PAGE)
                fig.text(0.5, 0.004, "\n".join(textwrap.wrap(item.caption, 120)),
                         ha="center", va="bottom", fontsize=7)
            pdf.savefig(fig)
    return len(layout)


def report_format(path: str | Path, fmt: str | None = None) -> str:
    """``"html"`` or ``"pdf"``, from ``fmt`` or the output's suffix."""
    suffix = Path(path).suffix.lower()
    if fmt is not None:
        f = fmt.lower()
        if f not in ("html", "pdf"):
            raise CubliError(f"--format: {fmt!r} is not one of html, pdf")
        named = {".html": "html", ".htm": "html", ".pdf": "pdf"}.get(suffix)
        if named is not None and named != f:
            raise CubliError(f"--format {f} contradicts the output's suffix: {path}")
        return f
    if suffix in (".html", ".htm"):
        return "html"
    if suffix == ".pdf":
        return "pdf"
    raise CubliError(f"output {path}: unknown report format {suffix or '(no suffix)'!r}; "
                     "use .html or .pdf")


def write_report(
    output: str | Path,
    frf_path: str | Path,
    fit_path: str | Path | None = None,
    experiment_path: str | Path | None = None,
    force: bool = False,
    fmt: str | None = None,
    title: str | None = None,
    realization: int = 0,
) -> ReportSummary:
    """Build the report of ``frf_path`` (and ``fit_path``) and write it atomically.

    Parameters
    ----------
    output : path-like
        ``.html`` or ``.pdf`` (or give ``fmt``). An existing file needs ``force``; an input
        is never overwritten.
    frf_path, fit_path, experiment_path : path-like
        See :func:`collect_report`.

    Returns
    -------
    ReportSummary
        Warnings are also issued as :class:`~cubli_sysid.CubliWarning`.
    """
    from .io.files import atomic_output, check_output_path

    inputs = [p for p in (frf_path, fit_path, experiment_path) if p is not None]
    check_output_path(output, force=force, inputs=inputs)
    kind = report_format(output, fmt)
    content = collect_report(frf_path, fit_path, experiment_path, title, realization)
    pages = None
    with atomic_output(output, force=force, inputs=inputs) as tmp:
        if kind == "html":
            Path(tmp).write_text(render_html(content), encoding="utf-8")
        else:
            pages = render_pdf(content, tmp)
    for w in content.warnings:
        warnings.warn(w, CubliWarning, stacklevel=2)
    return ReportSummary(Path(output), kind, len(content.plots), len(content.tables), pages,
                         content.warnings)
