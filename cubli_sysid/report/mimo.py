"""The report of a multi-input FRF (a corner experiment, or segmented MIMO data): paper
Fig. 8 for every input-output pair as a grid, the condition number of the input spectra,
and the time view of the three wheels."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cubli_sysid import __version__
from cubli_sysid.frf.data import FRFData
from cubli_sysid.report.content import Plot, ReportContent, Section, SourceFile, Table, _num

#: Rows of one grid figure: outputs of a corner FRF in groups of the same kind.
_GROUPS = (("beta", "gamma"), ("omega_h1", "omega_h2", "omega_h3"),
           ("omega_w1", "omega_w2", "omega_w3"))


def _units() -> dict[str, str]:
    from cubli_sysid.corner.simulation import CORNER_SIGNAL_UNITS

    return dict(CORNER_SIGNAL_UNITS)


def _groups(outputs: Sequence[str]) -> list[list[str]]:
    """Outputs in grid figures: the corner's groups, the rest by three."""
    left = [o for o in outputs]
    out = []
    for g in _GROUPS:
        rows = [o for o in g if o in left]
        if rows:
            out.append(rows)
            left = [o for o in left if o not in rows]
    out += [left[k:k + 3] for k in range(0, len(left), 3)]
    return out


def _pair_table(frf: FRFData) -> Table:
    """Median SNR and total over noise [dB] of every input-output pair."""
    s = frf.quality.get("summary") or {}
    ins = s.get("inputs", {})
    rows = []
    for o in frf.outputs:
        row = [o]
        for i in frf.inputs:
            v = ins.get(i, {}).get("outputs", {}).get(o)
            row.append("-" if v is None else
                       f"{v['snr_db']:.1f} / {v['total_over_noise_db']:+.1f}")
        rows.append(tuple(row))
    return Table("pairs", "Median SNR / total over noise variance [dB] per pair",
                 ("output", *frf.inputs), tuple(rows))


def _experiment_table(quality: dict) -> Table | None:
    ex = quality.get("experiments")
    if not ex:
        return None
    rows = tuple((str(m["realization"]), str(m["experiment"]), str(m["source"]),
                  "-" if m.get("t_start") is None else f"{m['t_start']:.3f}",
                  f"{m['match']:.6f}", f"{m['gain']:.4f}") for m in ex)
    return Table("experiments", "Experiments found (all references matched together)",
                 ("realization", "experiment", "source", "start [s]", "match", "gain"), rows)


def _frf_plots(frf: FRFData) -> list[Plot]:
    from cubli_sysid.plots import g_unit

    units = _units()
    plots = []
    for k, rows in enumerate(_groups(frf.outputs)):
        idx = [frf.output_index(o) for o in rows]
        plots.append(Plot(
            key=f"fig8-grid-{k}", title=f"Fig. 8 grid: {', '.join(rows)}",
            caption=(f"{', '.join(rows)} from {', '.join(frf.inputs)} (inputs as columns): "
                     "measured |G| (green), total std (red), noise std (light blue) [dB]; "
                     "top right: median total over noise variance of the pair."),
            kind="frf_grid",
            data=dict(f=np.asarray(frf.f), G=frf.G[idx], var_total=frf.var_total[idx],
                      var_noise=frf.var_noise[idx], outputs=rows, inputs=frf.inputs,
                      units=[g_unit(units[o]) if o in units else "" for o in rows],
                      title=f"FRF {', '.join(frf.inputs)} -> {', '.join(rows)}"),
        ))
    return plots


def _condition_section(frf: FRFData) -> Section | None:
    from cubli_sysid.frf.mimo import COND_WARN

    cond = frf.quality.get("cond_U")
    if cond is None:
        return None
    cond = np.asarray(cond, dtype=float)
    cR = frf.quality.get("cond_U_R")
    k = int(np.argmax(cond))
    para = (f"G = Y U^-1 at every line: the condition number of the input spectra U "
            f"(inputs x experiments) bounds how much the noise is amplified. Largest "
            f"{_num(cond[k])} at {_num(frf.f[k])} Hz (warning above {COND_WARN:g}); an "
            "orthogonal design with equal amplitudes gives 1 without feedback.")
    plot = Plot(key="condition", title="condition number of U",
                caption="Condition number of the input spectra per line: the largest over "
                        "the realizations (red) and that of the realization mean (blue).",
                kind="condition",
                data=dict(f=np.asarray(frf.f), cond=cond,
                          cond_mean=None if cR is None else np.asarray(cR, dtype=float),
                          warn=COND_WARN))
    return Section("condition", "Condition number of the input spectra", (para,), (),
                   (plot,))


def _time_section(corner, experiment: int) -> Section | None:
    """The three wheels of one experiment of a corner log (references, currents, rates)."""
    if corner is None:
        return None
    k = min(max(experiment, 0), len(corner.realizations) - 1)
    sig = corner.realizations[k]
    units = _units()
    names = [n for n in ("r1", "r2", "r3", "u1", "u2", "u3", "omega_w1", "omega_w2",
                         "omega_w3") if n in sig]
    info = corner.info[k] if k < len(corner.info) else {}
    d = corner.design
    label = (f"realization {info.get('realization', '?')}, experiment "
             f"{info.get('experiment', '?')}")
    plot = Plot(key="time", title=f"the three wheels, {label}",
                caption=(f"References r, currents u and wheel rates omega_w of the three "
                         f"wheels in {label}; the shaded span is the transient periods."),
                kind="time",
                data=dict(t=np.arange(sig[names[0]].size) / corner.fs,
                          signals={n: sig[n] for n in names},
                          units={n: units.get(n, "") for n in names},
                          transient_end=(None if d is None else
                                         d.transient_periods * d.samples_per_period / corner.fs),
                          period=None if d is None else d.samples_per_period / corner.fs,
                          title=f"the three wheels, {label}"))
    return Section("time", "Time domain", plots=(plot,))


