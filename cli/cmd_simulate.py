"""`cubli-sysid simulate`: the closed-loop edge-balancing simulator."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cubli_sysid.errors import CubliError

from ._common import out

if TYPE_CHECKING:
    from cubli_sysid.edge.simulation import SimResult


def simulate(
    design: Path | None = typer.Argument(
        None, help="Design file (HDF5 with a /design group); optional with --mode corner."),
    output: Path = typer.Option(
        ..., "-o", "--output",
        help="Output log: .h5/.hdf5 (experiment HDF5) or .mcap (ROS 2 MCAP)."),
    params: Path | None = typer.Option(
        None, "--params", help="True plant parameters (TOML); default nominal."),
    controller_params: Path | None = typer.Option(
        None, "--controller-params",
        help="Parameters the LQR is designed from (TOML; a 3D file in corner mode); "
             "default nominal."),
    controller: Path | None = typer.Option(
        None, "--controller",
        help="corner mode: a controller file of 'design-controller' (its gains, rate and "
             "balance point), instead of --controller-params."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random choice."),
    coulomb: float | None = typer.Option(
        None, "--coulomb",
        help="Wheel Coulomb friction torque [N m] (default: C_c if --params sets it, else "
             "6e-4)."),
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
    mode: str = typer.Option(
        "edge", "--mode",
        help="edge: one edge, 1 input (default); corner: the 3D Cubli on its corner."),
    duration: float | None = typer.Option(
        None, "--duration",
        help="corner mode without a design: simulated time [s] (default 10)."),
    offset_deg: str | None = typer.Option(
        None, "--offset-deg",
        help="corner mode: initial pitch,roll offset from the equilibrium [deg] "
             "(default 2,0)."),
    integrator: bool | None = typer.Option(
        None, "--integrator/--no-integrator",
        help="corner mode: LQR with wheel-angle integrators, which regulate about the true "
             "balance point (default on)."),
    setpoint_deg: str | None = typer.Option(
        None, "--setpoint-deg",
        help="corner mode: pitch,roll of the balance point the controller regulates about "
             "[deg] (default: the controller model's equilibrium)."),
    log_imu: bool = typer.Option(
        False, "--log-imu", help="corner mode: also log the six raw IMUs."),
    mcap: Path | None = typer.Option(
        None, "--mcap", help="corner mode: also write the log as ROS 2 MCAP to this file."),
    engine: str | None = typer.Option(
        None, "--engine", help="Loop engine: numba (compiled, equal to the reference to 1e-9) "
        "or numpy (the reference). Default numba in corner mode, numpy in edge mode."),
) -> None:
    """Simulate the Cubli balancing under the nominal LQR (edge, or corner with --mode corner)."""
    if mode not in ("edge", "corner"):
        raise CubliError(f"--mode must be edge or corner, got {mode!r}")
    engine = _engine(engine, mode)
    edge_only = {"--coulomb": coulomb is not None, "--input-noise": input_noise is not None,
                 "--gyro-noise": gyro_noise is not None, "--tilt-noise": tilt_noise is not None,
                 "--wheel-noise": wheel_noise is not None,
                 "--quantization": quantization is not None, "--delay": delay is not None,
                 "--no-noise": no_noise, "--no-friction": no_friction}
    corner_only = {"--duration": duration is not None, "--offset-deg": offset_deg is not None,
                   "--integrator/--no-integrator": integrator is not None,
                   "--setpoint-deg": setpoint_deg is not None, "--log-imu": log_imu,
                   "--mcap": mcap is not None, "--controller": controller is not None}
    wrong = [k for k, used in (edge_only if mode == "corner" else corner_only).items() if used]
    if wrong:
        other = "edge" if mode == "corner" else "corner"
        raise CubliError(f"{', '.join(wrong)} only appl{'ies' if len(wrong) == 1 else 'y'} "
                         f"to --mode {other} (this is --mode {mode})")
    if mode == "corner":
        _corner(design, output, params, controller_params, seed,
                10.0 if duration is None else duration, offset_deg or "2,0",
                True if integrator is None else integrator, setpoint_deg, log_imu, mcap, force,
                controller=controller, explicit_loop=integrator is not None, engine=engine)
        return
    if design is None:
        raise CubliError("edge mode needs a design file: cubli-sysid simulate DESIGN -o OUT")
    from cubli_sysid.workflows.simulate import simulate_files

    result = simulate_files(
        design, output, params_path=params, controller_params_path=controller_params,
        seed=seed, coulomb=coulomb, input_noise=input_noise, gyro_noise=gyro_noise,
        tilt_noise=tilt_noise, wheel_noise=wheel_noise, quantization=quantization,
        delay=delay, no_noise=no_noise, no_friction=no_friction, force=force, engine=engine,
    )
    _print_edge_summary(result, output)


def _engine(engine: str | None, mode: str) -> str:
    """The loop engine of ``--engine`` (default: numba for the corner, numpy for the edge,
    the faster whole process in each; docs/corner.md, docs/simulator.md)."""
    if engine is None:
        return "numba" if mode == "corner" else "numpy"
    if engine not in ("numpy", "numba"):
        raise CubliError(f"--engine must be numpy or numba, got {engine!r}")
    return engine


def _print_edge_summary(result: SimResult, output: Path) -> None:
    """Print what an edge simulation did (durations, plant, peaks, saturation)."""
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


def _pitch_roll(option: str, text: str) -> tuple[float, float]:
    """``PITCH,ROLL`` in degrees (CubliError naming ``option``)."""
    try:
        b, g = (float(v) for v in text.split(","))
    except ValueError:
        raise CubliError(f"{option} takes PITCH,ROLL in degrees, got {text!r}") from None
    return b, g


def _corner(design, output, params, controller_params, seed, duration, offset_deg, integrator,
            setpoint_deg, log_imu, mcap, force, controller=None, explicit_loop=False,
            engine="numba"):
    """``--mode corner``: the 3D simulator of :mod:`cubli_sysid.corner.simulation`."""
    from cubli_sysid.corner.simulation import CornerSettings
    from cubli_sysid.workflows.simulate import run_corner_simulation, summary

    if controller is not None and (explicit_loop or setpoint_deg is not None):
        raise CubliError("--integrator/--no-integrator and --setpoint-deg do not apply with "
                         "--controller: the controller file fixes both (design-controller "
                         "--no-integrator)")

    b, g = _pitch_roll("--offset-deg", offset_deg)
    setpoint = None if setpoint_deg is None else _pitch_roll("--setpoint-deg", setpoint_deg)
    suffix = Path(output).suffix.lower()
    if suffix not in (".h5", ".hdf5"):
        raise CubliError(f"output {output}: corner mode writes HDF5 (.h5 or .hdf5); "
                         "add --mcap FILE.mcap for a ROS 2 log as well")
    settings = CornerSettings(duration=duration, initial_offset_deg=(b, g),
                              integrator=integrator, setpoint_deg=setpoint, log_imu=log_imu)
    result = run_corner_simulation(
        output, params_path=params, design_path=design, settings=settings, seed=seed,
        force=force, mcap_output=mcap, controller_params_path=controller_params,
        controller_path=controller, engine=engine)
    s = summary(result)
    out.print(f"corner: simulated {s['duration_s']:.1f} s ({s['samples']} samples, "
              f"{s['segments']} segment(s)); equilibrium (yaw, pitch, roll) = "
              f"({s['equilibrium_deg']}) deg", markup=False, soft_wrap=True)
    out.print(f"balance point: {s['balance_point']}", markup=False, soft_wrap=True)
    out.print(f"max tilt from equilibrium {s['max_tilt_deg']:.3g} deg, rms current "
              f"{s['u_rms_A']:.3g} A, saturated {100 * s['saturated_fraction']:.2g} % of samples",
              markup=False, soft_wrap=True)
    out.print(f"wrote {output}" + (f" and {mcap}" if mcap else ""), markup=False,
              soft_wrap=True)
