"""``cubli-sysid simulate``: design file to experiment log (edge or corner)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cubli_sysid.corner.simulation import CornerResult, CornerSettings, simulate_corner
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import SimResult, SimSettings, simulate_edge
from cubli_sysid.errors import CubliError
from cubli_sysid.io.corner_log import write_corner_hdf5, write_corner_mcap
from cubli_sysid.io.files import atomic_outputs
from cubli_sysid.io.hdf5 import check_seed


def _numerical_errors() -> tuple[type[BaseException], ...]:
    """:data:`cubli_sysid.workflows.fit.NUMERICAL_ERRORS`, imported only while an exception
    is handled (the fit's modules, scipy.stats among them, would slow every start)."""
    from cubli_sysid.workflows.fit import NUMERICAL_ERRORS

    return NUMERICAL_ERRORS


def _is_numerical_failure(exc: BaseException) -> bool:
    from cubli_sysid.workflows.fit import is_numerical_failure

    return is_numerical_failure(exc)


# --------------------------------------------------------------------------- files


def output_format(path: str | Path) -> str:
    """``"hdf5"`` or ``"mcap"`` from an output file name (anything else: CubliError)."""
    suffix = Path(path).suffix.lower()
    if suffix in (".h5", ".hdf5"):
        return "hdf5"
    if suffix == ".mcap":
        return "mcap"
    raise CubliError(
        f"output {path}: unknown format {suffix or '(no extension)'!r}; "
        "use .h5 / .hdf5 (experiment HDF5) or .mcap (ROS 2 log)"
    )


def write_sim_result(path: str | Path, result: SimResult, force: bool = False,
                     inputs: tuple = ()) -> Path:
    """Write a simulation as experiment HDF5 or ROS 2 MCAP, by the file extension."""
    fmt = output_format(path)
    if fmt == "hdf5":
        from cubli_sysid.io.hdf5 import write_experiment

        return write_experiment(path, result.experiment, force=force, inputs=inputs)
    from cubli_sysid.io.mcap_ros2 import write_ros2_mcap

    return write_ros2_mcap(path, result, force=force, inputs=inputs)


def simulate_files(
    design_path: str | Path,
    output: str | Path,
    params_path: str | Path | None = None,
    controller_params_path: str | Path | None = None,
    seed: int = 0,
    coulomb: float | None = None,
    input_noise: float | None = None,
    gyro_noise: float | None = None,
    tilt_noise: float | None = None,
    wheel_noise: float | None = None,
    quantization: float | None = None,
    delay: float | None = None,
    no_noise: bool = False,
    no_friction: bool = False,
    force: bool = False,
    engine: str = "numpy",
) -> SimResult:
    """``cubli-sysid simulate``: read the design (and parameter files), simulate, write.

    Options left at ``None`` take the defaults of :class:`SimSettings`, except the
    Coulomb friction, which is the parameter file's ``C_c`` when its ``[parameters]``
    table has that key (0 included, as a fitted file has), and the delay, which is the
    parameter file's ``tau``. ``no_noise``
    zeroes every noise and the initial tilt; ``no_friction`` the Coulomb friction.
    ``engine`` is :func:`simulate_edge`'s (default the numpy reference).
    The output must not exist (unless ``force``) and must not be an input; it is
    checked before the simulation runs.
    """
    from cubli_sysid.io.files import check_output_path, load_toml
    from cubli_sysid.io.hdf5 import read_design
    from cubli_sysid.io.params import read_params

    output_format(output)
    seed = check_seed(seed)
    inputs = [p for p in (design_path, params_path, controller_params_path) if p is not None]
    check_output_path(output, force=force, inputs=inputs)
    if no_noise:
        for name, v in (("--input-noise", input_noise), ("--gyro-noise", gyro_noise),
                        ("--tilt-noise", tilt_noise), ("--wheel-noise", wheel_noise)):
            if v:
                raise CubliError(f"{name} contradicts --no-noise")
    if no_friction and coulomb:
        raise CubliError("--coulomb contradicts --no-friction")
    design = read_design(design_path)
    params = read_params(params_path) if params_path is not None else NOMINAL
    ctrl = read_params(controller_params_path) if controller_params_path is not None else NOMINAL
    changes: dict = {}
    for name, v in (("input_noise", input_noise), ("gyro_noise", gyro_noise),
                    ("tilt_noise", tilt_noise), ("wheel_noise", wheel_noise),
                    ("quantization", quantization), ("delay", delay)):
        if v is not None:
            changes[name] = v
    if no_friction:
        changes["coulomb"] = 0.0
    elif coulomb is not None:
        changes["coulomb"] = coulomb
    elif params_path is not None and "C_c" in (
            load_toml(params_path, "parameter file").get("parameters") or {}):
        changes["coulomb"] = None  # the file's C_c, 0 included (e.g. a fitted plant)
    try:
        settings = dataclasses.replace(SimSettings(), **changes)
    except CubliError as exc:
        raise CubliError(str(exc).replace("simulation setting ", "--").replace("_", "-")) \
            from None
    if no_noise:
        settings = settings.without_noise()
    try:
        result = simulate_edge(design, params, ctrl, settings, seed, engine=engine)
    except CubliError:
        raise
    except _numerical_errors() as exc:
        if not _is_numerical_failure(exc):
            raise
        raise CubliError(f"the simulation failed numerically ({type(exc).__name__}: {exc}); "
                         "check the values of --params and --controller-params") from exc
    write_sim_result(output, result, force=force, inputs=inputs)
    return result


# --------------------------------------------------------------------------- one call for the CLI


def run_corner_simulation(
    output: str | Path,
    *,
    params_path: str | Path | None = None,
    design_path: str | Path | None = None,
    settings: CornerSettings = CornerSettings(),
    seed: int = 0,
    force: bool = False,
    mcap_output: str | Path | None = None,
    controller_params_path: str | Path | None = None,
    controller_path: str | Path | None = None,
    engine: str = "numba",
) -> CornerResult:
    """Read inputs, simulate corner balancing, write the HDF5 log (and optionally MCAP).

    The one library call behind ``cubli-sysid simulate --mode corner``. Output paths are
    checked before the (long) simulation starts; inputs are never overwritten.

    Parameters
    ----------
    output : path-like
        HDF5 file (layout of :func:`write_corner_hdf5`).
    params_path : path-like, optional
        3D parameter TOML (``[parameters]`` and ``[imu]`` tables); default the shipped
        ``cubli-3d-nominal.toml``.
    design_path : path-like, optional
        Design HDF5: a 3-input orthogonal design (``cubli-sysid design --inputs 3``, group
        ``/design3d``), or a single-input design spread over the three wheels with
        :meth:`CornerDesign.from_design`. Without it the Cubli balances unexcited for
        ``settings.duration``.
    settings : CornerSettings
    seed : int
    force : bool
        Replace existing outputs.
    mcap_output : path-like, optional
        Also write a ROS 2 MCAP log (:func:`write_corner_mcap`).
    controller_params_path : path-like, optional
        3D parameter TOML the LQR is designed from; default the shipped nominal model
        (as on the edge, the controller knows the nominal Cubli, the plant may differ).
        A plant this controller does not stabilise is refused before simulating. A
        controller file given here (its ``schema``) is taken as ``controller_path``.
    controller_path : path-like, optional
        Controller file of ``cubli-sysid design-controller``
        (:func:`cubli_sysid.io.controller.read_controller`): its gains, rate and balance
        point are used as they are (``settings.integrator`` and ``setpoint_deg`` do not
        apply); not together with ``controller_params_path``.
    engine : {"numba", "numpy"}
        Loop engine of :func:`simulate_corner` (default the compiled one, equal to the
        numpy reference to 1e-9; ``docs/corner.md``, Speed).

    Returns
    -------
    CornerResult
    """
    from cubli_sysid.io.design3d import read_any_design
    from cubli_sysid.io.files import check_output_path
    from cubli_sysid.io.params import (
        load_nominal3d,
        load_nominal_layout,
        read_imu_layout,
        read_params3d,
    )

    seed = check_seed(seed)
    controller_params_path, controller_path = _controller_inputs(controller_params_path,
                                                                 controller_path)
    inputs = [p for p in (params_path, design_path, controller_params_path, controller_path)
              if p is not None]
    check_output_path(output, force=force, inputs=inputs)
    if mcap_output is not None:
        check_output_path(mcap_output, force=force, inputs=inputs)
        if Path(mcap_output).resolve() == Path(output).resolve():
            raise CubliError(f"the MCAP output and the HDF5 output are the same file: {output}")
    if params_path is None:
        params, layout = load_nominal3d(), load_nominal_layout()
    else:
        params, layout = read_params3d(params_path), read_imu_layout(params_path)
    ctrl = (load_nominal3d() if controller_params_path is None
            else read_params3d(controller_params_path))
    controller = None
    if controller_path is not None:
        from cubli_sysid.io.controller import read_controller

        cfile = read_controller(controller_path)
        controller, ctrl = cfile.lqr, cfile.params
        if not cfile.gains_match_design:
            import warnings

            from cubli_sysid.errors import CubliWarning

            warnings.warn(f"{controller_path}: its gains or balance point differ from the LQR "
                          "its weights give on its design parameters (edited by hand?); "
                          "simulated as written", CubliWarning, stacklevel=2)
    design = read_any_design(design_path) if design_path is not None else None
    try:
        res = simulate_corner(params, design, settings, seed, controller_params=ctrl,
                              layout=layout, controller=controller, engine=engine)
    except CubliError:
        raise
    except _numerical_errors() as exc:
        if not _is_numerical_failure(exc):
            raise
        raise CubliError(f"the corner simulation failed numerically ({type(exc).__name__}: "
                         f"{exc}); check the values of --params") from exc
    # the HDF5 and the MCAP log, both or neither: renamed into place together
    outputs = [output] + ([mcap_output] if mcap_output is not None else [])
    with atomic_outputs(outputs, force=force, inputs=inputs) as tmps:
        write_corner_hdf5(tmps[0], res, force=True)
        if mcap_output is not None:
            write_corner_mcap(tmps[1], res, force=True)
    return res


def _controller_inputs(controller_params_path, controller_path):
    """``(controller_params_path, controller_path)`` with a controller file given as
    controller parameters moved to the second (told by its ``schema``)."""
    if controller_params_path is not None and controller_path is None:
        from cubli_sysid.io.controller import is_controller_file

        if is_controller_file(controller_params_path):
            return None, controller_params_path
    if controller_params_path is not None and controller_path is not None:
        raise CubliError("give the controller parameters (--controller-params) or a "
                         "controller file (--controller), not both")
    return controller_params_path, controller_path


def summary(result: CornerResult) -> dict[str, float | int | str]:
    """A few numbers worth printing after a run (for the CLI)."""
    md = result.metadata
    n = sum(int(s["t"].size) for s in result.realizations)
    u = np.concatenate([np.stack([s[f"u{i}"] for i in (1, 2, 3)]) for s in result.realizations],
                       axis=1)
    return {
        "samples": n,
        "duration_s": n / result.fs,
        "segments": len(result.realizations),
        "max_tilt_deg": float(md["max_tilt_deg"]),
        "saturated_fraction": float(md["saturated_fraction"]),
        "u_rms_A": float(np.sqrt(np.mean(u**2))),
        "equilibrium_deg": ", ".join(f"{v:.2f}" for v in md["equilibrium_deg"]),
        "balance_point": _balance_text(md.get("balance_point", {})),
    }


def _balance_text(bp: dict) -> str:
    """One line on how the controller regulates the balance point."""
    if not bp:
        return "?"
    sp = ", ".join(f"{v:.2f}" for v in bp["setpoint_deg"])
    return (f"{bp['method']} (setpoint pitch, roll = {sp} deg, {bp['setpoint_source']}; "
            f"plant's balance point {', '.join(f'{v:+.2f}' for v in bp['plant_offset_deg'])} "
            "deg from it)")
