"""The report of a corner fit: the MIMO FRF report (:mod:`cubli_sysid.report.mimo`) plus the
fitted model on the Fig. 8 grid, the inertia tensor with its principal moments and axes
(std propagated from the fit covariance, :mod:`cubli_sysid.corner.inertia`), ``c`` and the
balance point it implies, the other parameters, the correlation matrix, the cost verdict,
and, when given, the comparison of the controller designed on the nominal parameters with
the one redesigned on the fit (tilt from the true balance point and wheel speeds under the
same excitation and noise)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from cubli_sysid.corner.fitparams import FIT_PARAM3D_INFO, THETA_ENTRIES, value3d
from cubli_sysid.corner.inertia import (
    angle_deg,
    equilibrium_with_cov,
    principal_axes,
    tilt_off_diagonal,
)
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.frf.data import FRFData
from cubli_sysid.report.content import Plot, ReportContent, Section, SourceFile, Table, _num


def fit_covariance(fit: Mapping, names: Sequence[str]) -> np.ndarray:
    """Covariance of the fit parameters ``names`` (zero rows and columns for fixed ones)
    from the fit document's ``covariance`` (or its std and correlation)."""
    cov = fit.get("covariance") or {}
    free = list(cov.get("names") or [])
    if free:
        C = np.asarray(cov["matrix"], dtype=float)
    else:
        corr = fit.get("correlation") or {}
        free = list(corr.get("names") or [])
        s = np.array([float(fit["parameters"][n]["std"] or 0.0) for n in free])
        C = np.asarray(corr.get("matrix") or np.zeros((0, 0)), dtype=float) * np.outer(s, s)
    out = np.zeros((len(names), len(names)))
    idx = [free.index(n) if n in free else -1 for n in names]
    for a, i in enumerate(idx):
        for b, j in enumerate(idx):
            if i >= 0 and j >= 0:
                out[a, b] = C[i, j]
    return np.nan_to_num(out)


def _values(fit: Mapping, names: Sequence[str]) -> np.ndarray:
    return np.array([float(fit["parameters"][n]["value"]) for n in names])


def _param_rows(fit: Mapping, names: Sequence[str], truth: CornerParams | None):
    rows = []
    for n in names:
        p = fit["parameters"].get(n)
        if p is None:
            continue
        v, std = float(p["value"]), p.get("std")
        row = [n, "free" if p.get("free") else "fixed", _num(v, 5),
               _num(std, 3) if std is not None else "–", _num(p.get("nominal"), 5)]
        if truth is not None:
            t = value3d(truth, n)
            row += [_num(t, 5), _num((v - t) / std, 3) if std else "–"]
            nom = p.get("nominal")
            row.append(_num((t - nom) / std, 3) if std and nom is not None else "–")
        row.append(FIT_PARAM3D_INFO[n][0])
        rows.append(tuple(row))
    head = ("name", "free", "value", "std", "nominal") + (
        ("truth", "(value-truth)/std", "(truth-nominal)/std") if truth is not None else ()
    ) + ("unit",)
    return head, tuple(rows)


