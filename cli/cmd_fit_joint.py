"""`cubli-sysid fit-joint`: one fit of the 3D parameters to the edge FRFs (and a corner FRF)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out, warn
from .cmd_fit import _fmt, _parse_fix, _split


def fit_joint(
    frf_files: list[Path] = typer.Argument(
        ..., help="FRF HDF5 files from 'estimate': edge FRFs (one input; say which edge "
                  "with --edges) and at most one corner FRF (three inputs)."),
    output: str = typer.Option(..., "-o", "--output", metavar="PATH",
                               help="Fit JSON to write (.json; corner parameter names)."),
    edges: str | None = typer.Option(
        None, "--edges", help="The edge of each edge FRF, in the order of the files: 1, 2, "
        "3 = the edges along B e1, e2, e3 (e.g. --edges 1,2,3)."),
    params: Path | None = typer.Option(
        None, "--params", help="3D parameter TOML with the start values, the fixed "
        "parameters and the masses (default: the shipped nominal file)."),
    free: str | None = typer.Option(
        None, "--free", help="Comma-separated free parameters (Theta_11 .. Theta_23, "
        "c_1..3, Theta_w_1..3, C_w_1..3, K_m_1..3; default all the FRFs see but K_m, and "
        "no Theta_ij (i != j) without a corner FRF)."),
    fix: list[str] = typer.Option(
        [], "--fix", help="NAME=VALUE: hold a parameter at VALUE [SI]; repeatable."),
    cost: str = typer.Option(
        "auto", "--cost", help="auto | sml | paper, for every FRF (as 'fit')."),
    uncertainty: str = typer.Option(
        "auto", "--uncertainty", help="auto | lines | realizations (as 'fit')."),
    params_out: Path | None = typer.Option(
        None, "--params-out", help="Also write the fitted 3D parameters as a parameter "
        "TOML ('simulate --mode corner --params' reads it)."),
    starts: int = typer.Option(4, "--starts", help="Optimiser starts (multi-start)."),
    force: bool = typer.Option(False, "--force", help="Replace existing outputs."),
) -> None:
    """Fit the 3D parameters to the three edge FRFs (paper section IV) and optionally a
    corner FRF at once, with uncertainties, and the std from the edges alone."""
    from rich import box
    from rich.table import Table

    from cubli_sysid.workflows.fit_joint import run_fit_joint

    res = run_fit_joint(frf_files, output, edges=edges, params_path=params,
                        params_out=params_out, force=force, free=_split(free),
                        fixed=_parse_fix(fix), cost=cost, uncertainty=uncertainty,
                        n_starts=starts)
    corner = any(t.edge is None for t in res.terms)
    table = Table(title=f"joint fit of {', '.join(res.labels)}", box=box.SIMPLE_HEAD,
                  pad_edge=False, padding=(0, 0, 0, 1))
    cols = ["parameter", "value", "std", "CRB"] + (["CRB edges"] if corner else []) + [
        "rel. std", "unit", "change"]
    for col in cols:
        table.add_column(col, justify="left" if col in ("parameter", "unit") else "right",
                         no_wrap=col != "unit")
    for row in res.table():
        if not row["free"]:
            continue
        cells = [row["name"], _fmt(row["value"]), _fmt(row["std"], ".3g"),
                 _fmt(row["crb"], ".3g")]
        if corner:
            cells.append(_fmt(row["crb_edges"], ".3g"))
        cells += ["-" if row["rel_std"] is None else f"{100 * row['rel_std']:.3g} %",
                  row["unit"], "-" if row["change"] is None else f"{100 * row['change']:+.1f} %"]
        table.add_row(*cells)
    out.print(table)
    fixed = [r["name"] for r in res.table() if not r["free"]]
    out.print(f"fixed: {', '.join(fixed)}", markup=False, soft_wrap=True)
    for t in res.terms:
        out.print(f"{t.label} ({t.frf_file}): cost {t.cost:.4g}, expected {t.expected_cost:.4g}"
                  f" +- {t.cost_std:.3g}: {t.validation['verdict']}; {t.weighting.description}",
                  markup=False, soft_wrap=True)
    out.print(f"cost V = {res.cost:.4g}, expected {res.expected_cost:.4g} +- "
              f"{res.cost_std:.3g} (z = {res.cost_z:+.2f}): {res.verdict}", markup=False)
    out.print(f"uncertainty: {res.uncertainty['description']}", markup=False, soft_wrap=True)
    out.print(f"optimiser: {res.message}", markup=False, soft_wrap=True)
    for note in res.notes:
        out.print(f"note: {note}", markup=False, soft_wrap=True)
    out.print(f"wrote {output}" + (f" and {params_out}" if params_out else ""), markup=False)
    for t in res.terms:
        if t.cost_note:
            warn(f"{t.label}: {t.cost_note}")
    for text in res.warnings:
        warn(text)
