"""`cubli-sysid design`: a random-phase multisine excitation (paper eq. 25)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def design(
    output: str = typer.Option(  # str: Path would drop a trailing '/'
        ..., "-o", "--output", metavar="<path>", help="Design file to write (HDF5: .h5 or .hdf5)."
    ),
    fs: float = typer.Option(50.0, "--fs", help="Sample rate [Hz]."),
    f_min: float = typer.Option(0.1, "--f-min", help="Lowest line [Hz] (>= --df)."),
    f_max: float = typer.Option(5.0, "--f-max", help="Highest line [Hz] (< fs/2)."),
    df: float = typer.Option(
        0.1, "--df", help="Line spacing [Hz]; N = fs/df samples a period must be an integer."
    ),
    realizations: int = typer.Option(4, "--realizations", help="R, phase realizations (>= 2)."),
    periods: int = typer.Option(7, "--periods", help="P, recorded periods each (>= 2)."),
    transient_periods: int = typer.Option(
        1, "--transient-periods", help="Periods played first and dropped (>= 0)."
    ),
    rms: float = typer.Option(0.15, "--rms", help="Rms of the whole signal [A]."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random choice."),
    lines: str = typer.Option(
        "full", "--lines",
        help="full | odd | random-odd (one odd line per group left out for detection).",
    ),
    group_size: int | None = typer.Option(
        None, "--group-size",
        help="Consecutive odd lines per group (default 3); only with --lines random-odd.",
    ),
    phases: str = typer.Option(
        "random", "--phases",
        help="random | schroeder | minimized (crest factor lowered from the random start).",
    ),
    amplitudes: Path | None = typer.Option(
        None, "--amplitudes",
        help="CSV 'f,amplitude' of the amplitude spectrum shape (default flat), "
        "interpolated onto the lines; scaled to --rms.",
    ),
    max_current: float | None = typer.Option(
        None, "--max-current",
        help="Refuse a design whose peak exceeds this [A]; default the nominal i_max (5 A).",
    ),
    export: list[str] = typer.Option(
        [], "--export",
        help="Also write 'csv' (one per realization) and/or 'c' (header) beside -o; "
        "repeatable or comma-separated (--export csv,c).",
    ),
    inputs: int = typer.Option(
        1, "--inputs",
        help="Inputs: 1 = one edge (default); 3 = the corner's three wheels, an orthogonal "
             "multisine played in 3 experiments per realization (/design3d); --rms, "
             "--amplitudes and --max-current then apply to every wheel.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace existing output files."),
    optimize: bool = typer.Option(
        False, "--optimize",
        help="Choose the amplitude per line (and per wheel with --inputs 3) that minimises "
             "a criterion of the predicted parameter covariance (at --rms, within "
             "--max-current).",
    ),
    criterion: str | None = typer.Option(
        None, "--criterion", help="With --optimize: D (log det, default) or A (sum of the "
        "relative variances)."),
    target: str | None = typer.Option(
        None, "--target", metavar="NAME,NAME",
        help="With --optimize: minimise the relative variances of these parameters."),
    prior: Path | None = typer.Option(
        None, "--prior", help="With --optimize: parameter TOML or fit JSON of the prior plant "
        "(default nominal; a corner file or fit with --inputs 3)."),
    noise_frf: Path | None = typer.Option(
        None, "--noise-frf", help="With --optimize: a previous FRF file whose noise covariance "
        "sets the noise level (default: the simulator's noise settings; required with "
        "--inputs 3)."),
    free: str | None = typer.Option(
        None, "--free", metavar="NAME,NAME",
        help="With --optimize: free parameters (default: the prior fit's, else "
             "C_w,Theta,Theta_w,l_h; with --inputs 3 all but K_m_1..3)."),
) -> None:
    """Design a random-phase multisine excitation and write it (with optional exports)."""
    from cubli_sysid.workflows.design import make_design_files

    opt_given = [n for n, v in (("--criterion", criterion), ("--target", target),
                                ("--prior", prior), ("--noise-frf", noise_frf),
                                ("--free", free)) if v is not None]
    if optimize or opt_given:
        _optimize(optimize, opt_given, output, export, force, inputs, criterion, target, prior,
                  noise_frf, free, fs=fs, f_min=f_min, f_max=f_max, df=df,
                  realizations=realizations, periods=periods,
                  transient_periods=transient_periods, rms=rms, seed=seed, lines=lines,
                  group_size=group_size, phases=phases, amplitude_spectrum=amplitudes,
                  max_current=max_current)
        return
    result = make_design_files(
        output, export=export, force=force, inputs=inputs, fs=fs, f_min=f_min, f_max=f_max, df=df,
        realizations=realizations, periods=periods, transient_periods=transient_periods,
        rms=rms, seed=seed, lines=lines, group_size=group_size, phases=phases,
        amplitude_spectrum=amplitudes, max_current=max_current,
    )
    _print_summary(result)


def _names(text: str | None) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip()) if text else ()


def _optimize(optimize: bool, given: list[str], output: str, export: list[str], force: bool,
              inputs: int, criterion: str | None, target: str | None, prior: Path | None,
              noise_frf: Path | None, free: str | None, **options: object) -> None:
    """``design --optimize``: check the option set, optimize, print both predictions."""
    from cubli_sysid.errors import CubliError
    from cubli_sysid.workflows.design_optimize import make_optimized_design_files

    if not optimize:
        raise CubliError(f"{given[0]} only applies with --optimize")
    if inputs not in (1, 3):
        raise CubliError(f"--optimize designs edge (--inputs 1) or corner (--inputs 3) "
                         f"experiments, got --inputs {inputs}")
    if options.get("amplitude_spectrum") is not None:
        raise CubliError("--amplitudes cannot be combined with --optimize (the optimization "
                         "chooses the amplitudes)")
    if target is not None and not _names(target):
        raise CubliError("--target: no parameter given")
    if inputs == 3:
        from cubli_sysid.workflows.design_optimize import make_optimized_design3d_files

        make_optimized_design_files = make_optimized_design3d_files  # noqa: N806
    result = make_optimized_design_files(
        output, export=export, force=force, criterion=criterion, targets=_names(target),
        prior=prior, noise_frf=noise_frf, free=_names(free) or None, **options)
    _print_summary(result, before_files=_print_prediction)


def _print_prediction(result) -> None:  # noqa: ANN001
    """The predicted std of every free parameter, optimized against flat."""
    import numpy as np
    from rich.table import Table

    o = result.optimal
    p, p_flat = 0.5 * o.design.amplitudes**2, 0.5 * o.flat.amplitudes**2
    corner = p.ndim == 2
    if corner:
        from cubli_sysid.corner.plant import CORNER_MODEL as model
    else:
        from cubli_sysid.edge.plant import EDGE_MODEL as model
    what = {"D": "D-optimal (log det of the relative covariance)",
            "A": "A-optimal (sum of the relative variances)",
            "targets": f"sum of the relative variances of {', '.join(o.targets)}"}[o.criterion]
    info = Table(show_header=False, box=None, pad_edge=False)
    info.add_column(style="bold")
    info.add_column()
    info.add_row("optimized", what + ("" if o.optimum.converged else " (not converged)"))
    info.add_row("prior", result.prior_source)
    info.add_row("noise", str(o.design.extra.get("optimized_noise_frf", "?")) + ", outputs "
                 + ", ".join(o.design.extra.get("optimized_outputs", [])))
    scale = np.atleast_1d(o.rms_scale)
    rms_r = np.sqrt(np.atleast_2d(p).sum(-1))

    def each(v) -> str:  # noqa: ANN001
        return ", ".join(f"{x:.4g}" for x in np.atleast_1d(v))

    info.add_row("rms of r", f"{each(rms_r)} A (flat design at the same rms"
                 + (" per wheel)" if corner else ")")
                 + (f", scaled by {each(scale)} for --max-current" if np.any(scale < 1)
                    else ""))
    info.add_row("rms of u", f"{each(o.info.current_rms(p))} A optimized, "
                 f"{each(o.info.current_rms(p_flat))} A flat (excited part, closed loop)")
    for i, pw in enumerate(np.atleast_2d(p)):
        top = np.argsort(pw)[::-1][:5]
        info.add_row("largest lines" + (f" u{i + 1}" if corner else ""),
                     ", ".join(f"{o.design.f[k]:g} Hz {100 * pw[k] / pw.sum():.0f} %"
                               for k in top))
    out.print(info)
    table = Table(title="predicted std")
    for c in ("parameter", "unit", "prior", "flat", "optimized", "ratio"):
        table.add_column(c, justify="left" if c in ("parameter", "unit") else "right")
    for j, n in enumerate(o.info.names):
        mark = " *" if n in o.targets else ""
        table.add_row(n + mark, model.param_info[n].unit, f"{o.info.values[j]:.4g}",
                      f"{o.std_flat[j]:.3g}", f"{o.std[j]:.3g}",
                      f"{o.std[j] / o.std_flat[j]:.3f}")
    out.print(table)


def _print_summary(result, before_files=None) -> None:  # noqa: ANN001
    from rich.table import Table

    from cubli_sysid.excitation.orthogonal import OrthogonalSummary

    if isinstance(result.summary, OrthogonalSummary):
        _print_orthogonal(result, before_files)
        return
    s = result.summary
    info = Table(show_header=False, box=None, pad_edge=False)
    info.add_column(style="bold")
    info.add_column()
    info.add_row("lines", f"{s.n_lines} ({s.line_type}), {s.f_low:g} to {s.f_high:g} Hz "
                 f"every {s.df:g} Hz" + (f", {s.n_detection} detection lines"
                                         if s.n_detection else ""))
    info.add_row("phases", s.phase_type)
    info.add_row("period", f"N = {s.samples_per_period} samples at {s.fs:g} Hz = "
                 f"{s.period_duration:g} s")
    info.add_row("experiment", f"R = {s.realizations} x ({s.transient_periods} transient + "
                 f"P = {s.periods}) periods = {s.duration:g} s ({s.duration / 60:.1f} min)")
    out.print(info)
    table = Table(title=None)
    table.add_column("realization", justify="right")
    table.add_column("rms [A]", justify="right")
    table.add_column("peak [A]", justify="right")
    table.add_column("crest factor", justify="right")
    for i in range(s.realizations):
        table.add_row(str(i), f"{s.rms[i]:.4f}", f"{s.peak[i]:.4f}", f"{s.crest[i]:.3f}")
    out.print(table)
    if before_files is not None:
        before_files(result)
    for p in result.files:
        out.print(f"wrote {p}", markup=False)


def _print_orthogonal(result, before_files=None) -> None:  # noqa: ANN001
    """The summary of ``design --inputs N`` (one row per realization and experiment)."""
    from rich.table import Table

    s = result.summary
    d = s.design
    info = Table(show_header=False, box=None, pad_edge=False)
    info.add_column(style="bold")
    info.add_column()
    info.add_row("inputs", f"{d.inputs}, orthogonal (phases + 2 pi i e / {d.inputs}), "
                 f"cond(U) = {s.condition:.3g}")
    info.add_row("lines", f"{s.n_lines} ({d.extra.get('line_type', '?')}), {s.f_low:g} to "
                 f"{s.f_high:g} Hz every {s.df:g} Hz"
                 + (f", {s.n_detection} detection lines" if s.n_detection else ""))
    info.add_row("phases", str(d.extra.get("phase_type", "?")))
    info.add_row("period", f"N = {d.samples_per_period} samples at {d.fs:g} Hz = "
                 f"{d.samples_per_period / d.fs:g} s")
    info.add_row("experiment", f"R = {d.realizations} x {d.experiments} experiments x "
                 f"({d.transient_periods} transient + P = {d.periods}) periods = "
                 f"{d.duration:g} s ({d.duration / 60:.1f} min)")
    out.print(info)
    table = Table(title=None)
    table.add_column("r", justify="right")
    table.add_column("e", justify="right")
    for i in range(d.inputs):
        table.add_column(f"peak{i + 1} [A]", justify="right")
    for i in range(d.inputs):
        table.add_column(f"crest{i + 1}", justify="right")
    for a in range(d.realizations):
        for e in range(d.experiments):
            table.add_row(str(a), str(e), *(f"{v:.4f}" for v in s.peak[a, e]),
                          *(f"{v:.3f}" for v in s.crest[a, e]))
    out.print(table)
    out.print(f"rms of every input {', '.join(f'{v:.4f}' for v in s.rms.max(axis=(0, 1)))} A",
              markup=False)
    if before_files is not None:
        before_files(result)
    for p in result.files:
        out.print(f"wrote {p}", markup=False)
