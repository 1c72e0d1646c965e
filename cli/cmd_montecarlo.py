"""`cubli-sysid montecarlo`: a Monte Carlo study of a design, on Dask."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import Terminated, out, state, warn


def _g(x: float, spec: str = ".4g") -> str:
    return "-" if x != x else format(x, spec)


def montecarlo(
    design: Path = typer.Argument(..., help="Design HDF5 file written by 'design'."),
    output: str = typer.Option(..., "-o", "--output", metavar="PATH",
                               help="Study HDF5 file to write (.h5), rewritten as runs "
                               "finish."),
    runs: int = typer.Option(100, "--runs", help="Simulated experiments."),
    seed: int = typer.Option(0, "--seed", help="Study seed; run i's seeds derive from it "
                             "and i alone."),
    params: Path | None = typer.Option(
        None, "--params", help="Parameter TOML of the true plant (default nominal); its "
        "C_c is the Coulomb friction when given."),
    prior: Path | None = typer.Option(
        None, "--prior", help="Prior TOML: each run's plant drawn around --params "
        "([prior] table: NAME = {distribution = \"normal\"|\"uniform\", spread = REL})."),
    controller_params: Path | None = typer.Option(
        None, "--controller-params", help="Parameter TOML the LQR is designed from "
        "(default nominal)."),
    fit_option: list[str] = typer.Option(
        [], "--fit-option", metavar="KEY=VALUE", help="A flag of 'fit' (free, fix, outputs, "
        "cost, weight, delay, uncertainty, starts), e.g. weight=noise or \"--fix "
        "K_m=0.025\"; repeatable."),
    estimate_option: list[str] = typer.Option(
        [], "--estimate-option", metavar="KEY=VALUE",
        help="transient=lpm|skip or outputs=A,B; repeatable."),
    sim_option: list[str] = typer.Option(
        [], "--sim-option", metavar="KEY=VALUE", help="A simulator setting (edge: coulomb, "
        "input-noise, gyro-noise, tilt-noise, wheel-noise, quantization, delay, "
        "initial-tilt, substeps, no-noise, no-friction; corner: acc-noise, gyro-noise, "
        "wheel-noise, input-noise, lead-in, substeps); repeatable."),
    workers: int | None = typer.Option(
        None, "--workers", help="Worker processes of the local Dask cluster (default one "
        "per core); 0 runs in this process (debugging)."),
    scheduler: str | None = typer.Option(
        None, "--scheduler", help="Address of a running Dask scheduler, e.g. "
        "tcp://host:8786 (instead of the local cluster)."),
    batch: int | None = typer.Option(
        None, "--batch", help="Runs per task (default about four tasks per worker, at most "
        "8 runs); the numbers do not depend on it."),
    resume: bool = typer.Option(False, "--resume", help="Continue the study in --output "
                                "(same settings; --runs may grow)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --output with a "
                               "new study."),
) -> None:
    """Simulate, estimate and fit N experiments of a design and compare the fits' std,
    intervals and costs with their scatter and the Cramer-Rao bound."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from cubli_sysid.errors import CubliError
    from cubli_sysid.workflows.montecarlo import run_study

    if resume and force:
        raise CubliError("--resume continues --output, --force replaces it: give one")
    with Progress(TextColumn("runs"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("left"), TimeRemainingColumn(), transient=True) as bar:
        task = bar.add_task("runs", total=runs)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        try:
            res = run_study(
                design, output, workers=workers, scheduler=scheduler, batch=batch,
                resume=resume, force=force, progress=progress, params_path=params,
                prior_path=prior, controller_params_path=controller_params, runs=runs,
                seed=seed, fit_options=fit_option, estimate_options=estimate_option,
                sim_options=sim_option)
        except (KeyboardInterrupt, Terminated):
            if Path(output).exists() and bar.tasks[0].completed:  # said by main's last line
                state["interrupt_note"] = (f"{output} keeps the runs done; continue the "
                                           "study with --resume")
            raise
    _print_study(res, design.name, output, workers)


def _print_prediction(res) -> None:  # noqa: ANN001
    """The predicted std beside the empirical and the reported std (when there is one)."""
    from rich import box
    from rich.table import Table

    from cubli_sysid.fit.design_optimal import study_prediction

    pred = study_prediction(res.study.design, res.study.settings, res.study.runs.free)
    if pred is None:
        return
    std = dict(zip(pred.names, pred.std.tolist(), strict=True))
    table = Table(title="predicted std (recorded by design --optimize) against the runs",
                  box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0, 0, 1))
    for col in ("parameter", "predicted", "emp. std", "rms std", "emp./pred.", "rms/pred."):
        table.add_column(col, justify="left" if col == "parameter" else "right")
    for p in res.stats.params:
        if p.name in std:
            s = std[p.name]
            table.add_row(p.name, _g(s, ".3g"), _g(p.empirical_std, ".3g"),
                          _g(p.reported_std_rms, ".3g"), _g(p.empirical_std / s, ".2f"),
                          _g(p.reported_std_rms / s, ".2f"))
    out.print(table)


def _print_study(res, design_name: str, output: str, workers: int | None) -> None:  # noqa: ANN001
    """The study's table, cost and verdict lines, and what was written."""
    from rich import box
    from rich.table import Table

    st = res.stats
    table = Table(title=f"Monte Carlo study of {design_name}: {st.done} runs fitted",
                  box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0, 0, 1))
    for col in ("parameter", "true", "mean", "bias/std", "emp. std", "rms std", "ratio",
                "cover 95%", "CRB", "std/CRB"):
        table.add_column(col, justify="left" if col == "parameter" else "right")
    for p in st.params:
        table.add_row(p.name, _g(p.true_mean), _g(p.mean), _g(p.bias_over_std, "+.2f"),
                      _g(p.empirical_std, ".3g"), _g(p.reported_std_rms, ".3g"),
                      _g(p.std_ratio, ".2f"),
                      "-" if p.coverage_95 != p.coverage_95 else f"{100 * p.coverage_95:.0f} %",
                      _g(p.crb, ".3g"), _g(p.std_over_crb, ".2f"))
    out.print(table)
    _print_prediction(res)
    r = st.rates
    out.print(f"cost: mean {_g(st.cost_mean)} over expected {_g(st.expected_cost_mean)} = "
              f"{_g(st.cost_ratio, '.3f')}; z mean {_g(st.z_mean, '+.2f')}, std "
              f"{_g(st.z_std, '.2f')}", markup=False)
    pct = (lambda x: "-" if x != x else f"{100 * x:.1f} %")  # noqa: E731
    out.print(f"verdicts: consistent {pct(r['consistent'])}, model error "
              f"{pct(r['model_error'])} (within the nonlinear level "
              f"{pct(r['model_error_within_nonlinear'])}); nonlinear distortions detected "
              f"{pct(r['nonlinear_detected'])}; converged {pct(r['converged'])}",
              markup=False)
    if st.failed:
        first = next(m for m in res.study.runs.message if m)
        warn(f"{st.failed} of {st.runs} runs failed (first: {first})")
    where = "in this process" if workers == 0 else \
        f"on {res.workers} Dask worker{'s' if res.workers != 1 else ''}"
    now = (f"{res.computed} computed now {where} in {res.seconds:.1f} s" if res.computed
           else "nothing left to compute")
    out.print(f"wrote {output}: {st.done + st.failed} of {st.runs} runs done, {now}",
              markup=False)
    if not res.complete:
        out.print(f"the study is not complete: continue it with --resume -o {output}",
                  markup=False)
