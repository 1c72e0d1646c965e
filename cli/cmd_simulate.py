"""`cubli-sysid simulate`: the closed-loop edge-balancing simulator."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import out


def simulate(
    design: Path = typer.Argument(..., help="Design file (HDF5 with a /design group)."),
    output: Path = typer.Option(
        ..., "-o", "--output",
        help="Output log: .h5/.hdf5 (experiment HDF5) or .mcap (ROS 2 MCAP)."),
    params: Path | None = typer.Option(
        None, "--params", help="True plant parameters (TOML); default nominal."),
    controller_params: Path | None = typer.Option(
        None, "--controller-params",
        help="Parameters the LQR is designed from (TOML); default nominal."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random choice."),
    coulomb: float | None = typer.Option(
        None, "--coulomb",
        help="Wheel Coulomb friction torque [N m] (default 6e-4, or C_c of --params)."),
    input_noise: float | None = typer.Option(
        None, "--input-noise", help="Std of the applied-current noise [A] (default 0.02)."),
    gyro_noise: float | None = typer.Option(
        None, "--gyro-noise", help="Std of the gyro noise on omega_h [rad/s] (default 1e-3)."),
    tilt_noise: float | None = typer.Option(
        None, "--tilt-noise", help="Std of the tilt noise on theta_h [rad] (default 2e-4)."),
    wheel_noise: float | None = typer.Option(
        None, "--wheel-noise",
        help="Std of the wheel-speed noise on omega_w [rad/s] (default 0.05)."),
    quantization: float | None = typer.Option(
        None, "--quantization", help="Wheel-speed resolution [rad/s] (default 0: none)."),
    delay: float | None = typer.Option(
        None, "--delay", help="Plant input delay [s] (default tau of --params, 0)."),
    no_noise: bool = typer.Option(False, "--no-noise", help="Switch every noise off."),
    no_friction: bool = typer.Option(False, "--no-friction",
                                     help="Switch the Coulomb friction off."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Simulate the Cubli balancing on an edge under the nominal LQR, excited by a design."""
    from cubli_sysid.simulation import simulate_files

    result = simulate_files(
        design, output, params_path=params, controller_params_path=controller_params,
        seed=seed, coulomb=coulomb, input_noise=input_noise, gyro_noise=gyro_noise,
        tilt_noise=tilt_noise, wheel_noise=wheel_noise, quantization=quantization,
        delay=delay, no_noise=no_noise, no_friction=no_friction, force=force,
    )
    s = result.summary()
    p = result.plant
    out.print(f"simulated {s['realizations']} realization(s) x {s['samples_per_realization']} "
              f"samples at {result.fs:g} Hz: {s['excitation_duration_s']:.1f} s of excitation, "
              f"{s['duration_s']:.1f} s logged (idle included)", markup=False, soft_wrap=True)
    out.print(f"plant: C_c = {p.C_c:.3g} N m, tau = {p.tau:.3g} s; seed {result.seed}; "
              f"RK4 with {s['substeps']} sub-step(s) per sample", markup=False, soft_wrap=True)
    out.print(f"max |theta_h| = {s['max_abs_theta_h']:.4g} rad, max |u| = {s['max_abs_u']:.4g} A, "
              f"max |omega_w| = {s['max_abs_omega_w']:.4g} rad/s, saturated samples: "
              f"{s['saturated_samples']} (i_max = {p.i_max:g} A)", markup=False, soft_wrap=True)
    out.print(f"wrote {output}", markup=False, soft_wrap=True)
