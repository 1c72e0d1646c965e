"""Building a report's content from an FRF, a fit and an experiment."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.files import sha256_file
from cubli_sysid.report.content import (
    Plot,
    ReportContent,
    Section,
    SourceFile,
    Table,
    _num,
    _value_text,
)
from cubli_sysid.report.fitdata import model_frf, read_fit, variance_ratio_band
from cubli_sysid.report.sections import (
    RATIO_BAND_COVERAGE,
    _check_design,
    _cost_table,
    _design_rows,
    _detection_section,
    _duration_rows,
    _frf_stats_table,
    _linear_truth,
    _param_table,
    _quality_rows,
    _quality_warnings,
    _realization_table,
    _t95_text,
    _truth,
    g_unit_of,
)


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
    exp_paras, exp_tables = _experiment_parts(frf, design, fit, band)
    G_model, fit_outputs = _model_of_fit(fit, frf, warns)
    frf_section = _frf_section(frf, band, G_model, fit_outputs)
    time_section = _time_section(frf, design, experiment, time_data, realization)
    if time_section is None:
        exp_paras.append("No time-domain data: the FRF file holds none and no experiment "
                         "file was given (--experiment).")
    sections = [Section("experiment", "Experiment summary", tuple(exp_paras),
                        tuple(exp_tables)), frf_section]
    if frf.detection is not None:
        sections.append(_detection_section(frf))
    if time_section is not None:
        sections.append(time_section)
    if fit is not None:
        sections.append(_fit_section(fit, experiment, warns))
    sections.append(_reproducibility_section(sources, design, experiment, fit, warns))
    if title is None:
        title = f"cubli-sysid report: {', '.join(frf.outputs)}"
    return ReportContent(title, tuple(sections), tuple(dict.fromkeys(warns)))


def _experiment_parts(frf: FRFData, design: Design | None, fit: Mapping | None,
                      band) -> tuple[list[str], list[Table]]:
    """Paragraphs and tables of the experiment summary."""
    paras = [
        f"FRF from {frf.input} to {', '.join(frf.outputs)} at {frf.f.size} lines, estimated "
        f"from R = {frf.realizations} realizations of P = {frf.periods} periods "
        "(paper eqs. 26-30).",
    ]
    if band is not None:
        paras.append(
            f"SNR is 10 log10(|G|^2 / var_total). 'Lines in {int(100 * RATIO_BAND_COVERAGE)} % "
            "range' counts lines whose total-over-noise variance ratio lies where it would "
            f"fall {int(100 * RATIO_BAND_COVERAGE)} % of the time without nonlinear "
            "distortion (see the frequency-response section).")
    if fit is None:
        paras.append("No fit was given: the report covers the FRF alone.")
    tables = [
        Table("design", "Excitation design", ("quantity", "value"),
              tuple(_design_rows(frf, design))),
        Table("durations", "Durations", ("quantity", "value"),
              tuple(_duration_rows(frf, design))),
        _frf_stats_table(frf, band),
    ]
    if frf.quality:
        real_table = _realization_table(frf.quality)
        if real_table is not None:
            tables.append(real_table)
        tables.append(Table("quality", "Data quality", ("item", "value"),
                            tuple(_quality_rows(frf.quality))))
    else:
        paras.append("The FRF file records no data-quality facts.")
    return paras, tables


def _model_of_fit(fit: Mapping | None, frf: FRFData,
                  warns: list[str]) -> tuple[dict[str, np.ndarray], list[str]]:
    """The fitted model's FRF per output and the fitted outputs; mismatches go to ``warns``."""
    if fit is None:
        return {}, []
    G_model = model_frf(fit, frf)
    fit_outputs = [str(o) for o in fit.get("outputs", []) or []]
    lines = fit.get("lines")
    if isinstance(lines, list) and sorted(int(x) for x in lines) != sorted(
            np.asarray(frf.lines).tolist()):
        warns.append("the fit was made on other lines than this FRF has")
    for o in fit_outputs:
        if o not in frf.outputs:
            warns.append(f"the fit used output {o!r}, which this FRF does not have")
    return G_model, fit_outputs