def _axes_table(fit: Mapping, truth: CornerParams | None) -> tuple[Table, list[str]]:
    """Principal moments and axes with their std (and the truth's)."""
    names = list(THETA_ENTRIES)
    pa = principal_axes(_values(fit, names), fit_covariance(fit, names))
    pt = None if truth is None else principal_axes([value3d(truth, n) for n in names])
    rows = []
    for k in range(3):
        ax, sd = pa.axes[:, k], pa.axes_std[:, k]
        row = [f"{k + 1}", _num(pa.moments[k], 5), _num(pa.moments_std[k], 3),
               "(" + ", ".join(f"{a:+.4f}" for a in ax) + ")",
               "(" + ", ".join(_num(s, 2) for s in sd) + ")",
               _num(pa.axes_std_deg[k], 3), _num(pa.gap_z[k], 3),
               "yes" if pa.resolved()[k] else "no"]
        if pt is not None:
            row += [_num(pt.moments[k], 5), _num(angle_deg(ax, pt.axes[:, k]), 3)]
        rows.append(tuple(row))
    head = ("axis", "moment [kg m^2]", "std", "direction in {B}", "component std",
            "axis std [deg]", "gap / std", "resolved") + (
        ("true moment", "angle to true axis [deg]") if pt is not None else ())
    paras = [
        "Principal moments (eigenvalues of Theta, ascending) and axes (unit eigenvectors in "
        "{B}) with first-order std propagated from the fit covariance of the six tensor "
        "entries. An axis is resolved when its moment is more than 3 std from the others; "
        "for the nominal cube two moments are equal (any axis perpendicular to the "
        "diagonal), so the data fix those two axes only through the asymmetry of the real "
        "body, and an unresolved axis's direction and std mean nothing."]
    return Table("principal-axes", "Principal moments and axes", head, tuple(rows)), paras


def _balance_table(fit: Mapping, truth: CornerParams | None) -> Table:
    """``c``, its tilt off the cube's diagonal and the balance point it implies, with std."""
    names = ["c_1", "c_2", "c_3"]
    c, cov = _values(fit, names), fit_covariance(fit, names)
    eq, ecov = equilibrium_with_cov(c, cov)
    esd = np.sqrt(np.diag(ecov))
    tilt = tilt_off_diagonal(c, cov)
    rows = [("|c| [kg m]", _num(np.linalg.norm(c), 5),
             _num(float(np.sqrt(c @ cov @ c)) / np.linalg.norm(c), 3),
             "–" if truth is None else _num(np.linalg.norm(truth.c), 5)),
            ("angle of c off the diagonal (1,1,1) [deg]", _num(tilt[0], 4), _num(tilt[1], 3),
             "–" if truth is None else _num(angle_deg(truth.c, np.ones(3)), 4)),
            ("balance point pitch beta0 [deg]", _num(np.degrees(eq[0]), 6),
             _num(np.degrees(esd[0]), 3),
             "–" if truth is None else _num(np.degrees(_eq(truth)[0]), 6)),
            ("balance point roll gamma0 [deg]", _num(np.degrees(eq[1]), 6),
             _num(np.degrees(esd[1]), 3),
             "–" if truth is None else _num(np.degrees(_eq(truth)[1]), 6))]
    return Table("balance-point", "First mass moment and the balance point it implies",
                 ("quantity", "value", "std", "truth"), tuple(rows))


def _eq(p: CornerParams) -> np.ndarray:
    from cubli_sysid.corner.model import corner_equilibrium

    return corner_equilibrium(p)[1:]


def _model_grid(fit: Mapping, frf: FRFData) -> list[Plot]:
    """The Fig. 8 grid with the fitted model, in the MIMO report's output groups."""
    from cubli_sysid.corner.fitparams import FIT_PARAMETERS3D, with_values3d
    from cubli_sysid.corner.params import NOMINAL3D
    from cubli_sysid.models import get_model
    from cubli_sysid.plots import g_unit
    from cubli_sysid.report.mimo import _groups, _units

    model = get_model("corner")
    vals = {n: float(e["value"]) for n, e in fit["parameters"].items() if n in FIT_PARAMETERS3D}
    Gm_all = model.frf(with_values3d(NOMINAL3D, vals), np.asarray(frf.f), frf.fs)
    units = _units()
    plots = []
    for k, rows in enumerate(_groups([o for o in frf.outputs if o in model.outputs])):
        idx = [frf.output_index(o) for o in rows]
        midx = [model.outputs.index(o) for o in rows]
        plots.append(Plot(
            key=f"fig8-model-{k}", title=f"Fig. 8 grid with the fitted model: {', '.join(rows)}",
            caption=(f"{', '.join(rows)} from {', '.join(frf.inputs)}: measured |G| (green), "
                     "fitted sampled-data model (blue), |G - G_model| (purple), total std "
                     "(red) [dB]."),
            kind="frf_grid_model",
            data=dict(f=np.asarray(frf.f), G=frf.G[idx], G_model=Gm_all[midx],
                      var_total=frf.var_total[idx], outputs=rows, inputs=frf.inputs,
                      units=[g_unit(units[o]) if o in units else "" for o in rows],
                      title=f"FRF and fitted model -> {', '.join(rows)}")))
    return plots


