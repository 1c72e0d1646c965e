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
) -> None:
    """Design a random-phase multisine excitation and write it (with optional exports)."""
    from cubli_sysid.workflows.design import make_design_files

    result = make_design_files(
        output, export=export, force=force, inputs=inputs, fs=fs, f_min=f_min, f_max=f_max, df=df,
        realizations=realizations, periods=periods, transient_periods=transient_periods,
        rms=rms, seed=seed, lines=lines, group_size=group_size, phases=phases,
        amplitude_spectrum=amplitudes, max_current=max_current,
    )
    _print_summary(result)


def _print_summary(result) -> None:  # noqa: ANN001
    from rich.table import Table

    from cubli_sysid.excitation.orthogonal import OrthogonalSummary

    if isinstance(result.summary, OrthogonalSummary):
        _print_orthogonal(result)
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
    for p in result.files:
        out.print(f"wrote {p}", markup=False)


def _print_orthogonal(result) -> None:  # noqa: ANN001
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
    for p in result.files:
        out.print(f"wrote {p}", markup=False)
