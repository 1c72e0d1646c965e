"""The report's tables and sections, one function each."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from cubli_sysid.edge.params import NOMINAL, OUTPUT_UNITS, PARAM_INFO
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design, crest_factor
from cubli_sysid.frf.data import FRFData
from cubli_sysid.report.content import Plot, Section, Table, _num, _pct, _value_text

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
        vt, vn = frf.var_total[i, 0], frf.var_noise[i, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_db = 10 * np.log10(vt / vn)
        snr = frf.snr_db[i, 0]
        neg = int(np.sum(vt < vn))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = vt / vn
        inside = ("–" if band is None else
                  str(int(np.sum((ratio >= band[0]) & (ratio <= band[1])))))
        rows.append((name, g_unit_of(name, frf.input, frf.quality.get("units")),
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


def g_unit_of(output: str, input_name: str = "u", units: Mapping | None = None) -> str:
    """Unit of the FRF ``input -> output``: the signal units of the log (``units``, from
    the channel map or the file), else the defaults of the known names (A for u and r)."""
    from cubli_sysid.experiment import SIGNAL_UNITS
    from cubli_sysid.plots import g_unit

    def of(name: str, default: str) -> str:
        u = units.get(name) if isinstance(units, Mapping) else None
        return u if isinstance(u, str) and u else SIGNAL_UNITS.get(name, default)

    return g_unit(of(output, OUTPUT_UNITS.get(output, "")), of(input_name, "") or "input unit")


#: Quality entries shown in tables of their own (or already in the FRF table).
_QUALITY_TABLED = ("realizations", "transient", "summary", "readers")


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
    from cubli_sysid.experiment import SIGNAL_UNITS

    det = frf.detection
    summ = det.summary()

    def db(v) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v:.1f}"

    rows = tuple((name, db(v["odd_db"]), str(v["odd_lines"]), db(v["even_db"]),
                  str(v["even_lines"])) for name, v in summ.items())
    table = Table("detection-ratios", "Detection lines: median power over noise",
                  ("signal", "odd lines [dB]", "odd count", "even lines [dB]", "even count"),
                  rows)
    excited = {frf.input: frf.U_R[0, 0]} | {o: frf.Y_R[i, 0] for i, o in enumerate(frf.outputs)}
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


#: Coverage of the variance-ratio band drawn when there is no nonlinear distortion.
RATIO_BAND_COVERAGE = 0.90


#: Metadata keys of an experiment that may hold the simulator's true parameters.
TRUTH_KEYS = ("true_params", "true_parameters", "params_true", "plant_params", "params")
