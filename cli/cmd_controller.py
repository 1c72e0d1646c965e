"""`cubli-sysid design-controller`: the corner LQR of a parameter file, as a controller file."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def design_controller(
    params: Path = typer.Argument(
        ..., help="Corner parameters: a 3D parameter file (TOML; nominal, or what "
                  "'fit --params-out' writes) or a corner fit JSON."),
    output: Path = typer.Option(..., "-o", "--output", help="Controller file (.toml)."),
    fs: float = typer.Option(50.0, "--fs", help="Controller rate [Hz]."),
    tilt: float | None = typer.Option(
        None, "--tilt", help="LQR scale of the pitch and roll deviation [rad] (default 0.02)."),
    omega_h: float | None = typer.Option(
        None, "--omega-h", help="LQR scale of the housing rate [rad/s] (default 0.5)."),
    omega_w: float | None = typer.Option(
        None, "--omega-w", help="LQR scale of the wheel rate [rad/s] (default 5)."),
    integral: float | None = typer.Option(
        None, "--integral", help="LQR scale of the wheel-angle integral [rad] (default 2)."),
    current: float | None = typer.Option(
        None, "--current", help="LQR scale of the motor current [A] (default 1)."),
    integrator: bool = typer.Option(
        True, "--integrator/--no-integrator",
        help="With the wheel-angle integrators (regulate about the true balance point)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Design the corner LQR on the given parameters and the balance point they imply."""
    import numpy as np

    from cubli_sysid.workflows.controller import design_controller as run

    scales = {k: v for k, v in (("tilt", tilt), ("omega_h", omega_h), ("omega_w", omega_w),
                                ("integral", integral), ("u", current)) if v is not None}
    cf = run(params, output, fs=fs, scales=scales, integrator=integrator, force=force)
    c = cf.lqr
    out.print(f"corner LQR at {c.fs:g} Hz on {cf.source}"
              f"{' with wheel-angle integrators' if c.integrator else ''}: balance point "
              f"(pitch, roll) = ({np.degrees(c.phi0[1]):.3f}, {np.degrees(c.phi0[2]):.3f}) "
              f"deg; largest closed-loop |z| {np.abs(c.closed_loop_poles).max():.4f}",
              markup=False, soft_wrap=True)
    out.print(f"wrote {output}", markup=False, soft_wrap=True)
