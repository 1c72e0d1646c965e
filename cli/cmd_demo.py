"""`cubli-sysid demo`: the whole workflow on the simulator, end to end."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def demo(
    output: Path = typer.Option(
        Path("cubli-sysid-demo"), "-o", "--output", help="Directory for every file written."),
    seed: int = typer.Option(
        0, "--seed", help="Seed of the design; the simulation uses seed + 1."),
    fast: bool = typer.Option(
        False, "--fast", help="A shorter experiment (0.2 Hz grid, 3 periods), for a quick look."),
    no_pdf: bool = typer.Option(False, "--no-pdf", help="Skip the PDF report."),
    force: bool = typer.Option(False, "--force", help="Replace the files of an earlier demo."),
) -> None:
    """Design, simulate (HDF5 and ROS 2 MCAP), estimate, fit and report on the simulator."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from cubli_sysid.workflows.demo import STEPS, run_demo

    with Progress(TextColumn("{task.description:<12}"), BarColumn(), TimeElapsedColumn(),
                  console=out, transient=True) as bar:
        task = bar.add_task("demo", total=len(STEPS))
        seen: list[str] = []

        def progress(step: str) -> None:
            if seen:
                bar.advance(task)
            seen.append(step)
            bar.update(task, description=step)

        res = run_demo(output, seed=seed, fast=fast, force=force, pdf=not no_pdf,
                       progress=progress)
        bar.advance(task)

    s = res.frf_summary
    out.print(f"FRF: {s['lines']} lines {s['f_min']:g}-{s['f_max']:g} Hz, R = {s['realizations']}, "
              f"P = {s['periods']}; MCAP and HDF5 logs give the same FRF "
              f"(max relative difference {res.mcap_vs_hdf5:.1e})", markup=False, soft_wrap=True)
    for name, o in s["outputs"].items():
        out.print(f"  {name:<8} median SNR {o['snr_db']:5.1f} dB, total over noise variance "
                  f"{o['total_over_noise_db']:4.1f} dB", markup=False)
    table = Table(title="Fitted parameters against the simulator's truth")
    for col in ("parameter", "truth", "linear truth", "estimate", "std", "(est-lin)/std",
                "unit"):
        table.add_column(col, justify="left" if col in ("parameter", "unit") else "right")
    for row in res.comparison():
        table.add_row(row["name"], f"{row['truth']:.4g}", f"{row['linear_truth']:.4g}",
                      f"{row['value']:.4g}", f"{row['std']:.2g}" if row["std"] else "-",
                      f"{row['z']:+.2f}", row["unit"])
    out.print(table)
    fit = res.fit
    out.print("linear truth: C_w plus the Bussgang gain of the wheel's Coulomb friction, the "
              "viscous friction a linear model sees (an approximation inside the loop)",
              markup=False, soft_wrap=True)
    out.print(f"cost {fit['cost']:.1f}, expected {fit['expected_cost']:.1f} "
              f"+- {fit.get('cost_std') or float('nan'):.1f} for a correct model: "
              f"{fit['verdict']}", markup=False, soft_wrap=True)
    detail = (fit.get("validation") or {}).get("detail")
    if detail and fit["verdict"] != "consistent":
        out.print(f"  {detail}", markup=False, soft_wrap=True)
    t = sum(res.timings.values())
    out.print(f"done in {t:.1f} s; report: {res.files['report_html']}"
              + (f" and {res.files['report_pdf']}" if "report_pdf" in res.files else ""),
              markup=False, soft_wrap=True)
