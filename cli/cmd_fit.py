"""`cubli-sysid fit`: maximum-likelihood fit of the edge or corner parameters to an FRF file."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out, warn


def _split(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [t.strip() for t in text.split(",") if t.strip()]


def _parse_fix(items: list[str]) -> dict[str, float]:
    from cubli_sysid.errors import CubliError

    fixed: dict[str, float] = {}
    for item in items:
        for part in item.split(","):
            part = part.strip()
            if not part:
                continue
            name, sep, value = part.partition("=")
            if not sep or not name.strip():
                raise CubliError(f"--fix: expected NAME=VALUE, got {part!r}")
            if name.strip() in fixed:
                raise CubliError(f"--fix: {name.strip()} is given twice")
            try:
                fixed[name.strip()] = float(value)
            except ValueError:
                raise CubliError(f"--fix: value of {name.strip()} is not a number: "
                                 f"{value!r}") from None
    return fixed


#: The cost in the printed summary.
COST_WORDS = {"sml": "sample maximum likelihood (weights at the model)",
              "paper": "paper eq. (31) (weights at G_hat)"}


def _fmt(x: float | None, spec: str = ".5g") -> str:
    return "-" if x is None else format(x, spec)


def fit(
    frf_file: Path = typer.Argument(..., help="FRF HDF5 file written by 'estimate'."),
    output: str = typer.Option(..., "-o", "--output", metavar="PATH",
                               help="Fit JSON to write (.json)."),
    params: Path | None = typer.Option(
        None, "--params", help="Parameter TOML with start values and the fixed parameters "
        "(default: the shipped nominal file of the model)."),
    model: str | None = typer.Option(
        None, "--model", help="edge | corner (default: the model with the FRF's inputs and "
        "outputs)."),
    free: str | None = typer.Option(
        None, "--free", help="Comma-separated free parameters (edge: default C_w,Theta,"
        "Theta_w,l_h, fittable K_m,C_w,Theta,Theta_w,l_h,tau; corner: default all but "
        "K_m_1..3, fittable Theta_11..Theta_23,c_1..3,Theta_w_1..3,C_w_1..3,K_m_1..3)."),
    fix: list[str] = typer.Option(
        [], "--fix", help="NAME=VALUE: hold a parameter at VALUE [SI]; repeatable."),
    outputs: str | None = typer.Option(
        None, "--outputs", help="Comma-separated FRF outputs to fit (default: all of "
        "theta_h,omega_h,omega_w in the file)."),
    cost: str = typer.Option(
        "auto", "--cost", help="auto | sml | paper: sml = sample maximum likelihood, "
        "equation errors of the mean spectra weighted at the model (default where the FRF "
        "file has the spectra covariances); paper = eq. (31), weights at G_hat."),
    weight: str = typer.Option(
        "auto", "--weight", help="auto | total | noise: total = per-output total variances "
        "(the paper, default for one output), noise = full noise covariance (default for "
        "several outputs)."),
    distortion: str = typer.Option(
        "none", "--distortion", help="none | rank1: rank1 = sample ML weighted by the "
        "noise covariance plus a rank-one input-referred distortion s_k v v^H, v = G_0 + "
        "(G_0 - G) T_k (G_0 the plain SML fit, T_k the input's response to the distortion; wheel "
        "friction; needs --cost sml, the noise weighting, one input; lowers the l_h bias "
        "under friction but understates the C_w std, see docs/validation.md)."),
    delay: bool = typer.Option(False, "--delay", help="Also fit the input delay tau [s]."),
    uncertainty: str = typer.Option(
        "auto", "--uncertainty", help="auto | lines | realizations: covariance from the "
        "per-line (co)variances, or from the scatter of the per-realization FRFs (auto: "
        "realizations when nonlinear distortions show)."),
    params_out: Path | None = typer.Option(
        None, "--params-out", help="Also write the fitted parameters as a parameter TOML."),
    starts: int = typer.Option(4, "--starts", help="Optimiser starts (multi-start)."),
    force: bool = typer.Option(False, "--force", help="Replace existing outputs."),
) -> None:
    """Fit the physical parameters eta to an FRF (sample ML or paper eq. 31), with
    uncertainties and the Cramer-Rao bound."""
    from rich import box
    from rich.table import Table

    from cubli_sysid.workflows.fit import run_fit

    result = run_fit(
        frf_file, output, params_path=params, params_out=params_out, force=force,
        free=_split(free), fixed=_parse_fix(fix), outputs=_split(outputs), weight=weight,
        delay=delay, n_starts=starts, uncertainty=uncertainty, cost=cost, model=model,
        distortion=distortion,
    )
    if result.weighting.note:
        warn(result.weighting.note)
    if result.cost_note:
        warn(result.cost_note)
    fitted = (", ".join(result.outputs) if len(result.outputs) <= 6 else
              f"{len(result.outputs)} elements {result.outputs[0]} .. {result.outputs[-1]}")
    table = Table(title=f"fit of {frf_file.name}: {fitted}",
                  box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0, 0, 1))
    for col in ("parameter", "value", "std", "CRB", "rel. std", "unit", "nominal",
                "change"):  # fits 80 columns: only the unit may wrap
        table.add_column(col, justify="left" if col in ("parameter", "unit") else "right",
                         no_wrap=col != "unit")
    at_bound = set(result.at_bound)
    for row in result.table():
        bound = row["name"] in at_bound
        table.add_row(
            row["name"],
            ("0" if row["name"] == "tau" and abs(row["value"]) < 1e-12 else
             _fmt(row["value"])) + (" (at bound)" if bound else ""),
            "-" if bound else _fmt(row["std"], ".3g") if row["free"] else "fixed",
            "-" if bound or not row["free"] or row["crb"] is None or row["crb"] != row["crb"]
            else _fmt(row["crb"], ".3g"),
            "-" if row["rel_std"] is None or bound or abs(row["value"]) < 1e-12
            else f"{100 * row['rel_std']:.3g} %",
            row["unit"],
            _fmt(row["nominal"]),
            "-" if row["change"] is None else f"{100 * row['change']:+.1f} %",
        )
    out.print(table)
    out.print(f"cost: {COST_WORDS.get(result.cost_key, result.cost_key)}", markup=False)
    out.print(f"weighting: {result.weighting.description}", markup=False)
    out.print(f"uncertainty: {result.uncertainty['description']}", markup=False)
    out.print(
        f"cost {'V_SML' if result.cost_key == 'sml' else 'V_ML'} = {result.cost:.4g}, "
        f"expected {result.expected_cost:.4g} "
        f"+- {result.cost_std:.3g} (z = {result.cost_z:+.2f}): {result.verdict}",
        markup=False,
    )
    out.print(f"optimiser: {result.message}", markup=False)
    out.print(f"wrote {output}" + (f" and {params_out}" if params_out else ""), markup=False)
    for text in result.warnings:
        warn(text)
