"""`cubli-sysid export`: FRFs, fitted models and LQR gains for MATLAB, python-control, ROS 2."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def export(
    source: Path = typer.Argument(
        ..., help="FRF file (.h5), fit JSON (.json) or parameter file (.toml, edge or corner)."),
    output: str = typer.Option(
        ..., "-o", "--output", metavar="PATH",
        help="File to write: .mat, .csv (FRF); .mat, .json (fit); .h, .yaml (parameters)."),
    to: str | None = typer.Option(
        None, "--to",
        help="Format: mat, mat73 (MAT-file v7.3), csv, json, h, yaml (default: from -o)."),
    fs: float = typer.Option(
        50.0, "--fs", help="Controller rate of the LQR designed on a parameter file [Hz]."),
    integrator: bool = typer.Option(
        False, "--integrator", help="Corner LQR with wheel-angle integrators."),
    node: str = typer.Option(
        "/**", "--node", help="ROS 2 node of the parameter YAML (/** matches every node)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Export an FRF to MATLAB/CSV, a fit to state-space models, or LQR gains to C and ROS 2.

    An FRF file gives a MAT-file that idfrd(G, 2*pi*f, 1/fs) takes, or a CSV table; a fit
    JSON gives its fitted model as discrete and continuous state-space models (A, B, C, D,
    Ts, names); a parameter file gives the LQR designed on it as a C header for the
    firmware or a ROS 2 parameter file. See docs/export.md.
    """
    from cubli_sysid.workflows.export import export_file

    res = export_file(source, output, to=to, force=force, fs=fs, integrator=integrator,
                      node=node)
    out.print(f"wrote {res.path}: {res.description}", markup=False, soft_wrap=True)