def _frf_section(frf: FRFData, band, G_model: Mapping[str, np.ndarray],
                 fit_outputs: Sequence[str]) -> Section:
    """Paper Fig. 8 for each output, with the fitted model where there is one."""
    ratio_txt = ("" if band is None else
                 f" The grey band is the {int(100 * RATIO_BAND_COVERAGE)} % range of the ratio "
                 f"if there were no nonlinear distortion (F distribution with "
                 f"{2 * (frf.realizations - 1)} and {2 * frf.realizations * (frf.periods - 1)} "
                 f"degrees of freedom): with R = {frf.realizations} the total variance is "
                 "itself uncertain, and points below 0 dB (open red markers, a negative "
                 "nonlinear-variance estimate) are expected by chance.")
    frf_plots = []
    for i, name in enumerate(frf.outputs):
        unit = g_unit_of(name, frf.input, frf.quality.get("units"))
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
            data=dict(f=np.asarray(frf.f), G=frf.G[i, 0], var_total=frf.var_total[i, 0],
                      var_noise=frf.var_noise[i, 0], G_model=gm, output=name, unit=unit,
                      band=band, title=f"{frf.input} -> {name}{note}",
                      model_label="model (not fitted to this output)" if note
                      else "fitted model",
                      band_label=f"{int(100 * RATIO_BAND_COVERAGE)} % range if there were no "
                                 "nonlinear distortion"),
        ))
    return Section(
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


def _time_section(frf: FRFData, design: Design | None, experiment,
                  time_data: Mapping[str, np.ndarray] | None, realization: int
                  ) -> Section | None:
    """The time-domain view of one realization (None without time data)."""
    from cubli_sysid.experiment import SIGNAL_UNITS

    t_signals = None
    if experiment is not None:
        k = min(max(realization, 0), len(experiment.realizations) - 1)
        t_signals, t_units, t_label = (experiment.realizations[k], experiment.units,
                                       f"realization {k}")
    elif time_data is not None:
        t_signals, t_units, t_label = time_data, SIGNAL_UNITS, "realization 0"
    if not t_signals:
        return None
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
    return Section("time", "Time domain", plots=(time_plot,))


def _fit_section(fit: Mapping, experiment, warns: list[str]) -> Section:
    """Parameter table, cost verdict and correlation; fit problems go to ``warns``."""
    truth = _truth(experiment)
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
    return Section("fit", "Parametric fit", tuple(fit_paras),
                   (_param_table(fit, truth, linear), cost_table), tuple(plots_fit))


def _reproducibility_section(sources: Sequence[SourceFile], design: Design | None,
                             experiment, fit: Mapping | None, warns: list[str]) -> Section:
    """Input files with their SHA-256, versions, seeds and fit settings."""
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
        rep_rows += _fit_provenance(fit, sources, warns)
    return Section("reproducibility", "Reproducibility", (
        "Same inputs, same report: the report has no timestamp and is built "
        "deterministically from the files below.",),
        (Table("reproducibility", "Inputs and versions", ("item", "value"),
               tuple(rep_rows)),))


def _fit_provenance(fit: Mapping, sources: Sequence[SourceFile],
                    warns: list[str]) -> list[tuple[str, str]]:
    """Rows on where the fit came from; a fit of another FRF file goes to ``warns``."""
    rows = []
    if fit.get("tool_version"):
        rows.append(("fit tool version", _value_text(fit["tool_version"])))
    settings = fit.get("settings")
    if isinstance(settings, Mapping):
        for k, v in settings.items():
            rows.append((f"fit setting {k}", _value_text(v)))
    frf_src = [s for s in sources if s.role == "FRF"]
    recorded = fit.get("frf_sha256")
    if recorded and frf_src and recorded != frf_src[0].sha256:
        warns.append(f"the fit was made from another FRF file (its frf_sha256 "
                     f"{str(recorded)[:12]}… differs from {frf_src[0].name}'s "
                     f"{frf_src[0].sha256[:12]}…)")
    if fit.get("frf_file"):
        rows.append(("fit made from", f"{Path(str(fit['frf_file'])).name}"
                     + (f" (SHA-256 {recorded})" if recorded else "")))
    return rows


# --------------------------------------------------------------------------- file input


def _root_attr(path: Path, name: str) -> str | None:
    from cubli_sysid.io.h5safe import open_h5

    with open_h5(path) as fh:
        v = fh.attrs.get(name)
    if v is None:
        return None
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


def _file_parts(path: Path):
    """Design and first realization's signals stored in an FRF file, if any."""
    import h5py

    from cubli_sysid.experiment import SIGNAL_UNITS
    from cubli_sysid.io.h5safe import open_h5, read_array, safe_child
    from cubli_sysid.io.hdf5 import MAX_DESIGN_SAMPLES, read_design_group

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
                    if name in g0:  # bounded: a time view, not a memory bomb
                        x = read_array(g0, name, ndim=1, max_elements=MAX_DESIGN_SAMPLES)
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
    compare: Sequence[str | Path] = (),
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
    compare : sequence of path-like
        With a corner fit: corner logs of the same simulated plant under other controllers,
        compared with ``experiment_path`` (:mod:`cubli_sysid.report.corner`).
    """
    from cubli_sysid.io.frf_file import read_frf
    from cubli_sysid.io.hdf5 import read_experiment

    frf_path = Path(frf_path)
    frf = read_frf(frf_path)
    if frf.nu > 1:  # a multi-input FRF: the grid report of report/mimo.py
        from cubli_sysid.report.mimo import collect_mimo_report

        if fit_path is not None:  # a corner fit: report/corner.py
            from cubli_sysid.report.corner import collect_corner_report

            return collect_corner_report(frf_path, frf, fit_path, experiment_path, title,
                                         realization, compare=compare)
        if compare:
            raise CubliError("--compare needs a corner fit (the controller comparison is part "
                             "of a corner fit's report)")
        return collect_mimo_report(frf_path, frf, experiment_path, title, realization)
    if compare:
        raise CubliError("--compare is for the report of a corner fit (a 3-input FRF)")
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