def fit_sections(frf: FRFData, fit: Mapping, truth: CornerParams | None = None) -> list[Section]:
    """The sections of a corner fit (module docstring), without the controller comparison."""
    from cubli_sysid.report.sections import _cost_table

    theta = list(THETA_ENTRIES)
    head, rows = _param_rows(fit, theta, truth)
    axes, axes_paras = _axes_table(fit, truth)
    others = [n for n in fit["parameters"] if n not in theta]
    head2, rows2 = _param_rows(fit, others, truth)
    cost_table, verdict = _cost_table(fit)
    paras = [verdict, "Theta is the inertia about the pivot O with the wheels locked, in {B}."]
    if truth is not None:
        paras.append("The experiment records the simulator's true plant: '(value-truth)/std' "
                     "tests the estimate, '(truth-nominal)/std' says how far from nominal "
                     "the truth is in std of the estimate (above 3: the shift is resolved).")
    sections = [
        Section("fit-grid", "Frequency response with the fitted model",
                ("The sampled-data corner model (eq. 21 linearised at the fitted parameters' "
                 "own corner equilibrium, zero-order hold at fs) against the measured FRF.",),
                plots=tuple(_model_grid(fit, frf))),
        Section("tensor", "Inertia tensor, principal axes and balance point",
                tuple(paras + axes_paras),
                (Table("tensor", "Inertia tensor about the pivot (wheels locked)", head, rows),
                 axes, _balance_table(fit, truth),
                 Table("wheel-params", "First mass moment and wheel parameters", head2, rows2),
                 cost_table)),
    ]
    corr = fit.get("correlation") or {}
    if corr.get("names"):
        sections.append(Section("correlation", "Parameter correlation", plots=(Plot(
            key="correlation", title="parameter correlation",
            caption="Correlation matrix of the free parameters' estimates.",
            kind="correlation", data=dict(names=list(corr["names"]),
                                          matrix=np.asarray(corr["matrix"], dtype=float),
                                          figsize=(8.0, 7.0))),)))
    return sections


def comparison_section(comparison: Mapping) -> Section:
    """Before/after balancing: ``{"t": (n,), "runs": {label: {"metrics": dict,
    "tilt_deg": (n,), "omega_w": (n,)}}, "note": str}``."""
    runs = comparison["runs"]
    rows = []
    for label, r in runs.items():
        m = r["metrics"]
        rows.append((label, _num(m["tilt_rms_deg"], 4), _num(m["tilt_max_deg"], 4),
                     _num(m["omega_w_rms"], 4), _num(m["omega_h_rms"], 4),
                     _num(m.get("u_rms"), 4)))
    labels = list(runs)
    paras = ["The same experiment (excitation and noise, same seed) on the true plant under "
             "each controller. Tilt is the angle between the vertical and the true centre of "
             "mass direction, i.e. from the plant's true balance point, on the simulator's "
             "true attitude."]
    a = runs[labels[0]]["metrics"]
    for other in labels[1:]:
        b = runs[other]["metrics"]
        paras.append(f"{other} against {labels[0]}: tilt rms "
                     f"{100 * (b['tilt_rms_deg'] / a['tilt_rms_deg'] - 1):+.1f} %, wheel-speed "
                     f"rms {100 * (b['omega_w_rms'] / a['omega_w_rms'] - 1):+.1f} %.")
    if comparison.get("note"):
        paras.append(str(comparison["note"]))
    plot = Plot(key="balance", title="balancing before and after",
                caption="Tilt from the true balance point and wheel-speed magnitude "
                        "|omega_w| (all three wheels) under the controllers compared (same "
                        "excitation and noise), over the logged samples without the transient "
                        "periods; bottom: the tilt rms block by block over the whole run.",
                kind="balance",
                data=dict(t=np.asarray(comparison["t"]),
                          runs={k: {"tilt_deg": np.asarray(v["tilt_deg"]),
                                    "omega_w": np.asarray(v["omega_w"])}
                                for k, v in runs.items()}))
    return Section("controller", "Controller designed on the fit against the nominal one",
                   tuple(paras),
                   (Table("controller-rms", "Balancing under each controller (true states)",
                          ("controller", "tilt rms [deg]", "tilt max [deg]",
                           "wheel rate rms, per wheel [rad/s]", "housing rate rms [rad/s]",
                           "current rms [A]"), tuple(rows)),), (plot,))


