"""``cubli-sysid design-controller``: corner parameters (or a corner fit) to a controller file.

The corner LQR (:func:`~cubli_sysid.corner.control.lqr_corner`) is designed on the given
parameters and about the balance point they imply (their corner equilibrium, which depends on
the first mass moment ``c``), and written with everything it came from
(:mod:`cubli_sysid.io.controller`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from cubli_sysid.corner.params import CornerParams
from cubli_sysid.errors import CubliError
from cubli_sysid.io.controller import (
    CONTROLLER_SCHEMA,
    ControllerFile,
    check_scales,
    lqr_from_scales,
    write_controller,
)


def read_design_params(path: str | Path) -> CornerParams:
    """The corner parameters of a 3D parameter file (nominal or ``fit --params-out``) or of
    a corner fit JSON (its parameter values written into the nominal parameters with
    :func:`~cubli_sysid.corner.fitparams.with_values3d`).

    Raises
    ------
    CubliError
        A missing or malformed file, an edge parameter file or fit, a controller file.
    """
    from cubli_sysid.io.files import check_input_file, load_toml
    from cubli_sysid.io.params import read_params3d

    p = check_input_file(path, "parameter file")
    if p.suffix.lower() == ".json":
        return _params_of_fit(p)
    schema = load_toml(p, "parameter file").get("schema")
    if schema == CONTROLLER_SCHEMA:
        raise CubliError(f"{p} is a controller file already; design-controller takes the "
                         "corner parameters (a 3D parameter file or a corner fit JSON)")
    if schema == "cubli-sysid/edge-params":
        raise CubliError(f"{p} is an edge parameter file; the corner LQR needs 3D parameters "
                         "(cubli-3d-nominal.toml, or what fit --params-out writes for a "
                         "corner FRF)")
    return read_params3d(p)


def _params_of_fit(path: Path) -> CornerParams:
    """The corner parameters of a fit JSON (CubliError for an edge fit)."""
    from cubli_sysid.corner.fitparams import FIT_PARAMETERS3D, with_values3d
    from cubli_sysid.io.fit_json import read_fit_json
    from cubli_sysid.io.params import load_nominal3d

    doc = read_fit_json(path)
    if doc.get("model_name", "edge") != "corner":
        raise CubliError(f"{path}: a fit of the {doc.get('model_name', 'edge')} model; the "
                         "corner LQR needs a corner fit (of a 3-input FRF)")
    values = {n: float(e["value"]) for n, e in doc["parameters"].items()
              if n in FIT_PARAMETERS3D}
    try:
        return with_values3d(load_nominal3d(), values)
    except CubliError as exc:
        raise CubliError(f"{path}: {exc}") from None


def design_controller(
    params_path: str | Path,
    output: str | Path,
    fs: float = 50.0,
    scales: Mapping[str, float] | None = None,
    integrator: bool = True,
    force: bool = False,
) -> ControllerFile:
    """Design the corner LQR on a parameter file (or corner fit) and write the controller file.

    Parameters
    ----------
    params_path : path-like
        3D parameter TOML or corner fit JSON (:func:`read_design_params`).
    output : path-like
        Controller file (``.toml``); an existing one needs ``force``, an input is never
        overwritten.
    fs : float
        Controller rate [Hz] (the experiment design's rate when the controller is to run
        a corner experiment).
    scales : mapping, optional
        Bryson's-rule scales (``tilt``, ``omega_h``, ``omega_w``, ``integral``, ``u``;
        defaults :data:`~cubli_sysid.corner.control.LQR3D_SCALES`).
    integrator : bool
        With the wheel-angle integrators.
    force : bool

    Returns
    -------
    ControllerFile
    """
    from cubli_sysid.io.files import check_output_path, require_suffix, sha256_file

    require_suffix(output, (".toml",), "a controller file")
    check_output_path(output, force=force, inputs=[params_path])
    s = check_scales(scales)
    params = read_design_params(params_path)
    lqr = lqr_from_scales(params, fs, s, integrator)
    cf = ControllerFile(lqr, params, s, source=Path(params_path).name,
                        source_sha256=sha256_file(params_path),
                        description=f"corner LQR designed by cubli-sysid design-controller on "
                                    f"{Path(params_path).name}")
    write_controller(output, cf, force=force, inputs=[params_path])
    return cf
