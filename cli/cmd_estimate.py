"""`cubli-sysid estimate` and `cubli-sysid inspect`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from . import _common


def estimate(
    logs: list[Path] = typer.Argument(
        ..., help="Experiment HDF5, MCAP file(s), rosbag2 directory, or foreign HDF5/.mat.",
        show_default=False,
    ),
    output: str = typer.Option(  # str: Path would drop a trailing '/'
        ..., "-o", "--output", metavar="<path>", help="FRF file to write (HDF5: .h5 or .hdf5)."
    ),
    design: Path | None = typer.Option(
        None, "--design",
        help="Design (or experiment/FRF) file; needed unless a log is an experiment file.",
    ),
    channels: Path | None = typer.Option(
        None, "--channels",
        help="Channel map TOML (default for MCAP: the simulator's layout).",
    ),
    input: str = typer.Option("u", "--input", help="Input signal name (denominator)."),
    outputs: str = typer.Option(
        "theta_h,omega_h,omega_w", "--outputs", help="Output signal names, comma-separated."
    ),
    reference: str = typer.Option(
        "r", "--reference",
        help="Reference signal name (the logged multisine); 'none' if it was not logged "
             "(realizations found and aligned on the input).",
    ),
    max_dropped: int = typer.Option(
        0, "--max-dropped", min=0,
        help="Dropped samples tolerated (and interpolated) per signal.",
    ),
    realization_order: str = typer.Option(
        "", "--realization-order", metavar="file|I,J,...",
        help="Design realization of each matching stretch of the log in time order "
             "('file': design order), when realizations share a reference waveform.",
    ),
    starts: str = typer.Option(
        "", "--starts", metavar="T0,T1,...",
        help="Start of each design realization (design order), in seconds on the log's "
             "clock as printed (t = ... s).",
    ),
    salvage: bool = typer.Option(
        False, "--salvage",
        help="Drop damaged MCAP chunks (reported) instead of refusing the file.",
    ),
    transient: str = typer.Option(
        "lpm", "--transient", metavar="lpm|skip",
        help="lpm: remove the transient and the leakage of slow non-periodic components "
             "by the local polynomial method, transient periods used (corner and other "
             "multi-input logs: on the steady-state periods, with the FRF moved to each "
             "line); skip: drop the transient periods (eqs. 26-30 on the rest).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output file."),
) -> None:
    """Estimate FRFs with noise and total (co)variances from logs (paper eqs 26-30)."""
    from cubli_sysid.errors import CubliError
    from cubli_sysid.workflows.estimate import estimate_logs

    outs = tuple(s.strip() for s in outputs.split(",") if s.strip())
    if not outs:
        raise CubliError("--outputs: give at least one signal name")
    if input in outs:
        raise CubliError(f"--input {input!r} is also one of --outputs ({', '.join(outs)})")
    if reference == input or reference in outs:
        raise CubliError(f"--reference {reference!r} is also the input or an output")
    ref = None if reference.strip().lower() == "none" else reference
    frf = estimate_logs(logs, output=output, design=design, channels=channels, input=input,
                        outputs=outs, reference=ref, max_dropped=max_dropped,
                        force=force, salvage=salvage, order=_order(realization_order),
                        starts=_numbers(starts, "--starts", float), transient=transient)
    q = frf.quality
    if as_json:
        _common.out.print_json(json.dumps({"output": str(output), "summary": q.get("summary"),
                                   "transient_removal": q.get("transient_removal"),
                                   "realizations": q.get("realizations"),
                                   "readers": q.get("readers", []),
                                   "stamps": q.get("stamps", {}),
                                   "warnings": q.get("warnings", [])}))
        return
    _print_summary(frf, output)


def _numbers(text: str, option: str, kind: type) -> list | None:
    from cubli_sysid.errors import CubliError

    if not text.strip():
        return None
    try:
        return [kind(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CubliError(f"{option} {text!r}: give comma-separated numbers") from None


def _order(text: str) -> list | str | None:
    return "file" if text.strip().lower() == "file" else \
        _numbers(text, "--realization-order", int)


def _say(text: str) -> None:
    """One line of the summary on standard output, as it is (plain text: printing the
    summary loads no console library)."""
    typer.echo(text)


def _table(headers: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    """Lines of a plain table: the first column left-aligned, the others right-aligned,
    two spaces between columns."""
    w = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]
    return ["  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i])
                      for i, c in enumerate(cells)).rstrip()
            for cells in (headers, *rows)]


def _print_transient(rec: dict | None) -> None:
    """One line on the transient: removed by the LPM (its level per signal) or checked."""
    if not rec or not rec.get("signals"):
        return
    levels = ", ".join(
        f"{name} {v['level_db']:.1f} dB" + (" (significant)" if v["significant"] else "")
        for name, v in rec["signals"].items() if v.get("level_db") is not None)
    if rec.get("removed"):
        _say(f"transient removed (local polynomial method, {rec['periods']} periods "
             f"incl. {rec['transient_periods']} transient): {levels} of the response")
    else:
        _say(f"transient periods dropped ({rec['transient_periods']}); non-periodic "
             f"level left in the kept periods: {levels}")


def _print_summary(frf, output: Path) -> None:  # noqa: ANN001
    q = frf.quality
    s = q["summary"]
    _say(f"wrote {output}: {s['lines']} lines {s['f_min']:g}-{s['f_max']:g} Hz, "
         f"R = {s['realizations']} realizations x P = {s['periods']} periods, "
         f"input(s) {', '.join(frf.inputs)}")
    rows = [(name, f"{v['snr_db']:.1f}", f"{v['total_over_noise_db']:.1f}")
            for name, v in s["outputs"].items()]
    for line in _table(("output", "median SNR [dB]", "median total/noise [dB]"), rows):
        _say(line)
    _print_transient(q.get("transient_removal"))
    if s.get("detection"):
        _say("detection lines, median power/noise [dB] (about 0 without distortion; "
             "odd: odd nonlinearities, even: even ones):")
        for name, v in s["detection"].items():
            odd = "-" if v["odd_db"] is None else f"{v['odd_db']:.1f}"
            even = "-" if v["even_db"] is None else f"{v['even_db']:.1f}"
            _say(f"  {name}: odd {odd} ({v['odd_lines']} lines), even {even} "
                 f"({v['even_lines']} lines)")
    for m in q.get("realizations", []):
        when = f"t = {m['t_start']:.3f} s" if m.get("t_start") is not None \
            else f"sample {m['start_sample']}"
        _say(f"realization {m['realization']}: {m['source']}, {when}, "
             f"match {m['match']:.6f}, gain {m['gain']:.4f}")
    for key, label in (("dropped", "dropped (interpolated)"), ("duplicates", "duplicated")):
        for sig, v in q.get(key, {}).items():
            _say(f"{sig}: {v['count']} {label} sample(s)")
    for sig, why in q.get("stamps", {}).items():
        _say(f"{sig}: {why}")
    for sig, j in q.get("jitter", {}).items():
        _say(f"{sig}: placed by receive time, delay {1e3 * j['min']:.2f}.."
             f"{1e3 * j['max']:.2f} ms (mean {1e3 * j['mean']:.2f} ms)")


def inspect(
    log: Path = typer.Argument(..., help="MCAP file, rosbag2 directory or HDF5/.mat file.",
                               show_default=False),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON."),
) -> None:
    """List topics, message types, counts, rates, duration and field paths of a log."""
    from cubli_sysid.io.inspect import format_inspection, inspect_log

    info = inspect_log(log)
    if as_json:
        _common.out.print_json(json.dumps(info))
    else:
        _common.out.print(format_inspection(info), markup=False, soft_wrap=True)