def build_corner_report(frf: FRFData, fit: Mapping, sources: Sequence[SourceFile] = (),
                        title: str | None = None, corner=None, experiment: int = 0,  # noqa: ANN001
                        truth: CornerParams | None = None,
                        comparison: Mapping | None = None) -> ReportContent:
    """The MIMO report of ``frf`` with the corner fit's sections (and the comparison) after
    its frequency-response section."""
    from dataclasses import replace

    from cubli_sysid.report.mimo import build_mimo_report

    base = build_mimo_report(frf, sources, title, corner, experiment)
    extra = fit_sections(frf, fit, truth)
    if comparison is not None:
        extra.append(comparison_section(comparison))
    secs = list(base.sections)
    at = next((i + 1 for i, s in enumerate(secs) if s.key == "frf"), len(secs))
    warns = list(base.warnings) + [f"fit: {w}" for w in fit.get("warnings") or []]
    return replace(base, sections=tuple(secs[:at] + extra + secs[at:]),
                   warnings=tuple(dict.fromkeys(warns)))


def truth_of_log(corner) -> CornerParams | None:  # noqa: ANN001
    """The true plant recorded in a corner log's metadata (None if absent or invalid)."""
    from cubli_sysid.errors import CubliError

    d = (getattr(corner, "metadata", None) or {}).get("params")
    if not isinstance(d, Mapping):
        return None
    try:
        return CornerParams(**d)
    except (CubliError, TypeError):
        return None


def collect_corner_report(frf_path, frf: FRFData, fit_path, experiment_path=None,  # noqa: ANN001
                          title: str | None = None, realization: int = 0,
                          comparison: Mapping | None = None,
                          compare: Sequence = ()) -> ReportContent:
    """:func:`build_corner_report` from files: the FRF, the corner fit JSON and, optionally,
    the corner log (time view and the true plant) and corner logs of the same plant under
    other controllers to compare with it (``compare``, :func:`comparison_from_logs`)."""
    from pathlib import Path

    from cubli_sysid.errors import CubliError
    from cubli_sysid.io.files import sha256_file
    from cubli_sysid.report.fitdata import read_fit
    from cubli_sysid.report.mimo import read_corner_view

    fit = read_fit(fit_path)
    if fit.get("model_name") != "corner":
        raise CubliError(f"{fit_path}: a fit of the {fit.get('model_name', 'edge')} model; a "
                         "multi-input FRF's report takes a corner fit")
    sources = [SourceFile("FRF", Path(frf_path).name, sha256_file(frf_path)),
               SourceFile("fit", Path(fit_path).name, sha256_file(fit_path))]
    corner = read_corner_view(experiment_path, realization, sources, "a corner fit")
    if compare:
        if experiment_path is None:
            raise CubliError("--compare needs --experiment (the run the others are compared "
                             "with)")
        comparison = comparison_from_logs([experiment_path, *compare])
        sources += [SourceFile("compared run", Path(p).name, sha256_file(p)) for p in compare]
    return build_corner_report(frf, fit, sources, title, corner, realization,
                               truth_of_log(corner), comparison)


