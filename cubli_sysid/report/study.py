"""The report of a Monte Carlo study file (``cubli-sysid report study.h5``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cubli_sysid import __version__
from cubli_sysid.fit.design_optimal import StudyPrediction, study_prediction
from cubli_sysid.fit.study import StudyStats, summarize_runs
from cubli_sysid.io.files import sha256_file
from cubli_sysid.io.study import StudyFile, read_study
from cubli_sysid.report.content import Plot, ReportContent, Section, Table, _num, _value_text


def _p(x: float) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _law_dof(study: StudyFile) -> float | None:
    """Degrees of freedom of the standardised errors' law: those of the realization-level
    std when most runs used it, else None (normal)."""
    runs = study.runs
    ok = runs.done
    if not ok.any() or np.mean(runs.realization_level[ok]) <= 0.5:
        return None
    return float(study.design.realizations - 1)


def _ratio(a: float, b: float) -> str:
    return "–" if not (math.isfinite(a) and math.isfinite(b) and b > 0) else f"{a / b:.2f}"


def prediction_section(stats: StudyStats, prediction: StudyPrediction | None
                       ) -> Section | None:
    """The predicted std beside the Monte Carlo std (None without a prediction)."""
    if prediction is None:
        return None
    pred = dict(zip(prediction.names, prediction.std.tolist(), strict=True))
    flat = (dict(zip(prediction.names, prediction.std_flat.tolist(), strict=True))
            if prediction.std_flat is not None else None)
    text = ("Predicted: the std the design file records (design --optimize: the Fisher "
            "information of the fit, in closed loop with the nominal controller, at the "
            "design's prior plant and noise level)"
            + ("; flat: the same for the flat design at the same rms" if flat else "")
            + ". Ratios near 1 mean the runs scatter, and the fits report, as planned. A "
            "true plant other than the prior, or nonlinear distortions (wheel friction), "
            "move them away from 1.")
    rows = tuple((p.name, _num(pred[p.name], 3),
                  *((_num(flat[p.name], 3),) if flat else ()),
                  _num(p.empirical_std, 3), _num(p.reported_std_rms, 3),
                  _ratio(p.empirical_std, pred[p.name]),
                  _ratio(p.reported_std_rms, pred[p.name]))
                 for p in stats.params if p.name in pred)
    header = ("parameter", "predicted std", *(("predicted std, flat",) if flat else ()),
              "empirical std", "rms reported std", "empirical / predicted",
              "reported / predicted")
    return Section("study_predicted", "Predicted and Monte Carlo std", (text,),
                   (Table("study_predicted", "Predicted std against the runs", header,
                          rows),))


def build_study_report(study: StudyFile, stats: StudyStats, source: str = "study",
                       sha256: str = "", title: str | None = None,
                       prediction: StudyPrediction | None = None) -> ReportContent:
    """The report's content of a study: settings, per-parameter figures with the plots of
    the standardised errors and the std ratios, the predicted std (``prediction``, see
    :func:`cubli_sysid.fit.design_optimal.study_prediction`) beside the Monte Carlo std,
    cost and verdicts, reproducibility."""
    s = study.settings
    prior = s.get("prior") or {}
    plant_text = ("drawn for every run around the plant below: " + "; ".join(
        f"{k} {v['distribution']} {100 * v['spread']:g} %" for k, v in prior.items())
        if prior else "the same true plant in every run")
    paras = (
        f"{stats.runs} simulated experiments of design {s['design']} (seed {s['seed']}), "
        f"{stats.done} fitted, {stats.failed} failed, {stats.runs - stats.done - stats.failed}"
        f" not run yet. Plant: {plant_text}. Each run is simulated, estimated and fitted as "
        "the simulate, estimate and fit commands do; errors are against the run's "
        "linearised truth (the simulator's C_w plus the equivalent damping of its Coulomb "
        "friction).",
        "Bias is the mean error over the empirical std of the errors; ratio is that std "
        "over the rms reported std (1 for an honest std, known to about "
        f"+-{100 / math.sqrt(2 * max(stats.done - 1, 1)):.0f} % from {stats.done} runs); "
        "coverage counts the runs whose truth lies within the reported 95 % interval; "
        "CRB is the Cramer-Rao bound of the experiment from the true model and the scatter "
        "of the runs' FRFs.",
    )
    header = ("parameter", "true", "mean", "bias / std", "empirical std", "rms reported std",
              "ratio", "coverage 95 %", "CRB", "std / CRB")
    rows = tuple((p.name, _num(p.true_mean), _num(p.mean), f"{p.bias_over_std:+.2f}",
                  _num(p.empirical_std, 3), _num(p.reported_std_rms, 3),
                  f"{p.std_ratio:.2f}", _p(p.coverage_95), _num(p.crb, 3),
                  f"{p.std_over_crb:.2f}") for p in stats.params)
    names = [p.name for p in stats.params]
    dof = _law_dof(study)
    plots = (
        Plot("study_ratios", "std ratios", "Empirical std over the rms reported std and over "
             "the Cramer-Rao bound, per parameter; grey: one standard error of a ratio of "
             "stds.", "study_ratios",
             dict(names=names, std_ratio=[p.std_ratio for p in stats.params],
                  std_over_crb=[p.std_over_crb for p in stats.params], runs=stats.done)),
        Plot("study_errors", "standardised errors",
             "Histograms of (estimate - truth) / reported std against their law "
             + ("(N(0, 1))." if dof is None else f"(Student's t, {dof:g} degrees of freedom: "
                "the realization-level std)."),
             "study_errors", dict(names=names, z=study.runs.standardized_errors(), dof=dof)),
    )
    r = stats.rates
    cost_rows = (
        ("mean cost", _num(stats.cost_mean)),
        ("mean expected cost", _num(stats.expected_cost_mean)),
        ("ratio", f"{stats.cost_ratio:.3f}"),
        ("cost std: empirical, mean reported", f"{_num(stats.cost_std_empirical)}, "
         f"{_num(stats.cost_std_reported_mean)}"),
        ("z: mean, std", f"{stats.z_mean:+.2f}, {stats.z_std:.2f}"),
        ("verdict consistent", _p(r["consistent"])), ("verdict model error", _p(r["model_error"])),
        ("model error within the nonlinear level", _p(r["model_error_within_nonlinear"])),
        ("nonlinear distortions detected", _p(r["nonlinear_detected"])),
        ("realization-level uncertainty", _p(r["realization_level"])),
        ("converged", _p(r["converged"])),
    )
    settings_rows = [("report tool version", f"cubli-sysid {__version__}"),
                     ("study file", source), ("study SHA-256", sha256)]
    settings_rows += [(k, _value_text(v, 200)) for k, v in sorted(s.items())]
    predicted = prediction_section(stats, prediction)
    sections = (
        Section("study", "Monte Carlo study", paras,
                (Table("study_params", "Per parameter", header, rows),), plots),
        *((predicted,) if predicted is not None else ()),
        Section("study_cost", "Cost and verdicts", (),
                (Table("study_cost", "Cost against its expectation, verdict rates",
                       ("quantity", "value"), cost_rows),)),
        Section("reproducibility", "Reproducibility", (
            "The study's numbers depend only on the settings below (the seed of run i "
            "derives from the study seed and i).",),
            (Table("study_settings", "Settings", ("item", "value"), tuple(settings_rows)),)),
    )
    warns = ()
    if stats.failed:
        first = next((m for m in study.runs.message if m), "")
        warns = (f"{stats.failed} of {stats.runs} runs failed (first: {first})",)
    return ReportContent(title or f"Monte Carlo study of {s['design']}", sections, warns)


def collect_study_report(path: str | Path, title: str | None = None) -> ReportContent:
    """Read a study file and build its report."""
    study = read_study(path)
    stats = summarize_runs(study.runs, study.settings, study.f, study.design.fs)
    prediction = study_prediction(study.design, study.settings, study.runs.free)
    return build_study_report(study, stats, Path(path).name, sha256_file(path), title,
                              prediction)