def build_mimo_report(frf: FRFData, sources: Sequence[SourceFile] = (), title: str | None = None,
                      corner=None, experiment: int = 0) -> ReportContent:  # noqa: ANN001
    """The report content of a multi-input FRF (module docstring).

    Parameters
    ----------
    frf : FRFData
        With ``nu > 1``.
    sources : sequence of SourceFile
    title : str, optional
    corner : CornerResult, optional
        The corner log, for the time view (:func:`cubli_sysid.io.corner_log.read_corner_hdf5`).
    experiment : int
        Its segment to show.
    """
    from cubli_sysid.report.sections import _detection_section, _quality_warnings

    q = frf.quality
    warns = list(dict.fromkeys(_quality_warnings(q)))
    paras = [f"MIMO FRF from {', '.join(frf.inputs)} to {', '.join(frf.outputs)} at "
             f"{frf.f.size} lines ({_num(frf.f[0])} to {_num(frf.f[-1])} Hz), estimated from "
             f"R = {frf.realizations} realizations of {frf.nu} orthogonal experiments of "
             f"P = {frf.periods} periods (robust method: G = Y_R U_R^-1, total covariance from "
             "the realizations, noise covariance from the periods)."]
    tables = [_pair_table(frf)]
    et = _experiment_table(q)
    if et is not None:
        tables.append(et)
    sections = [Section("experiment", "Experiment summary", tuple(paras), tuple(tables)),
                Section("frf", "Frequency response (paper Fig. 8, every pair)",
                        ("Per input-output pair: the measured FRF with its total and noise "
                         "standard deviations (their gap is the stochastic nonlinear "
                         "distortion).",), plots=tuple(_frf_plots(frf)))]
    cs = _condition_section(frf)
    if cs is not None:
        sections.append(cs)
    if frf.detection is not None:
        sections.append(_detection_mimo(frf, _detection_section))
    ts = _time_section(corner, experiment)
    if ts is not None:
        sections.append(ts)
    rows = [("report tool version", f"cubli-sysid {__version__}")]
    for s in sources:
        rows += [(f"{s.role} file", s.name), (f"{s.role} SHA-256", s.sha256)]
    sections.append(Section("reproducibility", "Reproducibility", (
        "Same inputs, same report: the report has no timestamp.",),
        (Table("reproducibility", "Inputs and versions", ("item", "value"), tuple(rows)),)))
    return ReportContent(title or f"cubli-sysid report: {', '.join(frf.inputs)} -> "
                                  f"{', '.join(frf.outputs)}", tuple(sections), tuple(warns))


def _detection_mimo(frf: FRFData, section) -> Section:  # noqa: ANN001
    """The detection-line section, shown with the first input's level as the excited one."""
    from dataclasses import replace

    one = replace(frf, G=frf.G[:, :1], var_total=frf.var_total[:, :1],
                  var_noise=frf.var_noise[:, :1], cov_total=frf.cov_total[:, :frf.ny, :frf.ny],
                  cov_noise=frf.cov_noise[:, :frf.ny, :frf.ny], U_R=frf.U_R[:1, :1],
                  Y_R=frf.Y_R[:, :1], G_realizations=None, inputs=frf.inputs[:1],
                  spectra_cov_noise=None, spectra_cov_total=None)
    return section(one)


def collect_mimo_report(frf_path: str | Path, frf: FRFData,
                        experiment_path: str | Path | None = None, title: str | None = None,
                        realization: int = 0) -> ReportContent:
    """:func:`build_mimo_report` from files: the FRF and, optionally, the corner log."""
    from cubli_sysid.io.files import sha256_file

    sources = [SourceFile("FRF", Path(frf_path).name, sha256_file(frf_path))]
    corner = read_corner_view(experiment_path, realization, sources, "a multi-input FRF")
    return build_mimo_report(frf, sources, title, corner, realization)


def read_corner_view(experiment_path, realization: int, sources: list,  # noqa: ANN001
                     what: str):  # noqa: ANN201
    """The corner experiment of a report's time view (None without one), its source
    appended to ``sources``; one-line errors for a file that is not a corner experiment
    or a realization it does not have."""
    from cubli_sysid.errors import CubliError
    from cubli_sysid.io.corner_ingest import is_corner_file
    from cubli_sysid.io.corner_log import read_corner_hdf5
    from cubli_sysid.io.files import sha256_file

    if experiment_path is None:
        return None
    if not is_corner_file(experiment_path):
        raise CubliError(f"{experiment_path}: {what}'s time view needs a corner experiment "
                         "file (simulate --mode corner)")
    corner = read_corner_hdf5(experiment_path)
    if not 0 <= realization < len(corner.realizations):
        raise CubliError(f"--realization {realization}: {experiment_path} has "
                         f"{len(corner.realizations)} segments (3 per realization)")
    sources.append(SourceFile("experiment", Path(experiment_path).name,
                              sha256_file(experiment_path)))
    return corner