#: What the comparison says about the balance point when the controllers have integrators.
INTEGRATOR_NOTE = (
    "With the wheel-angle integrators the Cubli settles at its true balance point whatever "
    "balance point a controller was designed about, so a wrong model balance point costs no "
    "steady offset; what a redesign changes is the gains (from the linearisation at the "
    "true centre-of-mass direction and inertia). Without integrators a controller holds the "
    "Cubli at its model's balance point, and a few degrees off the true one it falls.")


def comparison_from_runs(plant: CornerParams, runs: Mapping, skip: int = 0,
                         note: str | None = None) -> dict:
    """The data of :func:`comparison_section` from corner runs of one plant.

    Parameters
    ----------
    plant : CornerParams
        The true plant (the tilt is measured from its balance point).
    runs : mapping label -> CornerResult
        Runs under the controllers compared, in order (before first); the same excitation
        and seed make them comparable sample by sample.
    skip : int
        Samples left out at the start of every segment (the transient periods).
    note : str, optional
        A paragraph; default :data:`INTEGRATOR_NOTE` when every run has integrators.
    """
    from cubli_sysid.corner.balancing import balance_metrics, tilt_from_balance_deg

    out, n = {}, None
    for label, res in runs.items():
        tr = res.truth
        beta = np.concatenate([s["beta"][skip:] for s in tr])
        gamma = np.concatenate([s["gamma"][skip:] for s in tr])
        ww = np.stack([np.concatenate([s[f"omega_w{i}"][skip:] for s in tr]) for i in (1, 2, 3)])
        n = beta.size if n is None else min(n, beta.size)
        out[label] = {"tilt_deg": tilt_from_balance_deg(plant, beta, gamma),
                      "omega_w": np.sqrt(np.sum(ww ** 2, axis=0)),
                      "metrics": balance_metrics(plant, tr, res.realizations, skip).as_dict()}
    for r in out.values():  # a common time axis (runs of one design have the same length)
        r["tilt_deg"], r["omega_w"] = r["tilt_deg"][:n], r["omega_w"][:n]
    fs = next(iter(runs.values())).fs
    integ = all((res.metadata.get("controller") or {}).get("integrator", False)
                for res in runs.values())
    return {"t": np.arange(n or 0) / fs, "runs": out,
            "note": note if note is not None else (INTEGRATOR_NOTE if integ else "")}


def comparison_from_logs(paths: Sequence, labels: Sequence[str] | None = None) -> dict:
    """:func:`comparison_from_runs` of corner logs (HDF5 of ``simulate --mode corner``) of one
    simulated plant (the plant recorded in their metadata; CubliError if they differ or
    record none)."""
    from pathlib import Path

    from cubli_sysid.errors import CubliError
    from cubli_sysid.io.corner_log import read_corner_hdf5

    logs = [read_corner_hdf5(p) for p in paths]
    plants = [truth_of_log(r) for r in logs]
    if plants[0] is None:
        raise CubliError(f"{paths[0]}: the log records no simulated plant to measure the tilt "
                         "from (a comparison needs simulated runs)")
    for p, q in zip(paths[1:], plants[1:], strict=True):
        if q is None or not all(np.allclose(getattr(q, k), getattr(plants[0], k), rtol=1e-12,
                                            atol=0) for k in ("Theta", "c", "Theta_w", "C_w")):
            raise CubliError(f"{p}: not a run of the same plant as {paths[0]}; a controller "
                             "comparison needs runs of one plant")
    d = logs[0].design
    skip = 0 if d is None else d.transient_periods * d.samples_per_period
    labels = list(labels) if labels else [Path(p).name for p in paths]
    return comparison_from_runs(plants[0], dict(zip(labels, logs, strict=True)), skip)
