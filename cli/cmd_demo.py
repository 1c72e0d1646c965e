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
    corner: bool = typer.Option(
        False, "--corner",
        help="The 3D Cubli on its corner: fit the inertia tensor, redesign the LQR on the "
             "fit and compare the balancing (HTML report)."),
) -> None:
    """Design, simulate (HDF5 and ROS 2 MCAP), estimate, fit and report on the simulator."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    if corner:
        from cubli_sysid.errors import CubliError

        if fast:
            raise CubliError("--fast is for the edge demo (the corner demo is short already)")
        _corner_demo(output, seed, force)
        return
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


def _corner_demo(output: Path, seed: int, force: bool) -> None:
    """``demo --corner``: :func:`cubli_sysid.workflows.demo_corner.run_corner_demo`."""
    from rich.table import Table

    from cubli_sysid.workflows.demo_corner import STEPS, run_corner_demo

    def progress(step: str) -> None:
        out.print(f"[{STEPS.index(step) + 1}/{len(STEPS)}] {step}", markup=False)

    res = run_corner_demo(output, seed=seed, force=force, progress=progress)
    table = Table(title="Fitted corner parameters against the simulator's truth")
    for col in ("parameter", "truth", "nominal", "estimate", "std", "(est-truth)/std",
                "(truth-nom)/std", "unit"):
        table.add_column(col, justify="left" if col in ("parameter", "unit") else "right")
    for r in res.comparison():
        table.add_row(r["name"], f"{r['truth']:.5g}", f"{r['nominal']:.5g}",
                      f"{r['value']:.5g}", f"{r['std']:.2g}" if r["std"] else "-",
                      f"{r['z']:+.2f}", f"{r['shift']:+.1f}", r["unit"])
    out.print(table)
    fit = res.fit
    out.print(f"cost {fit['cost']:.1f}, expected {fit['expected_cost']:.1f} for a correct "
              f"model: {fit['verdict']}", markup=False, soft_wrap=True)
    b, a, t = res.before, res.after, res.reference
    out.print(f"balancing the true plant, same excitation and noise: tilt from the true "
              f"balance point rms {b['tilt_rms_deg']:.4f} deg (nominal LQR) -> "
              f"{a['tilt_rms_deg']:.4f} deg (redesigned), wheel speed rms "
              f"{b['omega_w_rms']:.3f} -> {a['omega_w_rms']:.3f} rad/s; the LQR of the true "
              f"parameters: {t['tilt_rms_deg']:.4f} deg, {t['omega_w_rms']:.3f} rad/s",
              markup=False, soft_wrap=True)
    out.print("(the wheel-angle integrators find the true balance point under either LQR; "
              "what the redesign changes is the gains, mostly through the direction of c)",
              markup=False, soft_wrap=True)
    out.print(f"done in {sum(res.timings.values()):.1f} s; report: {res.files['report_html']}",
              markup=False, soft_wrap=True)
